"""Observation normalisation on RLlib's new API stack: its `MeanStdFilter` connector.

RLlib 2.61 still has the old stack's ``observation_filter`` setting
(``.env_runners(observation_filter="MeanStdFilter")``) but ignores it on the new
stack, where normalisation is the env-to-module connector piece
`ray.rllib.connectors.env_to_module.MeanStdFilter`. DEPO and IPPO honour the
setting themselves (`DEPOConfig.build_env_to_module_connector`); for any other
algorithm (RLlib's PPO built by `ppo_config_like`, a YAML tuned example with
``run: PPO``) `install_mean_std_filter` puts the same piece into the config.

Either way training env runners update the running mean and std; evaluation
env runners only apply the training statistics (``update_stats=False``), so
evaluating never moves them. RLlib 2.61 does not deliver those statistics to
evaluation env runners (`sync_evaluation_connector_states` says why and does it):
DEPO and IPPO call it in ``evaluate``, and `install_mean_std_filter` adds it as an
``on_evaluate_start`` callback for other algorithms. The filter's state is part of
every env runner's state, hence of checkpoints and exact resume.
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


def sync_evaluation_connector_states(algorithm) -> None:
    """Gives every evaluation env runner the training connector states (e.g. the
    `MeanStdFilter` statistics), before it samples.

    RLlib 2.61's ``Algorithm.evaluate`` loses them in both layouts:
    - a local evaluation runner (``evaluation_num_env_runners=0``): its sync returns
      early ("the local runner holds the reference state"), true of a training group
      but not of the evaluation group's own local runner;
    - remote evaluation runners: it sends the weights and then the connector states as
      two asynchronous requests, and with ``max_requests_in_flight_per_env_runner=1``
      (the default) the actor manager drops the second while the first is in flight,
      so the runners evaluate with their initial (zero-count) statistics.
    The training group's local runner holds the merged training state; this sets it on
    the evaluation runners with blocking calls, ordered after the weights.
    """
    from ray.rllib.core import COMPONENT_ENV_TO_MODULE_CONNECTOR, COMPONENT_MODULE_TO_ENV_CONNECTOR

    group = getattr(algorithm, "eval_env_runner_group", None)
    source = algorithm.env_runner
    if group is None or source is None:
        return
    state = source.get_state(
        components=[COMPONENT_ENV_TO_MODULE_CONNECTOR, COMPONENT_MODULE_TO_ENV_CONNECTOR]
    )
    if group.local_env_runner is not None:
        group.local_env_runner.set_state(state)
    if group.num_remote_env_runners() > 0:
        group.foreach_env_runner(lambda runner: runner.set_state(state), local_env_runner=False)


def sync_evaluation_filter(*, algorithm, **kwargs) -> None:
    """``on_evaluate_start`` callback: `sync_evaluation_connector_states` (RLlib calls it
    after its own, lost, sync and before the evaluation episodes)."""
    sync_evaluation_connector_states(algorithm)


def _with_evaluation_sync(callbacks) -> List[Any]:
    """The user's ``on_evaluate_start`` callbacks (None, one or a list) and ours, once."""
    fns = (
        []
        if callbacks is None
        else (list(callbacks) if isinstance(callbacks, (list, tuple)) else [callbacks])
    )
    return fns if sync_evaluation_filter in fns else fns + [sync_evaluation_filter]


def install_mean_std_filter(config):
    """Adds the filter to ``config``'s env runners (after the user's connector pieces),
    updating in training and frozen in evaluation; returns ``config``.

    For algorithms that do not honour ``observation_filter`` on the new stack
    (everything but DEPO and IPPO). Installing twice does nothing more.
    """
    config.callbacks_on_evaluate_start = _with_evaluation_sync(config.callbacks_on_evaluate_start)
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
    sync = _with_evaluation_sync(settings.get("callbacks_on_evaluate_start"))
    if isinstance(inner, MeanStdFilterConnector):
        return {**settings, "callbacks_on_evaluate_start": sync}
    out = {k: v for k, v in settings.items() if k != "env_to_module_connector"}
    out["callbacks_on_evaluate_start"] = sync
    out["_env_to_module_connector"] = MeanStdFilterConnector(inner, update_stats=True)
    out["evaluation_config"] = _frozen_in_evaluation(settings.get("evaluation_config"), inner)
    return out


def _frozen_in_evaluation(overrides: Optional[Dict[str, Any]], inner) -> Dict[str, Any]:
    """Evaluation overrides (a dict) with the filter frozen after ``inner``'s pieces."""
    overrides = dict(overrides or {})
    # (update_from_dict sets attributes by name: the private one is the setting.)
    overrides["_env_to_module_connector"] = MeanStdFilterConnector(inner, update_stats=False)
    return overrides
