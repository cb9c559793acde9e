"""return_scaling: rewards divided by the running std of the discounted return.

References: hand-derived discounted returns, gymnasium's own ``RunningMeanStd`` (the
statistics its ``NormalizeReward`` wrapper keeps) fed the same returns, and a numpy
loop over the sampled episodes.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import small_depo_config
from gymnasium.wrappers.utils import RunningMeanStd
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

from rllib_depo import DEPO, DEPOConfig, IPPOConfig, ppo_config_like
from rllib_depo.baselines import ReturnScalingPPOTorchLearner
from rllib_depo.depo_advantages import DEPOAdvantages
from rllib_depo.names import RETURN_SCALE, RETURN_SCALING_STATE_KEY
from rllib_depo.return_scaling import REWARD_CLIP, ReturnScaling

ENV = "Pendulum-v1"


def reference_scaled(chunks, gamma, carried=None):
    """Numpy reference: R_t per chunk (starting from ``carried[id]``), gymnasium's
    RunningMeanStd over all R_t, rewards / sqrt(var + 1e-8) clipped to +-10."""
    carried = dict(carried or {})
    rms = RunningMeanStd(shape=())
    values = []
    for episode_id, rewards in chunks:
        total = carried.get(episode_id, 0.0)
        for r in rewards:
            total = r + gamma * total
            values.append(total)
    rms.update(np.asarray(values, dtype=np.float64))
    scale = np.sqrt(rms.var + 1e-8)
    return [np.clip(np.asarray(r) / scale, -REWARD_CLIP, REWARD_CLIP) for _, r in chunks], rms


def test_discounted_returns_and_statistics_match_gymnasiums_running_mean_std():
    piece = ReturnScaling(gamma=0.5)
    # Chunk "a" (3 steps, cut mid-episode) and episode "b" (2 steps, terminated), each
    # followed by RLlib's bootstrap row (loss mask False, reward 0).
    rewards = torch.tensor([1.0, 1.0, 1.0, 0.0, 2.0, 4.0, 0.0])
    mask = torch.tensor([1, 1, 1, 0, 1, 1, 0], dtype=torch.bool)
    out = piece.scale_rewards(rewards, mask, [("a", 4, False), ("b", 3, True)])
    # By hand, gamma 0.5: R = 1, 1.5, 1.75 for "a" and 2, 2 * 0.5 + 4 = 5 for "b".
    values = np.array([1.0, 1.5, 1.75, 2.0, 5.0])
    rms = RunningMeanStd(shape=())
    rms.update(values)
    assert piece.mean == pytest.approx(rms.mean) and piece.var == pytest.approx(rms.var)
    assert piece.count == pytest.approx(rms.count)
    expected = rewards.numpy() / np.sqrt(rms.var + 1e-8)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-6)
    assert out.dtype == rewards.dtype and out[3] == 0 and out[6] == 0
    # The cut chunk's R carries into its next chunk; the terminated episode's does not.
    assert piece.returns == {"a": pytest.approx(1.75)}
    piece.scale_rewards(torch.tensor([1.0, 0.0]), torch.tensor([True, False]), [("a", 2, False)])
    assert piece.returns == {"a": pytest.approx(1.0 + 0.5 * 1.75)}
    rms.update(np.array([1.875]))
    assert piece.var == pytest.approx(rms.var)


def test_scaled_rewards_are_clipped_and_a_wrong_row_count_is_refused():
    piece = ReturnScaling(gamma=0.9)
    piece.var = 1e-4  # a return std of 0.01
    piece.count = 1e9  # so that this batch barely moves it
    out = piece.scale_rewards(
        np.array([1.0, -1.0, 0.0]), np.array([1, 1, 0], bool), [("a", 3, True)]
    )
    np.testing.assert_allclose(out, [REWARD_CLIP, -REWARD_CLIP, 0.0])
    with pytest.raises(ValueError, match="3 reward rows but its episode chunks 4"):
        piece.scale_rewards(np.zeros(3), np.ones(3, bool), [("a", 4, True)])


def _depo(**training):
    cfg = small_depo_config(env=ENV, k=2, batch=400, return_scaling=True, **training)
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return cfg, learner, runner, runner.sample(num_timesteps=400)


def test_depo_learner_trains_on_scaled_rewards_and_the_episodes_keep_the_envs():
    cfg, learner, _, episodes = _depo()
    pieces = [type(p) for p in learner._learner_connector.connectors]
    assert pieces.index(ReturnScaling) == pieces.index(DEPOAdvantages) - 1
    raw = [np.asarray(e.get_rewards(), dtype=np.float64) for e in episodes]
    batch = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )[DEFAULT_MODULE_ID]
    expected, rms = reference_scaled([(e.id_, r) for e, r in zip(episodes, raw)], cfg.gamma)
    # Batch rows: each chunk's rewards, then its bootstrap row (reward 0).
    rows = np.concatenate([np.append(x, 0.0) for x in expected])
    np.testing.assert_allclose(
        np.asarray(batch[Columns.REWARDS], np.float64), rows, rtol=1e-5, atol=1e-6
    )
    # The sampled episodes are untouched (returns and metrics come from them).
    for e, r in zip(episodes, raw):
        np.testing.assert_array_equal(np.asarray(e.get_rewards(), np.float64), r)
    # The update logs the scale, and the learner state carries the statistics.
    learner2 = cfg.build_learner(env=gym.make(ENV))
    results = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=400)
    piece = learner._return_scaling_piece()
    logged = float(results[DEFAULT_MODULE_ID][RETURN_SCALE].peek())
    assert logged == pytest.approx(np.sqrt(piece.var + 1e-8))
    # Two passes over the same episodes (the connector call above and the update).
    assert piece.count == pytest.approx(2 * (rms.count - 1e-4) + 1e-4)
    state = learner.get_state()
    assert state[RETURN_SCALING_STATE_KEY]["var"] == piece.var
    learner2.set_state(state)
    assert learner2._return_scaling_piece().get_state() == piece.get_state()


def test_ippo_scales_its_members_rewards_the_same_way():
    cfg = small_depo_config(env=ENV, k=2, batch=400, config_cls=IPPOConfig, return_scaling=True)
    learner = cfg.build_learner(env=gym.make(ENV))
    pieces = [type(p) for p in learner._learner_connector.connectors]
    assert pieces.index(ReturnScaling) == pieces.index(DEPOAdvantages) - 1


def test_without_return_scaling_the_learners_are_unchanged():
    cfg = small_depo_config(env=ENV, k=2, batch=400)
    learner = cfg.build_learner(env=gym.make(ENV))
    assert learner._return_scaling_piece() is None
    assert RETURN_SCALING_STATE_KEY not in learner.get_state()
    assert ppo_config_like(cfg).learner_class is PPOTorchLearner


def test_ppo_config_like_gives_ppo_the_same_scaling_before_its_gae():
    depo = small_depo_config(env=ENV, k=2, batch=400, return_scaling=True)
    ppo = ppo_config_like(depo)
    assert ppo.learner_class is ReturnScalingPPOTorchLearner
    learner = ppo.build_learner(env=gym.make(ENV))
    pieces = [type(p) for p in learner._learner_connector.connectors]
    assert pieces.index(ReturnScaling) == pieces.index(GeneralAdvantageEstimation) - 1
    runner = SingleAgentEnvRunner(config=ppo)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=400)
    raw = [np.asarray(e.get_rewards(), dtype=np.float64) for e in episodes]
    results = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=400)
    _, rms = reference_scaled([(e.id_, r) for e, r in zip(episodes, raw)], ppo.gamma)
    piece = learner._return_scaling_piece()
    assert piece.var == pytest.approx(rms.var, rel=1e-9)
    assert float(results[DEFAULT_MODULE_ID][RETURN_SCALE].peek()) == pytest.approx(
        np.sqrt(rms.var + 1e-8)
    )


def test_a_restored_depo_algorithm_continues_with_the_same_statistics(ray_session, tmp_path):
    cfg = small_depo_config(env=ENV, k=2, batch=400, return_scaling=True)
    algo = cfg.build_algo()
    try:
        algo.train()
        algo.train()
        saved = algo.learner_group._learner._return_scaling_piece().get_state()
        algo.save_to_path(str(tmp_path))
    finally:
        algo.stop()
    assert saved["count"] > 800 and saved["returns"]  # Pendulum's 200-step episodes run on
    restored = DEPO.from_checkpoint(str(tmp_path))
    try:
        assert restored.learner_group._learner._return_scaling_piece().get_state() == saved
    finally:
        restored.stop()


@pytest.mark.parametrize(
    "change, match",
    [
        ({"training": {"return_scaling": "yes"}}, "return_scaling='yes' must be True or False"),
        (
            {"training": {"return_scaling": True}, "learners": {"num_learners": 2}},
            "return_scaling=True with num_learners=2",
        ),
    ],
)
def test_bad_return_scaling_settings_are_refused_with_the_fix(change, match):
    cfg = DEPOConfig().environment(ENV)
    for method, kwargs in change.items():
        getattr(cfg, method)(**kwargs)
    with pytest.raises(ValueError, match=match):
        cfg.validate()
