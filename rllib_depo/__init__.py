"""rllib-depo: DEPO (Diversity-regularized Ensemble Policy Optimization) for Ray RLlib.

Importing this package registers the trainables "DEPO" and "IPPO" with Ray Tune
(so ``tune.run("DEPO")`` and YAML files with ``run: DEPO`` find them). On a machine
without Ray the workflow's plotting (`rllib_depo.tools.plotting`) still imports;
the algorithm itself needs ``ray[rllib]`` and torch.
"""

__version__ = "0.1.0"
__all__ = ["DEPO", "DEPOConfig", "IPPO", "IPPOConfig", "ppo_config_like", "__version__"]

try:
    import ray.tune  # noqa: F401  (the algorithm is built on Ray RLlib)
except ImportError:  # plotting results elsewhere: no Ray, no registration

    def __getattr__(name):
        if name in __all__:
            raise ImportError(
                f"rllib_depo.{name} needs Ray RLlib and torch: pip install torch, then rllib-depo."
            )
        raise AttributeError(f"module 'rllib_depo' has no attribute {name!r}")

else:
    from ray.tune.registry import register_trainable

    from rllib_depo.baselines import ppo_config_like
    from rllib_depo.depo import DEPO, DEPOConfig
    from rllib_depo.ippo import IPPO, IPPOConfig

    register_trainable("DEPO", DEPO)
    register_trainable("IPPO", IPPO)
