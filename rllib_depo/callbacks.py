"""Env-runner callbacks: per-member episode returns and env steps.

``member_{k}/episode_return_mean`` and ``member_{k}/num_env_steps_sampled`` under
``result["env_runners"]``, logged while members act on their own env copies
(training sampling), not during evaluation; with ``num_ensemble_envs`` the same
two for the Eq. 6 ensemble's training env copies, ``ensemble/...``.
"""

import math

from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule

from rllib_depo.names import (
    EPISODE_RETURN_MEAN,
    MEMBER_INDEX_COLUMN,
    NUM_ENV_STEPS_SAMPLED_MEMBER,
    behaviour_key,
)
from rllib_depo.torch.depo_torch_rl_module import behaviour_member


def unwrap_module(module):
    """The DEPO RLModule inside an env runner's (Multi)RLModule."""
    if isinstance(module, MultiRLModule):
        return module[DEFAULT_MODULE_ID]
    return module


def log_member_episode_return(
    *, episode, env_runner, metrics_logger, env_index, rl_module, **kwargs
):
    """``on_episode_end``: credit the return of sub-env j's episode to the policy that
    drives it (`behaviour_member`: member ``j mod K``, or the ensemble).

    Logged only while members act on their own env copies (training sampling),
    with the same smoothing window as RLlib's ``episode_return_mean``.
    """
    module = unwrap_module(rl_module)
    if getattr(module, "policy_mode", "n/a") is not None or not hasattr(module, "num_policies"):
        return
    ret = episode.get_return() + sum(
        c.get_return() for c in kwargs.get("prev_episode_chunks") or []
    )
    config = env_runner.config
    window = max(
        1, int(math.ceil(config.metrics_num_episodes_for_smoothing / (config.num_env_runners or 1)))
    )
    k = module.num_policies
    member = behaviour_member(env_index, k, getattr(module, "num_ensemble_envs", 0))
    metrics_logger.log_value(behaviour_key(member, k, EPISODE_RETURN_MEAN), ret, window=window)


def log_member_steps(*, env_runner, metrics_logger, samples, **kwargs):
    """``on_sample_end``: the env steps each member sampled in this iteration (summed
    over env runners), from the behaviour-member column of each episode chunk."""
    module = unwrap_module(env_runner.module)
    if getattr(module, "policy_mode", "n/a") is not None or not hasattr(module, "num_policies"):
        return
    k = module.num_policies
    # Members 0..K-1, then the ensemble (index K) where it drives env copies.
    steps = [0] * (k + (1 if getattr(module, "num_ensemble_envs", 0) > 0 else 0))
    for episode in samples:
        if len(episode) > 0:
            steps[int(episode.get_extra_model_outputs(MEMBER_INDEX_COLUMN, indices=0))] += len(
                episode
            )
    for i, n in enumerate(steps):
        metrics_logger.log_value(
            # "sum" is this iteration's sum in RLlib 2.61 (its reduce clears the values);
            # the deprecated clear_on_reduce=True said the same and logged a warning per call.
            behaviour_key(i, k, NUM_ENV_STEPS_SAMPLED_MEMBER),
            n,
            reduce="sum",
        )
