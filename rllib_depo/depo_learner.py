"""Framework-agnostic part of DEPO's learner: connector pipeline, KL state, metric bookkeeping."""

from typing import Any, Dict

import numpy as np

from ray.rllib.algorithms.ppo.ppo_learner import PPOLearner
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core.learner.learner import Learner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.lambda_defaultdict import LambdaDefaultDict
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.typing import ModuleID, StateDict

from rllib_depo.depo_advantages import DEPOAdvantages

# Name of the per-member KL coefficients in the learner state (checkpoints).
KL_COEFFS_STATE_KEY = "depo_kl_coeffs"


class DEPOLearner(PPOLearner):
    """PPO's learner with DEPO's advantage connector and per-member KL coefficients.

    The learner connector is PPO's with ``GeneralAdvantageEstimation`` replaced
    by `DEPOAdvantages` (behaviour-critic GAE, diversity rewards, DVN GAE).
    One KL coefficient per member (start ``kl_coeff``, 1.0 in Table 7) is adapted
    once per iteration with PPO's rule against ``kl_target``, and checkpointed.
    """

    @override(PPOLearner)
    def build(self) -> None:
        super().build()
        if self._learner_connector is not None and self.config.add_default_connectors_to_learner_pipeline:
            self._learner_connector.remove(GeneralAdvantageEstimation)
            self._learner_connector.append(
                DEPOAdvantages(
                    gamma=self.config.gamma,
                    lambda_=self.config.lambda_,
                    use_diversity=self.config.use_diversity,
                    use_dvn=self.config.use_dvn,
                    use_delayed_update=self.config.use_delayed_update,
                    normalize_advantages=self.config.normalize_advantages,
                )
            )
        self.depo_kl_coeffs: Dict[ModuleID, Any] = LambdaDefaultDict(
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
        state[KL_COEFFS_STATE_KEY] = {
            mid: convert_to_numpy(self.depo_kl_coeffs[mid]) for mid in self.module.keys()
        }
        return state

    @override(Learner)
    def set_state(self, state: StateDict) -> None:
        super().set_state(state)
        for mid, coeffs in state.get(KL_COEFFS_STATE_KEY, {}).items():
            self._set_kl_coeffs(mid, coeffs)

    def _set_kl_coeffs(self, module_id: ModuleID, coeffs: np.ndarray) -> None:
        raise NotImplementedError
