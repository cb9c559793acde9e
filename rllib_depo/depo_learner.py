"""Framework-agnostic part of DEPO's learner: connector pipeline, KL state, metric bookkeeping."""

import pickle
from typing import Any, Dict, List

import numpy as np
from ray.rllib.algorithms.ppo.ppo_learner import PPOLearner
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core.learner.learner import Learner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.lambda_defaultdict import LambdaDefaultDict
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.schedules.piecewise_schedule import PiecewiseSchedule
from ray.rllib.utils.typing import ModuleID, StateDict

from rllib_depo.depo_advantages import DEPOAdvantages
from rllib_depo.env_runner import get_rng_state, set_rng_state
from rllib_depo.names import FUSION_STATE_KEY, KL_COEFFS_STATE_KEY, RNG_STATE_KEY
from rllib_depo.return_scaling import ReturnScalingLearnerMixin


def kl_target_now(config, timesteps: Dict[str, Any]) -> float:
    """The ``kl_target`` PPO's rule adapts against this iteration: the constant
    ``kl_target``, or ``kl_target_schedule`` (RLlib's piecewise-linear schedule, the
    last value held after its end) at the lifetime env steps sampled, the count RLlib's
    ``lr`` schedules read (`Learner.before_gradient_based_update`)."""
    schedule = config.kl_target_schedule
    if schedule is None:
        return float(config.kl_target)
    t = timesteps.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0)
    return float(PiecewiseSchedule(schedule, outside_value=schedule[-1][-1]).value(t))


class DEPOLearner(ReturnScalingLearnerMixin, PPOLearner):
    """PPO's learner with DEPO's advantage connector and per-member KL coefficients.

    The learner connector is PPO's with ``GeneralAdvantageEstimation`` replaced
    by `DEPOAdvantages` (behaviour-critic GAE, diversity rewards, DVN GAE), and
    with ``return_scaling`` `ReturnScaling` before it.
    One KL coefficient per member (start ``kl_coeff``, 1.0 in Table 7) is adapted
    once per iteration with PPO's rule against ``kl_target`` (PPO's per-module hook,
    `_update_module_kl_coeff`), and checkpointed.
    """

    @override(PPOLearner)
    def build(self) -> None:
        super().build()
        if (
            self._learner_connector is not None
            and self.config.add_default_connectors_to_learner_pipeline
        ):
            self._learner_connector.remove(GeneralAdvantageEstimation)
            self._learner_connector.append(
                DEPOAdvantages(
                    gamma=self.config.gamma,
                    lambda_=self.config.lambda_,
                    use_diversity=self.config.use_diversity,
                    use_dvn=self.config.use_dvn,
                    use_delayed_update=self.config.use_delayed_update,
                    normalize_advantages=self.config.normalize_advantages,
                    use_data_sharing=self.config.use_data_sharing,
                    use_value_replay=self.config.use_value_replay,
                    bootstrap_mask_prob=(
                        self.config.bootstrap_mask_prob if self.config.use_bootstrap_masks else 0.0
                    ),
                    old_distribution=bool(
                        self.config.use_kl_loss
                        and (
                            self.config.kl_reference == "own"
                            or self.config.kl_adaptation == "own_step"
                        )
                    ),
                )
            )
            if self.config.return_scaling:
                self._insert_return_scaling(DEPOAdvantages)
        # Adapted beta of the "extra_loss"/"adaptive_bisector" fusions, and each
        # member's diversity over the last `beta_window` iterations.
        self.depo_betas: Dict[ModuleID, np.ndarray] = LambdaDefaultDict(
            lambda module_id: np.full(
                self.config.get_config_for_module(module_id).num_policies,
                self.config.get_config_for_module(module_id).fusion_beta,
                dtype=np.float32,
            )
        )
        self.depo_diversity_history: Dict[ModuleID, List[np.ndarray]] = LambdaDefaultDict(
            lambda module_id: []
        )
        # PPO's per-module KL coefficients, one per member here: a (K,) tensor each,
        # adapted by `_update_module_kl_coeff` (PPO's hook) and checkpointed.
        self.curr_kl_coeffs_per_module: Dict[ModuleID, Any] = LambdaDefaultDict(
            lambda module_id: self._get_tensor_variable(
                np.full(
                    self.config.get_config_for_module(module_id).num_policies,
                    self.config.get_config_for_module(module_id).kl_coeff,
                    dtype=np.float32,
                )
            )
        )

    @override(Learner)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> StateDict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._check_component(RNG_STATE_KEY, components, not_components):
            # This process's random generators (minibatch shuffling, bootstrap masks):
            # exact resume with remote learners; see `rllib_depo.env_runner`.
            state[RNG_STATE_KEY] = pickle.dumps(get_rng_state())
        state[KL_COEFFS_STATE_KEY] = {
            mid: convert_to_numpy(self.curr_kl_coeffs_per_module[mid]) for mid in self.module.keys()
        }
        state[FUSION_STATE_KEY] = {
            mid: {
                "beta": np.array(self.depo_betas[mid]),
                "diversity_history": [np.array(h) for h in self.depo_diversity_history[mid]],
            }
            for mid in self.module.keys()
        }
        return state

    @override(Learner)
    def set_state(self, state: StateDict) -> None:
        super().set_state(state)
        if RNG_STATE_KEY in state:
            set_rng_state(pickle.loads(state[RNG_STATE_KEY]))
        for mid, coeffs in state.get(KL_COEFFS_STATE_KEY, {}).items():
            coeffs = np.asarray(coeffs, dtype=np.float32)
            self.curr_kl_coeffs_per_module[mid].data.copy_(self._get_tensor_variable(coeffs))
        for mid, fusion in state.get(FUSION_STATE_KEY, {}).items():
            self.depo_betas[mid] = np.array(fusion["beta"], dtype=np.float32)
            self.depo_diversity_history[mid] = [np.array(h) for h in fusion["diversity_history"]]

    def adapt_fusion_beta(self, module_id: ModuleID, diversity: np.ndarray) -> np.ndarray:
        """Sec. 4.4's rule: beta +0.05 where a member's diversity is below its mean
        over the past ``beta_window`` iterations, -0.05 otherwise (once per iteration)."""
        import torch

        from rllib_depo import objectives

        config = self.config.get_config_for_module(module_id)
        history = self.depo_diversity_history[module_id]
        beta = self.depo_betas[module_id]
        if history:
            high = 1.0 if config.fusion == "adaptive_bisector" else float("inf")
            beta = objectives.adapt_beta(
                torch.as_tensor(beta),
                torch.as_tensor(diversity, dtype=torch.float32),
                torch.as_tensor(np.mean(history, axis=0), dtype=torch.float32),
                step=config.beta_step,
                high=high,
            ).numpy()
        history.append(np.asarray(diversity, dtype=np.float32))
        del history[: max(0, len(history) - config.beta_window)]
        self.depo_betas[module_id] = beta
        return beta
