"""Baselines configured like a DEPO run: RLlib's PPO with the same networks and settings."""

from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.utils.annotations import override

from rllib_depo.depo import DEPOConfig
from rllib_depo.names import DEFAULT_ACTIVATION, DEFAULT_HIDDENS
from rllib_depo.observation_filter import install_mean_std_filter
from rllib_depo.return_scaling import ReturnScalingLearnerMixin

# PPO settings copied from the DEPO config (PPO's own meaning of each is the same).
# Also what the tuned examples give PPO and IPPO (tuned_examples/generate.py).
PPO_SETTINGS = (
    "lr",
    "gamma",
    "lambda_",
    "train_batch_size",
    "train_batch_size_per_learner",
    "minibatch_size",
    "num_epochs",
    "shuffle_batch_per_epoch",
    "kl_coeff",
    "kl_target",
    "use_kl_loss",
    "clip_param",
    "vf_clip_param",
    "vf_loss_coeff",
    "entropy_coeff",
    "grad_clip",
)


class ReturnScalingPPOTorchLearner(ReturnScalingLearnerMixin, PPOTorchLearner):
    """RLlib's PPO learner with `ReturnScaling` before its GAE: what ``ppo_config_like``
    gives PPO for a DEPO config with ``return_scaling=True`` (``.learners(learner_class=
    ReturnScalingPPOTorchLearner)`` on any PPOConfig)."""

    @override(PPOTorchLearner)
    def build(self) -> None:
        super().build()
        self._insert_return_scaling(GeneralAdvantageEstimation)


def depo_own_settings(training: dict) -> dict:
    """The settings of ``training`` (e.g. ``DEFAULT_TRAINING``) that are DEPO's own
    mechanisms: neither a PPO setting (``PPO_SETTINGS``, which PPO and IPPO share) nor
    the ensemble size ``num_policies``. What a DEPO variant adds on top of PPO."""
    return {k: v for k, v in training.items() if k not in PPO_SETTINGS and k != "num_policies"}


def ppo_config_like(depo_config: DEPOConfig) -> PPOConfig:
    """RLlib's PPO with the env, env runners, learners, seed, networks and PPO
    hyper-parameters of ``depo_config``.

    The policy is one Gaussian with a state-independent log-std
    (``free_log_std=True``) and the same ``fcnet_hiddens`` / ``fcnet_activation``,
    i.e. one DEPO member; PPO's critic has its own network (``vf_share_layers``
    False), like DEPO's. ``grad_clip`` clips PPO's whole module (actor and critic
    together, as DEPO's ``grad_clip_scope="member"`` does per member). Evaluation is
    deterministic unless ``evaluation_config`` says otherwise, and DEPO's
    ``observation_filter="MeanStdFilter"`` becomes RLlib's `MeanStdFilter` connector,
    and ``return_scaling=True`` PPO's learner with the same reward scaling
    (`ReturnScalingPPOTorchLearner`).
    """
    model = depo_config.model_config
    ppo = PPOConfig()
    ppo.environment(depo_config.env, env_config=depo_config.env_config)
    ppo.env_runners(
        num_env_runners=depo_config.num_env_runners,
        num_envs_per_env_runner=depo_config.num_envs_per_env_runner,
        rollout_fragment_length=depo_config.rollout_fragment_length,
    )
    ppo.learners(
        num_learners=depo_config.num_learners,
        num_gpus_per_learner=depo_config.num_gpus_per_learner,
    )
    ppo.training(**{name: getattr(depo_config, name) for name in PPO_SETTINGS})
    if depo_config.return_scaling:
        ppo.learners(learner_class=ReturnScalingPPOTorchLearner)
    ppo.rl_module(
        model_config=DefaultModelConfig(
            fcnet_hiddens=list(model.get("fcnet_hiddens", DEFAULT_HIDDENS)),
            fcnet_activation=model.get("fcnet_activation", DEFAULT_ACTIVATION),
            free_log_std=True,
            vf_share_layers=False,
        )
    )
    ppo.debugging(seed=depo_config.seed)
    # DEPO evaluates deterministically with one env copy per runner unless told
    # otherwise (see DEPOConfig.get_evaluation_config_object); PPO gets the same.
    eval_overrides = (
        dict(depo_config.evaluation_config or {})
        if isinstance(depo_config.evaluation_config, dict)
        else {}
    )
    eval_overrides.setdefault("num_envs_per_env_runner", 1)
    eval_overrides.setdefault("explore", False)
    ppo.evaluation(
        evaluation_interval=depo_config.evaluation_interval,
        evaluation_duration=depo_config.evaluation_duration,
        evaluation_num_env_runners=depo_config.evaluation_num_env_runners,
        evaluation_config=eval_overrides,
    )
    # The user's env-to-module pieces, and DEPO's observation filter the way RLlib's
    # PPO can run it on the new stack (it ignores `observation_filter` there).
    if depo_config._env_to_module_connector is not None:
        ppo.env_runners(env_to_module_connector=depo_config._env_to_module_connector)
    if depo_config.observation_filter == "MeanStdFilter":
        install_mean_std_filter(ppo)
    return ppo
