"""rllib-depo: DEPO (Diversity-regularized Ensemble Policy Optimization) for Ray RLlib.

Importing this package registers the trainables "DEPO" and "IPPO" with Ray Tune.
"""

from ray.tune.registry import register_trainable

from rllib_depo.baselines import ppo_config_like
from rllib_depo.depo import DEPO, DEPOConfig
from rllib_depo.ippo import IPPO, IPPOConfig

__version__ = "0.1.0"

register_trainable("DEPO", DEPO)
register_trainable("IPPO", IPPO)

__all__ = ["DEPO", "DEPOConfig", "IPPO", "IPPOConfig", "ppo_config_like", "__version__"]
