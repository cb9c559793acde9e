"""IPPO: K PPO policies trained independently (Fig. 1's baseline).

The same ensemble machinery as DEPO (each member on its own env copies,
evaluation of every member and of every aggregation) with DEPO's mechanisms
off: no data sharing (each member trains on the rows it collected), no
diversity regularisation, PPO's clipped surrogate (Eq. 5) instead of TSC.
Fig. 1 reports that such independently trained policies score *lower* as a
uniform mixture than alone; `evaluate()` measures exactly that.
"""

from ray.rllib.utils.annotations import override

from rllib_depo.depo import DEPO, DEPOConfig


class IPPOConfig(DEPOConfig):
    """DEPOConfig with sharing, diversity and TSC off; everything else as DEPO's."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or IPPO)
        self.use_data_sharing = False
        self.use_diversity = False
        self.use_two_side_clip = False
        # Independent members: critic k learns from the rows member k collected.
        self.critic_on_shared_batch = False
        # On its own rows a member's KL to the behaviour policy is its own step, so
        # "own_step" would read the same KL after an extra pass over the batch.
        self.kl_adaptation = "penalty"
        # K independent PPO policies: PPO's constant kl_target, and PPO's one gradient
        # clip over each policy's actor and critic together.
        self.kl_target_schedule = None
        self.grad_clip_scope = "member"

    @override(DEPOConfig)
    def validate(self) -> None:
        for name in (
            "use_data_sharing",
            "use_diversity",
            "use_two_side_clip",
            "critic_on_shared_batch",
        ):
            if getattr(self, name):
                self._value_error(
                    f"IPPO trains independent PPO policies: {name} must stay False. For "
                    "DEPO's mechanisms use DEPOConfig (e.g. DEPOConfig().training("
                    "use_diversity=False) shares data without diversity)."
                )
        super().validate()


class IPPO(DEPO):
    """K independent PPO policies, evaluated as members and as ensembles."""

    @classmethod
    @override(DEPO)
    def get_default_config(cls) -> IPPOConfig:
        return IPPOConfig()
