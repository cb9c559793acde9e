"""Every name DEPO shares between its parts, in one place; imports the standard library only.

Metric keys (README.md, "Metric keys"), batch columns, aggregation names, setting
values and checkpoint state keys. Tests, the workflow tools and users import them
from here. K is the ensemble size (``num_policies``); k is a member's index.
"""

import re
from typing import Optional

# ---- metric keys ---------------------------------------------------------------
# result["learners"]["default_policy"][member_key(k, NAME)], and without the
# member prefix the mean over members where README says so.
TASK_LOSS = "task_loss"
DIVERSITY_LOSS = "diversity_loss"
VF_LOSS = "vf_loss"
DVN_LOSS = "dvn_loss"
KL = "kl"
# KL(pi_k_old || pi_k), member k's own step this iteration: logged per member where
# pi_k_old is computed (kl_reference="own" or kl_adaptation="own_step"), not otherwise.
STEP_KL = "step_kl"
MEAN_RATIO = "mean_ratio"
DIVERSITY_REWARD_MEAN = "diversity_reward_mean"
OBJECTIVE_SIMILARITY = "objective_similarity"
KL_COEFF = "kl_coeff"
# The KL target PPO's rule adapted every member's kl_coeff against this iteration:
# logged (once, no member prefix) where ``kl_target_schedule`` is set.
KL_TARGET = "kl_target"
# The KL PPO's rule read for member k this iteration (``kl_adaptation``'s KL, its mean
# over the minibatches or, with ``kl_window="last"``, the last minibatch's): logged
# per member where ``use_kl_loss``.
KL_SIGNAL = "kl_signal"
# Diagnostics, measured once per iteration before the update on every row:
# (1/K) sum_i ||mu_k(s) - mu_i(s)||^2 against the *current* members (how far apart
# the ensemble is, unlike the diversity reward, which is against delayed targets),
# and the fraction of member k's action-mean components outside the executed bounds.
MEMBER_SPREAD = "member_spread"
MEANS_OUT_OF_BOUNDS = "means_out_of_bounds"
# Member k's exploration noise, exp(log_std_k) averaged over the action dimensions
# (and over the iteration's minibatches): how far it still explores. Logged for the
# study's exploration collapse (docs/learning.md, round 18).
ACTION_STD = "action_std"
# Minibatch steps skipped this iteration because a gradient was not finite: per
# member under member_key(k, ...), summed over members without the prefix.
SKIPPED_UPDATES = "num_skipped_updates"
# sqrt(Var[R] + 1e-8), the running std of the discounted return that divided this
# iteration's rewards (``return_scaling=True`` only; DEPO, IPPO and ppo_config_like's PPO).
RETURN_SCALE = "return_scale"
# The adapted beta of the "extra_loss" / "adaptive_bisector" fusions (Fig. 6 ablations).
BETA = "beta"
# Member k's global gradient norm before clipping: its actor's (the Eq. 20 fused
# gradient with diversity), its critic's and its DVN's, each on its own whatever
# ``grad_clip_scope`` clips (mean over the iteration's minibatches).
ACTOR_GRAD_NORM = "actor_grad_norm"
CRITIC_GRAD_NORM = "critic_grad_norm"
DVN_GRAD_NORM = "dvn_grad_norm"
# The per-member statistics the learner logs every iteration (averaged over minibatches).
LEARNER_METRICS = (
    TASK_LOSS,
    DIVERSITY_LOSS,
    VF_LOSS,
    DVN_LOSS,
    KL,
    MEAN_RATIO,
    DIVERSITY_REWARD_MEAN,
    MEMBER_SPREAD,
    MEANS_OUT_OF_BOUNDS,
    ACTION_STD,
    OBJECTIVE_SIMILARITY,
    ACTOR_GRAD_NORM,
    CRITIC_GRAD_NORM,
    DVN_GRAD_NORM,
)
MEMBER_LEARNER_METRICS = LEARNER_METRICS + (KL_COEFF,)
# What only the diversity regularisation computes (absent without it, or without the DVN).
DIVERSITY_METRICS = (
    DIVERSITY_LOSS,
    DVN_LOSS,
    DIVERSITY_REWARD_MEAN,
    OBJECTIVE_SIMILARITY,
    DVN_GRAD_NORM,
)
# What only the DVN computes (absent with use_dvn=False).
DVN_METRICS = (DVN_LOSS, DVN_GRAD_NORM)
# result["env_runners"][member_key(k, ...)]
EPISODE_RETURN_MEAN = "episode_return_mean"
NUM_ENV_STEPS_SAMPLED_MEMBER = "num_env_steps_sampled"
MEMBER_RETURN_KEY = re.compile(r"^member_(\d+)/" + re.escape(EPISODE_RETURN_MEAN) + "$")


def member_key(k: int, name: str) -> str:
    """``member_{k}/{name}``: the key of member k's copy of a metric."""
    return f"member_{k}/{name}"


def behaviour_key(i: int, num_policies: int, name: str) -> str:
    """The key of a training-sampling metric of behaviour policy ``i``: member i's
    (`member_key`) for ``i < K``, ``ensemble/{name}`` for the Eq. 6 ensemble (i = K,
    ``num_ensemble_envs``)."""
    return member_key(i, name) if i < num_policies else ensemble_key(name)


def ensemble_key(name: str) -> str:
    """``ensemble/{name}``: the key of the Eq. 6 ensemble's training-sampling metric."""
    return f"{ENSEMBLE_EVAL}/{name}"


def member_name(k: int) -> str:
    """``member_{k}``: member k's entry in evaluation results."""
    return f"member_{k}"


# ---- aggregations (Eq. 6, Table 3) ---------------------------------------------
# The config's ``aggregation`` values; "average" is Eq. 6 ("ensemble" is accepted too).
AVERAGE = "average"
AGGREGATIONS = (AVERAGE, "median", "elite", "voting")
# Their names in evaluation results (result["evaluation"][name]) and on the command
# line's output: Eq. 6's average is reported as "ensemble".
ENSEMBLE_EVAL = "ensemble"
EVAL_AGGREGATIONS = (ENSEMBLE_EVAL, "median", "elite", "voting")


def result_name(aggregation: str) -> str:
    """The evaluation-result name of an aggregation ("average" -> "ensemble")."""
    return ENSEMBLE_EVAL if aggregation in (AVERAGE, ENSEMBLE_EVAL) else aggregation


def aggregation_name(name: str) -> Optional[str]:
    """The config spelling of an aggregation or result name, None if it is neither."""
    if name in (AVERAGE, ENSEMBLE_EVAL):
        return AVERAGE
    return name if name in AGGREGATIONS else None


# What an evaluation may score (`DEPOConfig.evaluation(evaluation_policies=...)`).
MEMBERS = "members"
EVALUATION_POLICIES = (MEMBERS,) + EVAL_AGGREGATIONS
DEFAULT_EVALUATION_POLICIES = (MEMBERS, ENSEMBLE_EVAL)

# ---- setting values ---------------------------------------------------------------
FUSIONS = ("bisector", "extra_loss", "adaptive_bisector")
KL_REFERENCES = ("behaviour", "own")
KL_ADAPTATIONS = ("penalty", "own_step")
# Which minibatches' KL the adaptive rule reads: their mean, or the last one (RLlib's PPO).
KL_WINDOWS = ("mean", "last")
GRAD_CLIP_SCOPES = ("member", "network")
OBSERVATION_FILTERS = ("NoFilter", "MeanStdFilter")
LEARNER_PRECISIONS = ("fp32", "bf16")
# DEPO's default networks (the learning study's, PPO's MuJoCo ones): two hidden
# layers of 64 tanh units. The paper's are 256x256 ReLU (`DEPOConfig.paper()`).
DEFAULT_HIDDENS = (64, 64)
DEFAULT_ACTIVATION = "tanh"

# ---- batch columns ------------------------------------------------------------------
# Written at sampling time: the index of the behaviour member.
MEMBER_INDEX_COLUMN = "depo_member_index"
# Keys of the RL module's `forward_train` output.
MEANS = "depo_means"
LOG_STD = "depo_log_std"
DVN_VALUES = "depo_dvn_values"
# Added by the learner connector (`DEPOAdvantages`), (N, K) unless noted.
DIV_REWARDS = "depo_div_rewards"
DIV_ADVANTAGES = "depo_div_advantages"
DIV_VALUE_TARGETS = "depo_div_value_targets"
# bool: row b is in member k's bootstrap subset ("w/ Mask" ablation).
BOOTSTRAP_MASK = "depo_bootstrap_mask"
# (N, K, A) action means and log-stds of every member before this iteration's
# update, on every row: pi_k_old of ``kl_reference="own"``.
OLD_MEANS = "depo_old_means"
OLD_LOG_STD = "depo_old_log_std"
# The diagnostics MEMBER_SPREAD and MEANS_OUT_OF_BOUNDS per row and member.
MEMBER_SPREAD_COLUMN = "depo_member_spread"
OUT_OF_BOUNDS_COLUMN = "depo_means_out_of_bounds"

# ---- checkpoint state keys ------------------------------------------------------------
KL_COEFFS_STATE_KEY = "depo_kl_coeffs"  # learner: per-member KL coefficients
FUSION_STATE_KEY = "depo_fusion"  # learner: adaptive fusion beta and its history
RNG_STATE_KEY = "depo_rng"  # learner and env runner: the process's random generators
RESUME_STATE_KEY = "depo_resume"  # env runner: RNGs, envs, in-progress episodes
RETURN_SCALING_STATE_KEY = "depo_return_scaling"  # learner: return statistics (return_scaling)
REMOTE_RESUME_STATE_KEY = "depo_remote_env_runners"  # algorithm: remote runners' resume states
