"""DEPO dropped into existing RLlib pipelines: the calls README's "Using DEPO in an
existing RLlib pipeline" shows, and the gaps found trying them (issue 9)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray import tune
from ray.rllib.core.columns import Columns

from rllib_depo import DEPO, DEPOConfig, IPPOConfig

TINY = dict(train_batch_size=200, minibatch_size=100, num_epochs=1)
MODEL = {"fcnet_hiddens": [16, 16]}


def tiny(config_cls=DEPOConfig, env="Pendulum-v1", k=2):
    return (
        config_cls()
        .environment(env)
        .env_runners(num_env_runners=0)
        .training(num_policies=k, **TINY)
        .rl_module(model_config=MODEL)
    )


# ---- env copies follow K however K is set --------------------------------------


def test_env_copies_follow_k_set_after_the_fact_or_by_dict():
    config = DEPOConfig()
    assert config.num_envs_per_env_runner == 5
    config.training(num_policies=3)
    assert config.num_envs_per_env_runner == 3
    config.update_from_dict({"num_policies": 4})
    assert config.num_envs_per_env_runner == 4
    # A dict written before K is known (Tune resolves the search later) still follows K.
    searched = DEPOConfig().training(num_policies=tune.grid_search([2, 3])).to_dict()
    searched["num_policies"] = 3
    assert DEPOConfig().update_from_dict(searched).num_envs_per_env_runner == 3
    # Set by the user: kept, whatever K becomes.
    fixed = DEPOConfig().env_runners(num_envs_per_env_runner=6).training(num_policies=3)
    assert fixed.num_envs_per_env_runner == 6
    assert DEPOConfig().update_from_dict(fixed.to_dict()).num_envs_per_env_runner == 6
    assert DEPOConfig.from_state(fixed.get_state()).num_envs_per_env_runner == 6


@pytest.mark.slow
def test_tuner_grid_search_over_the_ensemble_size(ray_session, tmp_path):
    """Table 2's study as a Tune sweep: every trial gets K env copies."""
    config = tiny().training(num_policies=tune.grid_search([2, 3]))
    tuner = tune.Tuner(
        DEPO,
        param_space=config,
        run_config=tune.RunConfig(
            storage_path=str(tmp_path), stop={"training_iteration": 1}, verbose=0
        ),
    )
    grid = tuner.fit()
    assert not grid.errors, grid.errors
    seen = sorted((r.config["num_policies"], r.config["num_envs_per_env_runner"]) for r in grid)
    assert seen == [(2, 2), (3, 3)]


# ---- dict configs ----------------------------------------------------------------


def test_dict_config_takes_model_config_and_refuses_typos_and_the_old_model_key():
    config = DEPOConfig().update_from_dict(
        {"model_config": {"fcnet_hiddens": [8, 8]}, "lambda": 0.9}
    )
    assert config.model_config["fcnet_hiddens"] == [8, 8] and config.lambda_ == 0.9
    with pytest.raises(
        ValueError, match="unknown config key 'num_polices'. Did you mean 'num_policies'"
    ):
        DEPOConfig().update_from_dict({"num_polices": 3})
    with pytest.raises(ValueError, match="`model` configures the old API stack"):
        IPPOConfig().update_from_dict({"model": {"fcnet_hiddens": [8]}})


@pytest.mark.slow
def test_tune_run_with_a_plain_dict_config(ray_session, tmp_path):
    analysis = tune.run(
        DEPO,
        config={
            "env": "Pendulum-v1",
            "num_policies": 2,
            "num_env_runners": 0,
            "model_config": MODEL,
            **TINY,
        },
        stop={"training_iteration": 1},
        storage_path=str(tmp_path),
        verbose=0,
    )
    (trial,) = analysis.trials
    assert trial.status == "TERMINATED", trial.error_file
    assert trial.last_result["config"]["_model_config"]["fcnet_hiddens"] == [16, 16]


# ---- spaces ------------------------------------------------------------------------


class DictObsPendulum(gym.Env):
    """Pendulum with a Dict observation: what RLlib's FlattenObservations connector is for."""

    def __init__(self, config=None):
        self.env = gym.make("Pendulum-v1")
        self.observation_space = gym.spaces.Dict(
            {"angle": gym.spaces.Box(-1.0, 1.0, (2,)), "velocity": gym.spaces.Box(-8.0, 8.0, (1,))}
        )
        self.action_space = self.env.action_space

    def _split(self, obs):
        return {"angle": obs[:2].astype(np.float32), "velocity": obs[2:].astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed)
        return self._split(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._split(obs), reward, terminated, truncated, info


def flatten_connector(env=None, spaces=None, device=None):
    from ray.rllib.connectors.env_to_module import FlattenObservations

    return FlattenObservations()


def test_dict_observations_train_through_rllibs_flatten_connector(ray_session):
    raw = tiny(env=DictObsPendulum)
    with pytest.raises(ValueError, match="FlattenObservations"):
        raw.build_algo()
    algo = (
        tiny(env=DictObsPendulum)
        .env_runners(env_to_module_connector=flatten_connector)
        .build_algo()
    )
    try:
        result = algo.train()
        assert result["env_runners"]["num_env_steps_sampled"] >= 200
    finally:
        algo.stop()


def test_an_lr_schedule_sets_every_members_step_and_zero_stops_the_members(ray_session):
    """RLlib's piecewise-linear ``lr`` schedule (``[[t, lr], ...]`` over env steps)
    reaches DEPO's optimizer although DEPO steps it itself: after each iteration the
    optimizer's lr is the linear interpolation at the steps sampled so far, and an
    update at lr 0 leaves every trainable weight exactly as it was."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    algo = tiny().training(lr=[[0, 1e-3], [600, 0.0]]).build_algo()
    try:
        learner = algo.learner_group._learner
        optimizer = learner.get_optimizer(DEFAULT_MODULE_ID)

        def weights():
            return [p.detach().clone() for g in optimizer.param_groups for p in g["params"]]

        for _ in range(3):
            before = weights()
            result = algo.train()
            steps = result["num_env_steps_sampled_lifetime"]
            expected = 1e-3 * max(0.0, 1.0 - steps / 600)
            assert optimizer.param_groups[0]["lr"] == pytest.approx(expected, abs=1e-12)
            assert any(not torch.equal(a, b) for a, b in zip(before, weights()))
        assert steps >= 600 and optimizer.param_groups[0]["lr"] == 0.0
        before = weights()
        algo.train()
        assert all(torch.equal(a, b) for a, b in zip(before, weights()))
    finally:
        algo.stop()


def test_multi_agent_env_is_refused_with_what_to_do():
    from ray.rllib.examples.envs.classes.multi_agent import MultiAgentPendulum

    with pytest.raises(
        ValueError, match="multi-agent env: DEPO trains an ensemble .* Use RLlib's PPO"
    ):
        tiny(env=MultiAgentPendulum).build_algo()


def test_inference_on_one_unbatched_observation_like_rllibs_modules():
    module = tiny().get_default_rl_module_spec()
    module.observation_space = gym.spaces.Box(-1.0, 1.0, (3,))
    module.action_space = gym.spaces.Box(-2.0, 2.0, (1,))
    module.model_config = {"num_policies": 2, "fcnet_hiddens": [8, 8]}
    module = module.build()
    single = module.forward_inference({Columns.OBS: torch.zeros(3)})[Columns.ACTION_DIST_INPUTS]
    batched = module.forward_inference({Columns.OBS: torch.zeros(1, 3)})[Columns.ACTION_DIST_INPUTS]
    assert single.shape == (2,) and torch.equal(single, batched[0])
