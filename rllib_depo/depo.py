"""Diversity-regularized Ensemble Policy Optimization (DEPO) for RLlib's new API stack.

Paper: "Ensemble Policy Optimization with Diversity Regularization". Design
decisions the paper leaves open are settled in docs/design.md.

One training iteration:

1. Sampling (Sec. 3.2): member k acts alone in its own vector sub-envs
   (sub-env j is driven by member ``j mod K``) and collects about n = N/K steps;
   the behaviour member, its log-prob and its distribution inputs are stored
   per step.
2. The learner connector (`DEPOAdvantages`) forms the shared batch of all
   members' rows and computes behaviour-critic task advantages (Eq. 10),
   diversity rewards against delayed targets (Eqs. 19, 21) and DVN advantages.
3. The learner (`DEPOTorchLearner`) minimises the Two-side Clip loss (Eq. 18)
   and the diversity surrogate, fuses their gradients per member (Eq. 20),
   trains critics and DVNs, and Polyak-averages the targets (Eq. 21).
4. Evaluation scores the Eq. 6 ensemble and every member separately.
"""

import copy
import logging
from typing import Any, Dict, List, Optional

import numpy as np
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.ppo.ppo import PPO, PPOConfig
from ray.rllib.core import (
    COMPONENT_LEARNER_GROUP,
    COMPONENT_RL_MODULE,
    DEFAULT_MODULE_ID,
)
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EVALUATION_RESULTS,
)
from ray.rllib.utils.schedules.scheduler import Scheduler
from typing_extensions import Self

from rllib_depo.callbacks import log_member_episode_return, log_member_steps, unwrap_module
from rllib_depo.names import (
    AGGREGATIONS,
    DEFAULT_ACTIVATION,
    DEFAULT_EVALUATION_POLICIES,
    DEFAULT_HIDDENS,
    ENSEMBLE_EVAL,
    EPISODE_RETURN_MEAN,
    EVAL_AGGREGATIONS,
    EVALUATION_POLICIES,
    FUSIONS,
    GRAD_CLIP_SCOPES,
    KL_ADAPTATIONS,
    KL_REFERENCES,
    KL_WINDOWS,
    LEARNER_PRECISIONS,
    OBSERVATION_FILTERS,
    REMOTE_RESUME_STATE_KEY,
)
from rllib_depo.observation_filter import sync_evaluation_connector_states
from rllib_depo.spaces import probe_module_spaces

logger = logging.getLogger(__name__)


# DEPO's defaults, chosen by the learning study (benchmarks/learning.py, README
# "Results"): the PPO paper's MuJoCo settings (Schulman et al. 2017, Table 3: 2048-step
# batches, here 2000 = 5 env copies x 400, Adam 3e-4, 10 epochs of minibatch 64, gamma
# 0.99, lambda 0.95, clip 0.2; 64x64 tanh networks) shared with the PPO and IPPO
# baselines (`ppo_config_like` copies them), RLlib's adaptive KL penalty (0.2, target
# 0.01), observation normalisation, and the mechanisms the screening favoured: every
# critic on the whole shared batch (5x the rows of its own), no diversity
# regularisation (docs/learning.md).
DEFAULT_TRAINING = {
    "num_policies": 5,
    "train_batch_size": 2000,
    "minibatch_size": 64,
    "num_epochs": 10,
    "lr": 3e-4,
    "gamma": 0.99,
    "lambda_": 0.95,
    "clip_param": 0.2,
    "vf_clip_param": float("inf"),  # design.md §1: RLlib 2.61 clamps the squared error
    "entropy_coeff": 0.0,
    "use_kl_loss": True,
    "kl_coeff": 0.2,
    "kl_target": 0.01,
    "grad_clip": 10.0,
    "critic_on_shared_batch": True,
    "use_diversity": False,
    "bounded_diversity": False,
    "tau": 0.005,
    "kl_reference": "behaviour",
    "kl_adaptation": "own_step",  # the study's round 7 (docs/learning.md)
    # The KL rule reads the mean over the iteration's minibatches; RLlib's PPO reads the
    # last one's ("last"; the study's round 21 tests it).
    "kl_window": "mean",
    # The study's round 9: kl_target 0.1 falling linearly to 0.01 over the first 500k
    # env steps, then 0.01 (`kl_target_schedule`; setting kl_target alone clears it).
    "kl_target_schedule": [[0, 0.1], [500_000, 0.01]],
    # The study's round 13: each member's actor, critic and DVN clipped on their own.
    "grad_clip_scope": "network",
    "use_dvn": True,
    "use_delayed_update": True,
    "use_two_side_clip": True,
    "normalize_advantages": True,
}
# What the settings' checks accept as a number (bool excluded where it matters).
NUMBER_TYPES = (int, float, np.integer, np.floating)
DEFAULT_MODEL = {"fcnet_hiddens": list(DEFAULT_HIDDENS), "fcnet_activation": DEFAULT_ACTIVATION}
DEFAULT_OBSERVATION_FILTER = "MeanStdFilter"

# The paper's settings (Tables 6 and 7, Hopper column where they differ per env, and
# its mechanisms as Secs. 3.4-3.5 and Eqs. 12-14, 19-21 have them): `DEPOConfig.paper()`.
PAPER_TRAINING = {
    "num_policies": 5,
    "tau": 0.005,
    "kl_reference": "behaviour",
    "kl_adaptation": "penalty",
    "kl_target_schedule": None,
    "bounded_diversity": False,
    "grad_clip_scope": "member",
    "use_diversity": True,
    "use_dvn": True,
    "use_delayed_update": True,
    "use_two_side_clip": True,
    "normalize_advantages": True,  # Table 7 says False; Table 4 says it matters (design.md §1)
    "critic_on_shared_batch": False,
    "gamma": 0.99,
    "lambda_": 1.0,
    "lr": 1e-4,
    "kl_coeff": 1.0,
    "kl_target": 0.01,
    "grad_clip": 10.0,
    "vf_clip_param": float("inf"),  # design.md §1: RLlib 2.61 clamps the squared error
    "train_batch_size": 10000,
    "minibatch_size": 1024,
    "num_epochs": 20,
}
PAPER_MODEL = {"fcnet_hiddens": [256, 256], "fcnet_activation": "relu"}  # Sec. 4.1

# `DEPOConfig.to_dict` marker: num_envs_per_env_runner was not set, it follows K.
_FOLLOWS_K = "_num_envs_per_env_runner_follows_num_policies"


def elite_and_median(member_returns) -> "tuple[int, int]":
    """Table 3's members: the best one ("elite") and the median one (the lower middle
    one for even K). NaN returns rank last; ties keep the lower index first."""
    returns = np.asarray(member_returns, dtype=np.float64)
    ranked = np.argsort(np.where(np.isnan(returns), -np.inf, returns), kind="stable")
    return int(ranked[-1]), int(ranked[(len(ranked) - 1) // 2])


class DEPOConfig(PPOConfig):
    """Configuration of a DEPO algorithm; PPO's settings plus DEPO's.

    Defaults are the learning study's (``DEFAULT_TRAINING``, docs/design.md §2): K=5,
    the PPO paper's MuJoCo settings (batch 2000, minibatch 64, 10 epochs, lr 3e-4,
    gamma 0.99, lambda 0.95, clip 0.2, 64x64 tanh networks) with RLlib's adaptive KL
    penalty (0.2, adapted per member on its own step against a target falling from 0.1
    to 0.01 over the first 500k env steps), grad clip 10, tau
    0.005, observation filter on, every critic on the shared batch, diversity
    regularisation off. ``DEPOConfig.paper()`` gives the paper's (Tables 6 and 7,
    Hopper column; 256x256 ReLU; its mechanisms).

    Example:
        >>> from rllib_depo import DEPOConfig
        >>> config = (
        ...     DEPOConfig()
        ...     .environment("Hopper-v5")
        ...     .env_runners(num_env_runners=1, num_envs_per_env_runner=5)
        ...     .training(num_policies=5, train_batch_size=2000, minibatch_size=256)
        ... )
        >>> algo = config.build_algo()  # doctest: +SKIP
        >>> result = algo.train()  # doctest: +SKIP
    """

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or DEPO)
        # DEPO's settings and the PPO settings it sets differently: DEFAULT_TRAINING
        # (the learning study's; `DEPOConfig.paper()` for the paper's).
        self.aggregation = "average"
        # Ablations of Sec. 4.4 (off: the paper's DEPO).
        self.use_data_sharing = True
        self.fusion = "bisector"
        self.fusion_beta = 0.5
        self.beta_step = 0.05
        self.beta_window = 100
        self.use_bootstrap_masks = False
        self.bootstrap_mask_prob = 0.5
        self.use_value_replay = False
        # No floor under PPO's adapted KL coefficient (RLlib's and the paper's rule).
        self.kl_coeff_min = 0.0
        # Return-based reward scaling (`rllib_depo.return_scaling`; off: the paper's).
        self.return_scaling = False
        # Env copies the Eq. 6 ensemble drives in training, per K member copies (0: the paper's).
        self.num_ensemble_envs = 0
        # Learner arithmetic (`.learners(learner_precision=...)`).
        self.learner_precision = "fp32"
        # What an evaluation scores (`.evaluation(evaluation_policies=...)`).
        self.evaluation_policies = DEFAULT_EVALUATION_POLICIES
        for name, value in DEFAULT_TRAINING.items():
            setattr(self, name, copy.deepcopy(value))  # no config shares the schedule list
        # Observation normalisation (RLlib's MeanStdFilter connector; design.md §2).
        self.observation_filter = DEFAULT_OBSERVATION_FILTER
        # One env copy per member unless set: see `num_envs_per_env_runner`.
        self._num_envs_per_env_runner_user = None
        # Per-member episode returns and env steps.
        self.callbacks_on_episode_end = [log_member_episode_return]
        self.callbacks_on_sample_end = [log_member_steps]
        # Env runners whose checkpointed state resumes sampling exactly (RNGs, env
        # state, in-progress episodes; rllib_depo/env_runner.py).
        # `.env_runners(env_runner_cls=...)` replaces it.
        from rllib_depo.env_runner import DEPOEnvRunner

        self.env_runner_cls = DEPOEnvRunner

    @classmethod
    @override(PPOConfig)
    def from_state(cls, state: Dict[str, Any]) -> Any:
        """The config a checkpoint saved (``Algorithm.from_checkpoint``). A state from
        before ``kl_adaptation`` existed adapted each KL coefficient on the penalty's
        KL: it comes back with ``kl_adaptation="penalty"``, not today's default, so
        that such a checkpoint resumes the run it was saved from. Likewise a state
        from before ``kl_target_schedule`` existed had a constant ``kl_target``."""
        config = super().from_state(state)
        if isinstance(config, DEPOConfig) and "kl_adaptation" not in state:
            config.kl_adaptation = "penalty"
        if isinstance(config, DEPOConfig) and "kl_target_schedule" not in state:
            config.kl_target_schedule = None  # saved before the setting: constant kl_target
        return config

    @classmethod
    def paper(cls) -> "DEPOConfig":
        """The paper's DEPO: Tables 6 and 7 (Hopper column where they differ per env),
        256x256 ReLU networks, no observation filter, and its mechanisms (KL to the
        behaviour member, unbounded diversity, tau 0.005, one clip per member).

        Evaluation stays deterministic. The paper samples its test actions (Eq. 6,
        Table 3): ``.evaluation(evaluation_config={"explore": True})`` gives that
        protocol, where the Eq. 6 average of K samples has std sigma / sqrt(K) against
        each member's sigma.

        Example:
            >>> from rllib_depo import DEPOConfig
            >>> config = DEPOConfig.paper().environment("Walker2d-v5").training(lr=2e-4)
        """
        return (
            cls()
            .training(**PAPER_TRAINING)
            .env_runners(observation_filter="NoFilter")
            .rl_module(model_config=dict(PAPER_MODEL))
        )

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from rllib_depo.torch.depo_torch_rl_module import DEPOTorchRLModule

        return RLModuleSpec(module_class=DEPOTorchRLModule)

    @override(PPOConfig)
    def get_default_learner_class(self):
        if self.framework_str != "torch":
            raise ValueError(f"DEPO supports framework='torch' only; got {self.framework_str!r}.")
        from rllib_depo.torch.depo_torch_learner import DEPOTorchLearner

        return DEPOTorchLearner

    # ---- env copies follow K ---------------------------------------------------

    @property
    def num_envs_per_env_runner(self):
        """Env copies per env runner: K + ``num_ensemble_envs`` (one per member, plus the
        ensemble's) unless set explicitly.

        Resolved whenever it is read, so it follows ``num_policies`` however K is
        set: ``.training(num_policies=...)``, a dict config, or a Tune search
        (``tune.grid_search([2, 3])``) resolved after this config was written.
        """
        user = self.__dict__.get("_num_envs_per_env_runner_user")
        if user is None and self.__dict__.get("_num_envs_set_by_user"):
            user = self.__dict__.get("num_envs_per_env_runner")  # configs saved by rllib-depo 0.1.0
        if user is not None:
            return user

        def count(name, floor):  # the setting where it is a valid count (validate() says why not)
            x = self.__dict__.get(name)
            valid = isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= floor
            return x if valid else floor

        return count("num_policies", 1) + count("num_ensemble_envs", 0)

    @num_envs_per_env_runner.setter
    def num_envs_per_env_runner(self, value) -> None:
        self._num_envs_per_env_runner_user = value

    @override(AlgorithmConfig)
    def to_dict(self) -> Dict[str, Any]:
        # The resolved count for readers of the dict; the marker keeps it following K
        # through `update_from_dict` (Tune resolves K after this dict is written).
        config = super().to_dict()
        config["num_envs_per_env_runner"] = self.num_envs_per_env_runner
        config[_FOLLOWS_K] = self._num_envs_per_env_runner_user is None
        config.pop("_num_envs_per_env_runner_user", None)
        return config

    @override(AlgorithmConfig)
    def learners(self, *args, learner_precision: Optional[str] = NotProvided, **kwargs) -> Self:
        """RLlib's learner settings plus DEPO's ``learner_precision``.

        Args:
            learner_precision: "fp32" (default) or "bf16": the ensemble networks'
                forward and backward passes in the learner run under
                ``torch.autocast(dtype=torch.bfloat16)`` (a CPU with AVX512-BF16,
                AMX-BF16 or Arm BF16 instructions, or a CUDA GPU with bf16 support;
                refused elsewhere, where bf16 would be emulated and slower than
                fp32); log-probs, ratios, losses,
                Eq. 20 fusion, clipping, Polyak averaging (Eq. 21) and Adam stay in
                fp32 on fp32 weights. Env runners and the learner connector
                (advantages, diversity rewards) always compute in fp32.
            *args, **kwargs: `AlgorithmConfig.learners`.
        """
        super().learners(*args, **kwargs)
        if learner_precision is not NotProvided:
            self.learner_precision = learner_precision
        return self

    @override(AlgorithmConfig)
    def evaluation(self, *args, evaluation_policies=NotProvided, **kwargs) -> Self:
        """RLlib's evaluation settings plus DEPO's ``evaluation_policies``.

        Args:
            evaluation_policies: What each evaluation scores, each with
                ``evaluation_duration`` episodes: any of "members" (every member on
                its own; needed to choose the elite and median members of Table 3),
                "ensemble" (Eq. 6), "median", "elite", "voting". Default
                ("members", "ensemble"): K + 1 policies, i.e. (K + 1) x
                ``evaluation_duration`` episodes per evaluation (6 x 10 = 60 at
                K=5 and RLlib's default duration), against K + 4 for all. The
                configured ``aggregation`` (the deployed policy) is always scored, last,
                so that RLlib's ``evaluation/env_runners`` keys report it.
            *args, **kwargs: `AlgorithmConfig.evaluation`.
        """
        super().evaluation(*args, **kwargs)
        if evaluation_policies is not NotProvided:
            self.evaluation_policies = (
                (evaluation_policies,)
                if isinstance(evaluation_policies, str)
                else tuple(evaluation_policies)
            )
        return self

    def evaluated_policies(self):
        """(score the members?, aggregations to score in order, configured one last)."""
        configured = ENSEMBLE_EVAL if self.aggregation == "average" else self.aggregation
        chosen = set(self.evaluation_policies)
        aggregations = [a for a in EVAL_AGGREGATIONS if a in chosen and a != configured] + [
            configured
        ]
        return "members" in chosen, aggregations

    @override(AlgorithmConfig)
    def update_from_dict(self, config_dict: Dict[str, Any]) -> Self:
        """RLlib's, with every key checked first: an unknown key (``num_polices``) is an
        error naming the nearest valid one, ``model_config`` sets the model config
        and the old stack's ``model`` is refused with the fix (`rllib_depo.config_keys`).
        A dict that sets ``kl_target`` and not ``kl_target_schedule`` gets that constant
        target, as ``.training(kl_target=...)`` does, not the default schedule."""
        from rllib_depo.config_keys import to_attribute_names, unknown_key_message

        # An AlgorithmConfig passed as a dict (RLlib's `default_resource_request` does):
        # its `to_dict()` holds the settings as written.
        config_dict = (
            config_dict.to_dict() if isinstance(config_dict, AlgorithmConfig) else dict(config_dict)
        )
        if "model" in config_dict and config_dict["model"] == self.model:
            del config_dict["model"]  # the unused old-stack default, as `to_dict` writes it
        follows_k = config_dict.pop(_FOLLOWS_K, False)
        config_dict.pop("_num_envs_set_by_user", None)  # configs saved by rllib-depo 0.1.0
        for key in config_dict:
            problem = unknown_key_message(
                str(key), type(self), f"{type(self).__name__} dict config"
            )
            if problem:
                raise ValueError(problem)
        super().update_from_dict(to_attribute_names(config_dict))
        if follows_k:
            self._num_envs_per_env_runner_user = None
        if "kl_target" in config_dict and "kl_target_schedule" not in config_dict:
            # A constant target asked for (Tune, YAML), as `.training(kl_target=...)`.
            self.kl_target_schedule = None
        return self

    @override(AlgorithmConfig)
    def get_evaluation_config_object(self) -> Optional[AlgorithmConfig]:
        eval_config = super().get_evaluation_config_object()
        user = self.evaluation_config
        if eval_config is None or isinstance(user, AlgorithmConfig):
            return eval_config
        user = user if isinstance(user, dict) else {}
        if "num_envs_per_env_runner" not in user:
            # Episode-based evaluation keeps the first N episodes that finish: with
            # several env copies per runner short ones (early falls) finish first and
            # long ones are dropped. One copy per evaluation runner scores members
            # and aggregations without that bias (set it in evaluation_config to change).
            eval_config.num_envs_per_env_runner = 1
        if "explore" not in user:
            # Deterministic evaluation (means; Eq. 6 averages the means). Exploring,
            # the Eq. 6 average of K samples has std sigma/sqrt(K) against each
            # member's sigma, which alone would favour the ensemble.
            eval_config.explore = False
        return eval_config

    @override(AlgorithmConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        """RLlib's pipeline, with RLlib's `MeanStdFilter` after the user's pieces when
        ``observation_filter="MeanStdFilter"`` (which RLlib's new stack ignores).
        Evaluation env runners apply the synced statistics without updating them."""
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        if self.observation_filter == "MeanStdFilter":
            from ray.rllib.connectors.env_to_module import AddObservationsFromEpisodesToBatch

            from rllib_depo.observation_filter import mean_std_filter

            piece = mean_std_filter(update_stats=not self.in_evaluation)
            if self.add_default_connectors_to_env_to_module_pipeline:
                pipeline.insert_before(AddObservationsFromEpisodesToBatch, piece)
            else:
                pipeline.append(piece)
        return pipeline

    @override(AlgorithmConfig)
    def callbacks(
        self, *args, on_episode_end=NotProvided, on_sample_end=NotProvided, **kwargs
    ) -> Self:
        super().callbacks(
            *args, on_episode_end=on_episode_end, on_sample_end=on_sample_end, **kwargs
        )
        # Keep DEPO's per-member logging first, next to the user's callbacks.
        for attr, fn in (
            ("callbacks_on_episode_end", log_member_episode_return),
            ("callbacks_on_sample_end", log_member_steps),
        ):
            fns = getattr(self, attr)
            fns = [] if fns is None else (list(fns) if isinstance(fns, (list, tuple)) else [fns])
            if fn not in fns:
                fns.insert(0, fn)
            setattr(self, attr, fns)
        return self

    @override(PPOConfig)
    def training(
        self,
        *,
        num_policies: Optional[int] = NotProvided,
        tau: Optional[float] = NotProvided,
        use_diversity: Optional[bool] = NotProvided,
        use_dvn: Optional[bool] = NotProvided,
        use_delayed_update: Optional[bool] = NotProvided,
        use_two_side_clip: Optional[bool] = NotProvided,
        normalize_advantages: Optional[bool] = NotProvided,
        critic_on_shared_batch: Optional[bool] = NotProvided,
        aggregation: Optional[str] = NotProvided,
        use_data_sharing: Optional[bool] = NotProvided,
        fusion: Optional[str] = NotProvided,
        fusion_beta: Optional[float] = NotProvided,
        beta_step: Optional[float] = NotProvided,
        beta_window: Optional[int] = NotProvided,
        use_bootstrap_masks: Optional[bool] = NotProvided,
        bootstrap_mask_prob: Optional[float] = NotProvided,
        use_value_replay: Optional[bool] = NotProvided,
        kl_reference: Optional[str] = NotProvided,
        kl_adaptation: Optional[str] = NotProvided,
        kl_window: Optional[str] = NotProvided,
        kl_coeff_min: Optional[float] = NotProvided,
        kl_target_schedule: Optional[List[List[float]]] = NotProvided,
        bounded_diversity: Optional[bool] = NotProvided,
        grad_clip_scope: Optional[str] = NotProvided,
        return_scaling: Optional[bool] = NotProvided,
        num_ensemble_envs: Optional[int] = NotProvided,
        **kwargs,
    ) -> Self:
        """Sets DEPO's training settings (and, through ``**kwargs``, PPO's).

        Args:
            num_policies: Ensemble size K (paper: 5; Table 2 studies 1, 3, 5, 10).
                Each member gets N/K of the N sampled steps. Unless you set
                ``num_envs_per_env_runner`` yourself, it follows K so that every
                member drives its own env copy on every env runner.
            tau: Polyak coefficient of the delayed-update targets, Eq. 21
                (paper: 0.005), in (0, 1]. 1.0 makes the target the latest actor.
            use_diversity: Diversity regularisation (Sec. 3.5: diversity reward,
                DVN, FDM fusion). False (default; the paper: True) trains on the
                task gradient only.
            use_dvn: Estimate diversity advantages with the Diversity Value
                Network (paper: True). False uses the discounted diversity
                return, which Table 4 shows has high variance.
            use_delayed_update: Measure diversity against the delayed-update
                targets (Eq. 21, paper: True); False uses the current members.
            use_two_side_clip: Two-side Clip surrogate, Eq. 18 (paper: True);
                False uses PPO's clip, Eq. 5, with the same ratio.
            normalize_advantages: Standardise task advantages over the shared
                batch and diversity advantages per member. Table 7 says False,
                yet Table 4 shows removing normalisation drops Walker2d from
                6179 to 1105; this project defaults to True (docs/design.md §1).
            critic_on_shared_batch: Train critic k on the whole shared batch
                instead of the rows member k collected (default True; the paper:
                False, critic k estimates v_{pi_k}, Eq. 2, from its own rows).
            aggregation: How the deployed (checkpointed) module acts at test time
                (Eq. 6, Table 3): "average" (default; sampled actions averaged
                when exploring, means when not), "median" / "elite" (the one
                member with the median / best latest evaluation return; the
                average until the first evaluation), "voting" (at each state the
                member whose critic value is highest; with critic_on_shared_batch the
                critics learn one target and barely differ, docs/learning.md round
                31). Evaluation reports all.
            use_data_sharing: Train every member on the shared batch (default).
                False ("w/o Sharing", Fig. 6): each member's actor and DVN losses
                use only the rows it collected.
            fusion: How g_t and g_d combine: "bisector" (Eq. 20, default),
                "extra_loss" (g_t + beta g_d, Hong et al. 2018) or
                "adaptive_bisector" ((1-beta) Z(g_t) + beta Z(g_d), "w/ Ada. Div.").
            fusion_beta: Initial beta of the two adaptive fusions (0.5).
            beta_step: Beta moves by this much per iteration (paper: 0.05): up
                when a member's diversity is below its mean over the last
                `beta_window` iterations, down otherwise.
            beta_window: Iterations in that running mean (paper: 100).
            use_bootstrap_masks: "w/ Mask" (Table 4, Osband et al. 2016): each
                member trains on its own random subset of the rows, drawn per
                iteration with probability `bootstrap_mask_prob` (0.5).
            bootstrap_mask_prob: Probability that a row is in a member's subset.
            use_value_replay: "Value Replay" (Sec. 4.4): member k's task
                advantages come from its own critic on every row (A_{pi_k})
                instead of the behaviour member's (A_{pi_i}, Eq. 10).
            kl_reference: What the KL penalty of member k's task loss measures.
                "behaviour" (the paper): KL(pi_i || pi_k) on every shared row, i
                the row's behaviour member, as the bound of Eqs. 11-14 has it. On
                the shared batch that pulls every member toward the others.
                "own": KL(pi_k_old || pi_k) on every row, pi_k_old being member k
                before this iteration's update (computed once per iteration): a
                trust region for each member's own step that does not pull members
                together. Both adapt ``kl_coeff`` per member against ``kl_target``.
            kl_adaptation: Which KL PPO's adaptive rule (coefficient x1.5 above 2
                ``kl_target``, x0.5 below half of it) reads for member k.
                "own_step" (default): KL(pi_k_old || pi_k), the size of member k's
                own step this iteration, as PPO's rule measures it for PPO, where
                the behaviour policy is the old one. "penalty" (the paper's and
                RLlib's): the KL the penalty measures. The two differ with
                ``kl_reference="behaviour"``: there the penalty's KL includes the
                gap between members, which no step of member k removes, so a
                coefficient it drives can grow and hardly shrink (the learning
                study: 1.1-2.6 at 1M steps for DEPOConfig()'s members, where PPO
                on the same settings sat at 0.05-0.3 at 300k).
                The penalty still measures ``kl_reference``'s KL. Which of the
                iteration's minibatches the rule reads is ``kl_window``.
            kl_window: Which minibatches' KL (``kl_adaptation``'s) PPO's adaptive
                rule reads, once per iteration. "mean" (default): the mean over all
                of the iteration's minibatches, early ones (near the old policy)
                included. "last": the KL of the iteration's last minibatch, as
                RLlib's PPO reads it (``MetricsLogger.peek`` of a window-1 stat);
                after the epochs that is near the whole step's KL; in the learning
                study's one-member pilots (docs/learning.md, round 21) it was above
                the mean in 67-96% of iterations, so at one ``kl_target`` "last"
                holds a member to a smaller step. With several learners each reads
                the mean over learners of the chosen KL.
            kl_coeff_min: A floor under each member's KL coefficient: after PPO's
                rule (x1.5 / x0.5) the coefficient is max(its new value,
                ``kl_coeff_min``). Default 0.0, no floor (RLlib's and the paper's
                rule). It keeps the KL term from fading where every step is small,
                e.g. with ``lr`` annealed to 0 (the learning study's round 28: the
                coefficient fell 10-16x late in training), and it removes the
                float32 fixed point at 0 that halving reaches (a floor > 0; see
                ``kl_target_schedule``). At most ``kl_coeff`` (the coefficient's
                start), so the floor never raises a coefficient the rule did not
                lower (a floor above the default start, 0.2, needs ``kl_coeff``
                raised with it); 0.0 where ``use_kl_loss`` is False. Not copied
                to PPO by ``ppo_config_like`` (RLlib's PPO has no floor).
            kl_target_schedule: ``kl_target`` as a function of the env steps
                sampled so far, in RLlib's schedule format (as ``lr`` takes it):
                ``[[0, 0.1], [500_000, 0.01]]`` moves the target linearly from 0.1
                to 0.01 over the first 500k steps and holds the last value after.
                PPO's rule reads it once per iteration at the lifetime env steps
                sampled (``num_env_steps_sampled_lifetime``), the step count RLlib's
                ``lr`` schedules read. Default ``[[0, 0.1], [500_000, 0.01]]``, the
                learning study's round 9 (chosen at 1M env steps). None (the
                paper's and RLlib's): the constant ``kl_target``. When set it
                replaces ``kl_target``; setting ``kl_target`` without it (here or in
                a dict config) clears it, for that constant target.
                ``ppo_config_like`` copies the constant ``kl_target`` (PPO's target
                is a constant), and IPPO uses the constant too. A target that starts
                far above the step's KL lets PPO's rule halve ``kl_coeff`` every
                iteration, down to 0 in float32, where x1.5 cannot raise it again
                (RLlib's rule has the same fixed point): with
                ``use_two_side_clip=False`` and this default the study's two one-member
                pilots lost their penalty (below 1e-6 from iteration 18, 0 from 148;
                docs/learning.md, round 22).
            bounded_diversity: Measure Eq. 19 on action means clipped to the
                bounds the env enforces ([-1, 1] under RLlib's
                ``normalize_actions``, else the action space's bounds), so that
                diversity out of bounds earns nothing, and average clipped means
                in Eq. 6 (the actions members would execute). Paper: False.
            grad_clip_scope: What one ``grad_clip`` global-norm clip covers.
                "member" (the paper's single clip per member): member k's actor,
                critic and DVN together, so a large critic gradient (raw MuJoCo
                returns) shrinks the actor's step. "network" (the default since
                round 13 of the learning study): member k's actor, critic and DVN
                are each clipped to ``grad_clip`` on their own.
            return_scaling: Divide the rewards the learner trains on by the running
                standard deviation of the discounted return, clipped to +-10 (the
                MuJoCo practice of baselines' / SB3's ``VecNormalize`` and CleanRL's
                PPO; `rllib_depo.return_scaling`). Episode returns, evaluation and
                metrics keep the env's rewards; the statistics are checkpointed
                with the learner, and ``return_scale`` logs the divisor. Default
                False (the paper has none); ``ppo_config_like`` gives PPO the same.
                One learner only (``num_learners`` 0 or 1): each learner would keep
                its own statistics.
            num_ensemble_envs: Env copies that the Eq. 6 ensemble drives in
                training, for every K env copies the members drive (default 0, the
                paper's: members only). Sub-env j of an env runner is driven by
                member ``j mod (K + E)`` where that is below K, else by the ensemble:
                the Gaussian around the average of the members' (executed, with
                ``bounded_diversity``) means, with the members' geometric-mean std.
                Its rows join the shared batch like a member's: every member trains
                on them with the ratio pi_k / pi_ensemble (Eqs. 9-10), their
                advantages use the mean of the K critics, and they train no critic
                unless ``critic_on_shared_batch``. Members then learn on the states
                the deployed average visits. Needs ``use_data_sharing``; unless set,
                ``num_envs_per_env_runner`` becomes K + E. Not in the paper.
            **kwargs: PPO and AlgorithmConfig training settings. DEPO's defaults
                (``DEFAULT_TRAINING``) differ from PPO's: ``kl_coeff`` 0.2
                (adapted per member on its own step, ``kl_adaptation``, against
                ``kl_target_schedule``'s 0.1 falling to 0.01; ``kl_target`` 0.01
                where that is None), ``grad_clip`` 10
                (per network of each member, ``grad_clip_scope``), ``lr`` 3e-4,
                ``lambda_`` 0.95,
                ``train_batch_size`` 2000, ``minibatch_size`` 64, ``num_epochs``
                10, ``vf_clip_param`` inf. ``entropy_coeff`` (0) adds an entropy bonus to
                the task loss.

        Returns:
            This updated config.
        """
        super().training(**kwargs)
        if "kl_target" in kwargs and kl_target_schedule is NotProvided:
            # A constant target asked for: the default schedule would override it.
            self.kl_target_schedule = None
        if num_policies is not NotProvided:
            self.num_policies = num_policies
        for name, value in (
            ("tau", tau),
            ("use_diversity", use_diversity),
            ("use_dvn", use_dvn),
            ("use_delayed_update", use_delayed_update),
            ("use_two_side_clip", use_two_side_clip),
            ("normalize_advantages", normalize_advantages),
            ("critic_on_shared_batch", critic_on_shared_batch),
            ("aggregation", aggregation),
            ("use_data_sharing", use_data_sharing),
            ("fusion", fusion),
            ("fusion_beta", fusion_beta),
            ("beta_step", beta_step),
            ("beta_window", beta_window),
            ("use_bootstrap_masks", use_bootstrap_masks),
            ("bootstrap_mask_prob", bootstrap_mask_prob),
            ("use_value_replay", use_value_replay),
            ("kl_reference", kl_reference),
            ("kl_adaptation", kl_adaptation),
            ("kl_window", kl_window),
            ("kl_coeff_min", kl_coeff_min),
            ("kl_target_schedule", kl_target_schedule),
            ("bounded_diversity", bounded_diversity),
            ("grad_clip_scope", grad_clip_scope),
            ("return_scaling", return_scaling),
            ("num_ensemble_envs", num_ensemble_envs),
        ):
            if value is not NotProvided:
                setattr(self, name, value)
        return self

    @property
    @override(PPOConfig)
    def _model_config_auto_includes(self) -> Dict[str, Any]:
        return super()._model_config_auto_includes | {
            "num_policies": self.num_policies,
            "aggregation": self.aggregation,
            "bounded_diversity": self.bounded_diversity,
            "num_ensemble_envs": self.num_ensemble_envs,
            # The DVN's values enter the loss only with both (Eq. 19's advantages).
            "train_dvn": bool(self.use_diversity and self.use_dvn),
            "normalize_actions": self.normalize_actions,
            "fcnet_hiddens": list(DEFAULT_HIDDENS),
            "fcnet_activation": DEFAULT_ACTIVATION,
        }

    def _validate_kl_coeff_min(self) -> None:
        """``kl_coeff`` a finite number >= 0 where the KL penalty is on; ``kl_coeff_min``
        a finite number in [0, ``kl_coeff``], and 0 where the penalty is off."""

        def finite_non_negative(x):
            return not isinstance(x, bool) and isinstance(x, NUMBER_TYPES) and 0 <= x < np.inf

        floor, start = self.kl_coeff_min, self.kl_coeff
        if not finite_non_negative(floor):
            self._value_error(
                f"kl_coeff_min={floor!r} must be a finite number >= 0: the floor under each "
                "member's KL coefficient after PPO's rule. Use e.g. "
                "`.training(kl_coeff_min=0.05)`, or 0.0 for no floor."
            )
        if not self.use_kl_loss:
            if floor > 0:
                self._value_error(
                    f"kl_coeff_min={floor!r} has no effect with use_kl_loss=False: there is "
                    "no KL coefficient to floor. Drop it (kl_coeff_min=0.0) or turn the "
                    "KL penalty on."
                )
            return
        if not finite_non_negative(start):
            self._value_error(
                f"kl_coeff={start!r} must be a finite number >= 0: the KL penalty's starting "
                "coefficient, which PPO's rule then adapts per member (e.g. 0.2)."
            )
        if floor > start:
            self._value_error(
                f"kl_coeff_min={floor!r} is above kl_coeff={start!r}, the coefficient's "
                "start: the floor would raise it before PPO's rule ever lowered it. Set "
                f"kl_coeff to at least {floor!r} (e.g. `.training(kl_coeff={floor!r}, "
                f"kl_coeff_min={floor!r})`) or lower kl_coeff_min."
            )

    def _validate_kl_target(self) -> None:
        """``kl_target`` a positive number; ``kl_target_schedule`` None or RLlib's
        ``[[0, target], [env steps, target], ...]`` with positive targets and env
        steps that do not decrease, used where the KL penalty is on."""
        target = self.kl_target
        if isinstance(target, bool) or not isinstance(target, NUMBER_TYPES) or not target > 0:
            hint = (
                f" For a schedule use `.training(kl_target_schedule={list(target)!r})`."
                if isinstance(target, (list, tuple))
                else ""
            )
            self._value_error(
                f"kl_target={target!r} must be a number > 0: PPO's rule multiplies the "
                f"KL coefficient by 1.5 or 0.5 against it.{hint}"
            )
        schedule = self.kl_target_schedule
        if schedule is None:
            return
        example = "`.training(kl_target_schedule=[[0, 0.1], [500_000, 0.01]])`"
        if not isinstance(schedule, (list, tuple)):
            self._value_error(
                f"kl_target_schedule={schedule!r} is not a schedule: give a list of [env steps, "
                f"target] pairs, e.g. {example}, or None for the constant kl_target."
            )
        try:
            Scheduler.validate(
                fixed_value_or_schedule=schedule,
                setting_name="kl_target_schedule",
                description="KL target",
            )
        except (ValueError, TypeError, IndexError) as e:
            self._value_error(f"kl_target_schedule={schedule!r}: {e} E.g. {example}.")
        steps = [pair[0] for pair in schedule]
        bad = [
            pair
            for pair in schedule
            if any(isinstance(x, bool) or not isinstance(x, NUMBER_TYPES) for x in pair)
            or not pair[1] > 0
        ]
        if bad or any(b < a for a, b in zip(steps, steps[1:])):
            self._value_error(
                f"kl_target_schedule={schedule!r}: "
                + (
                    f"{bad[0]!r} is not [env steps, target > 0]"
                    if bad
                    else f"its env steps {steps} decrease"
                )
                + f"; each pair is [env steps, target] with targets > 0 and env steps in "
                f"non-decreasing order, e.g. {example}."
            )
        if not self.use_kl_loss:
            self._value_error(
                f"kl_target_schedule={schedule!r} has no effect with use_kl_loss=False: the "
                "target only adapts the KL penalty's coefficient. Set use_kl_loss=True or "
                "kl_target_schedule=None."
            )

    @override(PPOConfig)
    def validate(self) -> None:
        # DEPO's own checks first: they explain the fix better than PPO's.
        k = self.num_policies
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            self._value_error(
                f"num_policies={k!r} is invalid: DEPO needs an ensemble of at least one "
                "policy. Set `.training(num_policies=K)` with an integer K >= 1 "
                "(the paper uses 5)."
            )
        if (
            isinstance(self.tau, bool)
            or not isinstance(self.tau, (int, float))
            or not 0.0 < self.tau <= 1.0
        ):
            self._value_error(
                f"tau={self.tau!r} is outside (0, 1]: the delayed-update target of Eq. 21 "
                "moves by tau toward the latest actor each iteration. Set "
                "`.training(tau=...)` in (0, 1] (the paper uses 0.005)."
            )
        for name, why in (
            ("num_policies", "it is the ensemble size"),
            (
                "num_ensemble_envs",
                "the module would route sub-envs by one and the env copies follow the other",
            ),
        ):
            user = self._model_config.get(name) if isinstance(self._model_config, dict) else None
            if user is not None and user != getattr(self, name):
                self._value_error(
                    f"model_config {name}={user} disagrees with {name}={getattr(self, name)} "
                    f"({why}). Set it with `.training({name}=...)` only."
                )
        e = self.num_ensemble_envs
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or e < 0:
            self._value_error(
                f"num_ensemble_envs={e!r} is invalid: it counts the env copies the Eq. 6 "
                "ensemble drives in training for every K member copies. Set "
                "`.training(num_ensemble_envs=E)` with an integer E >= 0 (0: members only)."
            )
        if e > 0 and not self.use_data_sharing:
            self._value_error(
                f"num_ensemble_envs={e} with use_data_sharing=False: the ensemble's rows would "
                "train no member (each member trains on its own rows only). Turn "
                "use_data_sharing on, or set num_ensemble_envs=0."
            )
        if not self.in_evaluation:
            n_envs = self.num_envs_per_env_runner
            if n_envs % (k + e) != 0:
                drivers = (
                    f"member j mod {k}"
                    if e == 0
                    else (f"member j mod {k + e} where that is below {k}, else the ensemble")
                )
                self._value_error(
                    f"num_envs_per_env_runner={n_envs} is not a multiple of num_policies + "
                    f"num_ensemble_envs = {k + e}: sub-env j is driven by {drivers}, so with "
                    f"{n_envs} envs per env runner some members would get fewer env copies "
                    f"than others. Set `.env_runners(num_envs_per_env_runner={k + e})` or "
                    f"another multiple of {k + e}."
                )
            tbs = self.train_batch_size_per_learner or self.train_batch_size
            if isinstance(tbs, int) and tbs < k:
                self._value_error(
                    f"train batch {tbs} is smaller than num_policies={k}: every member must "
                    "collect at least one step (n = N/K). Increase train_batch_size."
                )
            rfl = self.rollout_fragment_length
            if isinstance(rfl, int) and isinstance(tbs, int) and tbs < (k + e) * rfl:
                copies = (
                    f"num_policies ({k})"
                    if e == 0
                    else f"num_policies + num_ensemble_envs ({k} + {e})"
                )
                self._value_error(
                    f"train batch {tbs} is smaller than {copies} x rollout_fragment_length "
                    f"({rfl}) = {(k + e) * rfl}: one sample round of the "
                    "env copies would already overshoot it. Use "
                    "rollout_fragment_length='auto' or a larger train_batch_size."
                )
        if self.aggregation not in AGGREGATIONS:
            self._value_error(
                f"aggregation={self.aggregation!r} is unknown: use one of {AGGREGATIONS} "
                "(Eq. 6 and Table 3)."
            )
        if self.fusion not in FUSIONS:
            self._value_error(f"fusion={self.fusion!r} is unknown: use one of {FUSIONS}.")
        if self.kl_reference not in KL_REFERENCES:
            self._value_error(
                f"kl_reference={self.kl_reference!r} is unknown: use 'behaviour' (the paper: "
                "KL(pi_i || pi_k) to each row's behaviour member) or 'own' (KL(pi_k_old || pi_k), "
                "each member's trust region to itself before this iteration's update)."
            )
        if self.kl_adaptation not in KL_ADAPTATIONS:
            self._value_error(
                f"kl_adaptation={self.kl_adaptation!r} is unknown: use 'penalty' (adapt kl_coeff "
                "on the KL the penalty measures, the paper's) or 'own_step' (on KL(pi_k_old || "
                "pi_k), each member's own step this iteration)."
            )
        if self.kl_window not in KL_WINDOWS:
            self._value_error(
                f"kl_window={self.kl_window!r} is unknown: use 'mean' (the KL rule reads the "
                "mean KL over the iteration's minibatches) or 'last' (the last minibatch's KL, "
                "as RLlib's PPO reads it)."
            )
        self._validate_kl_target()
        self._validate_kl_coeff_min()
        if self.grad_clip_scope not in GRAD_CLIP_SCOPES:
            self._value_error(
                f"grad_clip_scope={self.grad_clip_scope!r} is unknown: use 'member' (one clip over "
                "a member's actor, critic and DVN, the paper's) or 'network' (each of them clipped "
                "to grad_clip on its own)."
            )
        if not isinstance(self.return_scaling, (bool, np.bool_)):
            self._value_error(f"return_scaling={self.return_scaling!r} must be True or False.")
        if self.return_scaling and self.num_learners > 1:
            self._value_error(
                f"return_scaling=True with num_learners={self.num_learners}: each learner would "
                "scale its share of the batch by its own running return statistics, and a "
                "checkpoint keeps only one learner's. Use num_learners=0 or 1, or turn "
                "return_scaling off."
            )
        if not isinstance(self.bounded_diversity, (bool, np.bool_)):
            self._value_error(
                f"bounded_diversity={self.bounded_diversity!r} must be True or False."
            )
        policies = self.evaluation_policies
        unknown = [
            p
            for p in (policies if isinstance(policies, (list, tuple)) else [policies])
            if p not in EVALUATION_POLICIES
        ]
        if not isinstance(policies, (list, tuple)) or unknown:
            self._value_error(
                f"evaluation_policies={policies!r}: {unknown or policies!r} not known; give a list of "
                f"{EVALUATION_POLICIES} (default {list(DEFAULT_EVALUATION_POLICIES)})."
            )
        needs_members = {"elite", "median"} & (set(policies) | {self.aggregation})
        if needs_members and "members" not in policies:
            self._value_error(
                f"evaluation_policies={list(policies)!r} scores or deploys {sorted(needs_members)} but not "
                "'members': the elite and median members are chosen by the members' evaluation "
                "returns (Table 3). Add 'members'."
            )
        if self.learner_precision not in LEARNER_PRECISIONS:
            self._value_error(
                f"learner_precision={self.learner_precision!r} is unknown: use 'fp32' or 'bf16' "
                "(`.learners(learner_precision='bf16')`: bf16 autocast for the learner's networks)."
            )
        elif self.learner_precision != "fp32" and self.num_learners == 0:
            # The learner runs in this process: refuse before any env runner starts
            # (remote learners check on their own machines when they are built).
            import torch

            from rllib_depo.torch.depo_torch_learner import check_precision

            device = "cuda" if self.num_gpus_per_learner else "cpu"
            try:
                check_precision(self.learner_precision, torch.device(device))
            except ValueError as e:
                self._value_error(str(e))
        if self.observation_filter not in OBSERVATION_FILTERS:
            self._value_error(
                f"observation_filter={self.observation_filter!r} is not supported: DEPO takes "
                f"one of {OBSERVATION_FILTERS} (RLlib's MeanStdFilter connector), or add your own "
                "env-to-module connector with `.env_runners(env_to_module_connector=...)`."
            )
        user_model = self._model_config if isinstance(self._model_config, dict) else {}
        if user_model.get("train_dvn") is False and self.use_diversity and self.use_dvn:
            self._value_error(
                "model_config['train_dvn']=False leaves the DVNs out of forward_train, but "
                "use_diversity=True and use_dvn=True train them (Eq. 19's advantages). Leave "
                "train_dvn unset: DEPOConfig derives it from use_diversity and use_dvn."
            )
        if not self.use_diversity:
            for name, default in (
                ("fusion", "bisector"),
                ("use_dvn", True),
                ("use_delayed_update", True),
            ):
                if getattr(self, name) != default:
                    self._value_error(
                        f"{name}={getattr(self, name)!r} has no effect with use_diversity=False: it "
                        "configures the diversity regularisation. Turn diversity on or leave "
                        f"{name} at its default ({default!r})."
                    )
        if self.use_bootstrap_masks:
            if not 0.0 < self.bootstrap_mask_prob <= 1.0:
                self._value_error(
                    f"bootstrap_mask_prob={self.bootstrap_mask_prob!r} must lie in (0, 1]: it is "
                    "the probability that a row is in a member's bootstrap subset."
                )
            if not self.use_data_sharing:
                self._value_error(
                    "use_bootstrap_masks=True with use_data_sharing=False: the masks draw each "
                    "member's subset of the shared batch; enable sharing or drop the masks."
                )
        if self.use_value_replay and not self.use_data_sharing:
            self._value_error(
                "use_value_replay=True with use_data_sharing=False: value replay re-estimates "
                "advantages of other members' rows, which a member without sharing never sees."
            )
        if (
            not (isinstance(self.beta_window, int) and self.beta_window >= 1)
            or not self.beta_step >= 0
        ):
            self._value_error(
                f"beta_window={self.beta_window!r} must be an int >= 1 and beta_step={self.beta_step!r} >= 0."
            )
        if self.fusion == "adaptive_bisector" and not 0.0 <= self.fusion_beta <= 1.0:
            self._value_error(
                f"fusion_beta={self.fusion_beta!r} must lie in [0, 1] for the adaptive bisector: "
                "(1-beta) Z(g_t) + beta Z(g_d) points against the task gradient otherwise."
            )
        if self.fusion == "extra_loss" and not self.fusion_beta >= 0.0:
            self._value_error(
                f"fusion_beta={self.fusion_beta!r} must be >= 0 for the extra-loss fusion."
            )
        if not self.in_evaluation and self.explore is False:
            self._value_error(
                "explore=False in the training config: members must sample their own actions "
                "(Sec. 3.2). Keep explore=True; set evaluation_config={'explore': False} for "
                "deterministic evaluation (DEPO's default)."
            )
        if self.grad_clip_by != "global_norm":
            self._value_error(
                f"grad_clip_by={self.grad_clip_by!r}: DEPO clips each member's gradient to global "
                "norm grad_clip on its own; set grad_clip_by='global_norm'."
            )
        if self.evaluation_parallel_to_training:
            self._value_error(
                "evaluation_parallel_to_training=True: DEPO evaluates its members and aggregations "
                "one after another, which must all see the same weights. Set it "
                "to False."
            )
        if self._torch_grad_scaler_class is not None:
            self._value_error(
                "_torch_grad_scaler_class is set: DEPO takes its two gradients with "
                "torch.autograd.grad and fuses them (Eq. 20), which a loss-scaling GradScaler "
                "(fp16 AMP) cannot unscale correctly. Leave it unset; for mixed precision use "
                "`.learners(learner_precision='bf16')`, which needs no loss scaling."
            )
        if self.grad_clip is not None and not self.grad_clip > 0:
            self._value_error(f"grad_clip={self.grad_clip!r} must be > 0 or None.")
        if self.framework_str != "torch":
            self._value_error(f"DEPO supports framework='torch' only; got {self.framework_str!r}.")
        super().validate()


class DEPO(PPO):
    """Diversity-regularized Ensemble Policy Optimization (see module docstring)."""

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> DEPOConfig:
        return DEPOConfig()

    @override(Algorithm)
    def setup(self, config: AlgorithmConfig) -> None:
        # Fail on an env DEPO cannot handle before any actor starts.
        from rllib_depo.spaces import check_spaces

        check_spaces(*probe_module_spaces(self.config))
        super().setup(config)

    @override(Algorithm)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> Dict:
        """RLlib's state plus the resume states of the remote env runners.

        RLlib checkpoints the local env runner only. DEPO's env runners
        (`rllib_depo.env_runner.DEPOEnvRunner`) also save their process's random
        generators, envs and in-progress episodes; the remote runners' copies go
        under ``"depo_remote_env_runners"`` (worker index -> state), so that a
        restored run samples what an uninterrupted one would have.
        """
        from rllib_depo.env_runner import remote_resume_states

        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._check_component(REMOTE_RESUME_STATE_KEY, components, not_components):
            remote = remote_resume_states(self.env_runner_group)
            if remote is not None:
                state[REMOTE_RESUME_STATE_KEY] = remote
        return state

    @override(Algorithm)
    def set_state(self, state: Dict) -> None:
        """RLlib's restore, then every env runner gets the restored weights.

        RLlib 2.61 syncs weights after restoring the learners, but on a fresh
        restore that sync can be overtaken by the checkpoint's (older) env-runner
        state, and the first iteration would then sample with initial weights.
        A state without a weights sequence number forces the update.
        Remote env runners get their resume states (see `get_state`).
        """
        from ray.tune.result import TRAINING_ITERATION

        from rllib_depo.env_runner import restore_remote_resume_states

        super().set_state(state)
        # A whole algorithm state (checkpoint) or one with remote runner states.
        if REMOTE_RESUME_STATE_KEY in state or TRAINING_ITERATION in state:
            restore_remote_resume_states(
                self.env_runner_group, state.get(REMOTE_RESUME_STATE_KEY) or {}
            )
        if COMPONENT_LEARNER_GROUP in state:
            weights = self.learner_group.get_weights()

            def load(env_runner):
                env_runner.set_state({COMPONENT_RL_MODULE: weights})

            for group in (self.env_runner_group, self.eval_env_runner_group):
                if group is not None:
                    group.foreach_env_runner(
                        load, local_env_runner=group.local_env_runner is not None
                    )

    def _log_member_steps(self, episodes) -> None:
        """Kept so that checkpoints written by rllib-depo 0.1.0 (whose pickled DEPO class
        names this method) still load; per-member steps are now logged by the
        `rllib_depo.callbacks.log_member_steps` env-runner callback."""

    # ---- evaluation: the Eq. 6 ensemble and every member ---------------------

    def _set_eval_policy_mode(self, mode) -> None:
        """Sets how the evaluation env runners' modules act (None: as configured)."""

        def set_mode(env_runner):
            unwrap_module(env_runner.module).set_policy_mode(mode)

        group = self.eval_env_runner_group
        if group is None:
            set_mode(self.env_runner)
        else:
            group.foreach_env_runner(set_mode, local_env_runner=group.local_env_runner is not None)

    @override(Algorithm)
    def evaluate(self, parallel_train_future=None) -> Dict:
        """Evaluates the members, then the aggregations, under ``evaluation_config``.

        What is scored is ``evaluation_policies`` (default: every member and the
        Eq. 6 ensemble), the configured aggregation always, last. Members go first;
        their returns choose the "elite" (best) and "median" members (Table 3),
        which the module keeps (checkpointed). Returns ``{"member_0": {...}, ...,
        "ensemble": {...}, ["median", "elite", "voting": {...}], "env_runners":
        {...}}``, each holding
        RLlib's env-runner metrics of that policy (``episode_return_mean``, ...);
        ``env_runners`` repeats the configured aggregation's, so RLlib-style keys
        (``evaluation/env_runners/episode_return_mean``) keep working.
        """
        sync_evaluation_connector_states(self)  # RLlib 2.61 loses them (see there)
        results: Dict[str, Any] = {}
        k = self.config.num_policies
        # The configured aggregation goes last, so that only its episodes stay in
        # RLlib's evaluation metrics (read by later iterations' results and Tune).
        members, aggregations = self.config.evaluated_policies()
        configured = aggregations[-1]
        try:
            for mode in (list(range(k)) if members else []) + aggregations:
                if members and mode == aggregations[0]:
                    returns = [
                        results[f"member_{m}"].get(EPISODE_RETURN_MEAN, float("nan"))
                        for m in range(k)
                    ]
                    self.set_selected_members(returns)
                self._set_eval_policy_mode(mode)
                # Each policy's episodes on their own: no mixing across modes.
                self.metrics.delete(EVALUATION_RESULTS, key_error=False)
                res = super().evaluate(parallel_train_future=parallel_train_future)
                name = mode if isinstance(mode, str) else f"member_{mode}"
                results[name] = dict(res.get(ENV_RUNNER_RESULTS, {}))
        finally:
            self._set_eval_policy_mode(None)
        results[ENV_RUNNER_RESULTS] = results[configured]
        return results

    def _sync_local_eval_connector_states(self) -> None:
        """Kept so that checkpoints that name this method (written before the sync moved
        to `rllib_depo.observation_filter.sync_evaluation_connector_states`, which now
        serves local and remote evaluation runners alike) still load."""
        sync_evaluation_connector_states(self)

    def set_selected_members(self, member_returns) -> Dict[str, int]:
        """Chooses the "elite" (best) and "median" members from per-member returns.

        The choice is written into the module on every learner and env runner
        (buffers ``elite_member`` / ``median_member``), so evaluation, the
        checkpoint and ``algo.get_module()`` act with it. NaN returns rank last.
        For even K the median is the lower of the two middle members.
        """
        returns = np.asarray(member_returns, dtype=np.float64)
        if returns.shape != (self.config.num_policies,):
            raise ValueError(
                f"need {self.config.num_policies} member returns, got {returns.shape}."
            )
        elite, median = elite_and_median(returns)

        def select(module_holder):
            unwrap_module(module_holder).set_selected_members(elite, median)

        self.learner_group.foreach_learner(
            lambda l: select(l.module[DEFAULT_MODULE_ID].unwrapped())
        )
        for group in (self.env_runner_group, self.eval_env_runner_group):
            if group is not None:
                group.foreach_env_runner(
                    lambda r: select(r.module), local_env_runner=group.local_env_runner is not None
                )
        return {"elite": elite, "median": median}
