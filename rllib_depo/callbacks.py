"""Env-runner callback: per-member episode returns (``member_{k}/episode_return_mean``)."""

import math

from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule


def unwrap_module(module):
    """The DEPO RLModule inside an env runner's (Multi)RLModule."""
    if isinstance(module, MultiRLModule):
        return module[DEFAULT_MODULE_ID]
    return module


def log_member_episode_return(*, episode, env_runner, metrics_logger, env_index, rl_module, **kwargs):
    """``on_episode_end``: credit the return of sub-env j's episode to member ``j mod K``.

    Logged only while members act on their own env copies (training sampling),
    with the same smoothing window as RLlib's ``episode_return_mean``.
    """
    module = unwrap_module(rl_module)
    if getattr(module, "policy_mode", "n/a") is not None or not hasattr(module, "num_members"):
        return
    ret = episode.get_return() + sum(c.get_return() for c in kwargs.get("prev_episode_chunks") or [])
    config = env_runner.config
    window = max(1, int(math.ceil(config.metrics_num_episodes_for_smoothing / (config.num_env_runners or 1))))
    member = env_index % module.num_members
    metrics_logger.log_value(f"member_{member}/episode_return_mean", ret, window=window)
