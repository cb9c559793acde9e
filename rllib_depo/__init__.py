"""rllib-depo: DEPO (Diversity-regularized Ensemble Policy Optimization) for Ray RLlib.

Importing this package registers the trainable "DEPO" with Ray Tune.
"""

from ray.tune.registry import register_trainable

from rllib_depo.depo import DEPO, DEPOConfig

__version__ = "0.1.0"

register_trainable("DEPO", DEPO)

__all__ = ["DEPO", "DEPOConfig", "__version__"]
