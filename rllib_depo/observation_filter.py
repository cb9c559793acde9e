"""Observation normalisation on RLlib's new API stack: its `MeanStdFilter` connector.

RLlib 2.61 still has the old stack's ``observation_filter`` setting
(``.env_runners(observation_filter="MeanStdFilter")``) but ignores it on the new
stack, where normalisation is the env-to-module connector piece
`ray.rllib.connectors.env_to_module.MeanStdFilter`. DEPO and IPPO honour the
setting themselves (`DEPOConfig.build_env_to_module_connector`); for any other
algorithm (RLlib's PPO built by `ppo_config_like`, a YAML tuned example with
``run: PPO``) `install_mean_std_filter` puts the same piece into the config.

Either way training env runners update the running mean and std; evaluation
env runners only apply the statistics RLlib syncs to them from training
(``update_stats=False``), so evaluating never moves them. The filter's state is
part of every env runner's state, hence of checkpoints and exact resume.
"""

from typing import Any, Callable, Dict, List, Optional

# Observations are clipped to +-10 standard deviations (RLlib's and SB3's default).
CLIP_BY_VALUE = 10.0


def mean_std_filter(update_stats: bool = True):
    """RLlib's `MeanStdFilter` piece as DEPO, IPPO and the PPO baselines use it."""
    from ray.rllib.connectors.env_to_module import MeanStdFilter

    return MeanStdFilter(clip_by_value=CLIP_BY_VALUE, update_stats=update_stats)


class MeanStdFilterConnector:
    """An ``env_to_module_connector`` factory: the user's pieces (if any), then the filter.

    A class, not a lambda, so configs holding it pickle (Tune, checkpoints).
    """

    def __init__(self, inner: Optional[Callable[..., Any]] = None, *, update_stats: bool = True):
        self.inner = inner
        self.update_stats = update_stats

    def __call__(self, env=None, spaces=None, device=None) -> List[Any]:
        pieces: List[Any] = []
        if self.inner is not None:
            try:
                out = self.inner(env, spaces, device)
            except TypeError as e:  # RLlib's older one-argument signature
                if "positional argument" not in str(e):
                    raise
                out = self.inner(env)
            pieces = list(out) if isinstance(out, (list, tuple)) else [out]
        return pieces + [mean_std_filter(update_stats=self.update_stats)]

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, MeanStdFilterConnector)
            and self.inner == other.inner
            and self.update_stats == other.update_stats
        )

    def __repr__(self) -> str:
        return f"MeanStdFilterConnector(inner={self.inner!r}, update_stats={self.update_stats})"


def install_mean_std_filter(config):
    """Adds the filter to ``config``'s env runners (after the user's connector pieces),
    updating in training and frozen in evaluation; returns ``config``.

    For algorithms that do not honour ``observation_filter`` on the new stack
    (everything but DEPO and IPPO). Installing twice does nothing more.
    """
    inner = config._env_to_module_connector
    if isinstance(inner, MeanStdFilterConnector):
        return config
    config.env_runners(env_to_module_connector=MeanStdFilterConnector(inner, update_stats=True))
    overrides = config.evaluation_config
    if overrides is None or isinstance(overrides, dict):
        config.evaluation(evaluation_config=_frozen_in_evaluation(overrides, inner))
    else:  # an AlgorithmConfig given as evaluation_config
        overrides.env_runners(
            env_to_module_connector=MeanStdFilterConnector(inner, update_stats=False)
        )
    return config


def mean_std_filter_settings(settings: Dict[str, Any]) -> Dict[str, Any]:
    """`install_mean_std_filter` for a settings dict (a YAML tuned example's config, which
    may hold Tune search spaces and so cannot become a config object): a new dict.

    Reads the user's connector under RLlib's name or the attribute name; installing
    twice does nothing more.
    """
    inner = settings.get("_env_to_module_connector", settings.get("env_to_module_connector"))
    if isinstance(inner, MeanStdFilterConnector):
        return dict(settings)
    out = {k: v for k, v in settings.items() if k != "env_to_module_connector"}
    out["_env_to_module_connector"] = MeanStdFilterConnector(inner, update_stats=True)
    out["evaluation_config"] = _frozen_in_evaluation(settings.get("evaluation_config"), inner)
    return out


def _frozen_in_evaluation(overrides: Optional[Dict[str, Any]], inner) -> Dict[str, Any]:
    """Evaluation overrides (a dict) with the filter frozen after ``inner``'s pieces."""
    overrides = dict(overrides or {})
    # (update_from_dict sets attributes by name: the private one is the setting.)
    overrides["_env_to_module_connector"] = MeanStdFilterConnector(inner, update_stats=False)
    return overrides
