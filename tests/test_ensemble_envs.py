"""``num_ensemble_envs``: the Eq. 6 ensemble drives env copies in training.

Checked against numpy references of the same weights: which policy drives each
sub-env, the ensemble's behaviour distribution and recorded log-probs, the
advantages and value targets of its rows (GAE with the mean of the critics), the
members' losses on its rows, which critics train on them, the metrics, and the
config's checks.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    connector_batch,
    loss_and_stats,
    module_of,
    numpy_gae,
    numpy_member_forward,
    small_depo_config,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo import DEPOConfig, IPPOConfig
from rllib_depo.names import (
    EPISODE_RETURN_MEAN,
    MEAN_RATIO,
    MEMBER_INDEX_COLUMN,
    NUM_ENV_STEPS_SAMPLED_MEMBER,
    TASK_LOSS,
    VF_LOSS,
    behaviour_key,
    member_key,
)
from rllib_depo.torch.depo_torch_learner import own_rows_index
from rllib_depo.torch.depo_torch_rl_module import DEPOTorchRLModule, behaviour_member

OBS = gym.spaces.Box(-10.0, 10.0, (4,), np.float32)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
ENV = "Hopper-v5"
K = 3


def numpy_gaussian_logp(x, mean, log_std):
    return (-0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


def test_behaviour_member_routes_k_of_every_k_plus_e_rows_to_members():
    # Hand-derived: K = 3, E = 2 -> rows 0-2 members, rows 3-4 the ensemble (index 3).
    assert [behaviour_member(j, 3, 2) for j in range(10)] == [0, 1, 2, 3, 3, 0, 1, 2, 3, 3]
    assert [behaviour_member(j, 3) for j in range(6)] == [0, 1, 2, 0, 1, 2]
    rows = behaviour_member(torch.arange(10), 3, 2)
    assert rows.tolist() == [behaviour_member(j, 3, 2) for j in range(10)]


@pytest.mark.parametrize("bounded", [False, True])
def test_ensemble_rows_act_with_the_average_mean_and_the_members_geometric_std(bounded):
    torch.manual_seed(0)
    module = DEPOTorchRLModule(
        observation_space=OBS,
        action_space=ACT,
        model_config={
            "num_policies": K,
            "fcnet_hiddens": [16, 8],
            "fcnet_activation": "tanh",
            "num_ensemble_envs": 1,
            "bounded_diversity": bounded,
        },
    )
    with torch.no_grad():
        module.log_std.copy_(torch.linspace(-1.0, 0.5, K * 2).reshape(K, 2))
        module.actor.net[-1].weight.mul_(40.0)  # push some means past the bounds
    obs = torch.as_tensor(np.random.default_rng(1).normal(size=(8, 4)), dtype=torch.float32)
    out = module.forward_exploration({Columns.OBS: obs})
    assert out[MEMBER_INDEX_COLUMN].tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    dist = out[Columns.ACTION_DIST_INPUTS].detach().numpy()
    log_std = module.log_std.detach().numpy()
    refs = np.stack([numpy_member_forward(module.actor, k, obs.numpy(), "tanh") for k in range(K)])
    assert np.abs(refs).max() > 1.0  # the bounds matter in this test
    executed = np.clip(refs, -1.0, 1.0) if bounded else refs
    for j in range(8):
        if j % 4 < K:
            expected_mean, expected_log_std = refs[j % 4, j], log_std[j % 4]
        else:
            expected_mean, expected_log_std = executed[:, j].mean(0), log_std.mean(0)
        np.testing.assert_allclose(dist[j, :2], expected_mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(dist[j, 2:], expected_log_std, rtol=1e-6, atol=1e-6)
    # Inference and evaluation modes are unchanged: the deterministic Eq. 6 ensemble.
    inference = module.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
    np.testing.assert_allclose(inference[:, :2].numpy(), executed.mean(0), rtol=1e-5, atol=1e-5)


def test_own_rows_index_leaves_the_ensembles_rows_to_no_member():
    member = torch.tensor([3, 0, 1, 3, 2, 0, 3])
    idx, valid = own_rows_index(member, 3)
    assert idx.shape[0] == 3
    for k, rows in enumerate([[1, 5], [2], [4]]):
        assert sorted(idx[k][valid[k]].tolist()) == rows


def build(**training):
    cfg = small_depo_config(env=ENV, k=K, batch=400, num_ensemble_envs=1, **training)
    assert cfg.num_envs_per_env_runner == K + 1
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return learner, runner.sample(num_timesteps=400)


def test_sampled_ensemble_rows_record_their_own_log_probs():
    learner, episodes = build()
    module = module_of(learner)
    log_std = module.log_std.detach().double().numpy()
    ensemble = [ep for ep in episodes if ep.get_extra_model_outputs(MEMBER_INDEX_COLUMN)[0] == K]
    total = sum(len(ep) for ep in episodes)
    # 1 of the K + 1 = 4 env copies (give or take the autoreset steps of done episodes).
    assert abs(sum(len(ep) for ep in ensemble) - total / (K + 1)) <= K + 1
    for ep in ensemble:
        obs = np.asarray(ep.get_observations())[:-1].astype(np.float64)
        means = np.stack([numpy_member_forward(module.actor, k, obs) for k in range(K)])
        logp = numpy_gaussian_logp(
            np.asarray(ep.get_actions(), dtype=np.float64), means.mean(0), log_std.mean(0)
        )
        np.testing.assert_allclose(
            np.asarray(ep.get_extra_model_outputs(Columns.ACTION_LOGP)), logp, rtol=1e-4, atol=1e-4
        )


def test_ensemble_rows_advantages_use_the_mean_of_the_critics():
    learner, episodes = build(normalize_advantages=False, lambda_=0.9)
    module = module_of(learner)
    batch = connector_batch(learner, episodes)
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    member = batch[MEMBER_INDEX_COLUMN].numpy()[valid]
    adv = batch[Postprocessing.ADVANTAGES].double().numpy()[valid]
    targets = batch[Postprocessing.VALUE_TARGETS].double().numpy()[valid]
    offset = 0
    for ep in episodes:
        n = len(ep)
        obs = np.asarray(ep.get_observations()).astype(np.float64)  # n + 1 observations
        critics = np.stack([numpy_member_forward(module.critic, k, obs)[:, 0] for k in range(K)])
        i = int(ep.get_extra_model_outputs(MEMBER_INDEX_COLUMN)[0])
        v = critics.mean(0) if i == K else critics[i]
        next_v = v[1:].copy()
        if ep.is_terminated:
            next_v[-1] = 0.0
        ref = numpy_gae(np.asarray(ep.get_rewards(), np.float64), v[:-1], next_v, 0.99, 0.9)
        assert (member[offset : offset + n] == i).all()
        np.testing.assert_allclose(adv[offset : offset + n], ref, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(targets[offset : offset + n], ref + v[:-1], rtol=1e-4, atol=1e-4)
        offset += n
    assert offset == valid.sum() and abs((member == K).sum() - offset / (K + 1)) <= K + 1


@pytest.mark.parametrize("shared_critic", [False, True])
def test_every_member_trains_on_the_ensembles_rows_and_critics_as_configured(shared_critic):
    learner, episodes = build(use_diversity=False, critic_on_shared_batch=shared_critic)
    module = module_of(learner)
    batch = connector_batch(learner, episodes)
    _, stats = loss_and_stats(learner, batch)
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    obs = batch[Columns.OBS].double().numpy()[valid]
    actions = batch[Columns.ACTIONS].double().numpy()[valid]
    behaviour_logp = batch[Columns.ACTION_LOGP].double().numpy()[valid]
    adv = batch[Postprocessing.ADVANTAGES].double().numpy()[valid]
    targets = batch[Postprocessing.VALUE_TARGETS].double().numpy()[valid]
    member = batch[MEMBER_INDEX_COLUMN].numpy()[valid]
    log_std = module.log_std.detach().double().numpy()
    eps = learner.config.clip_param
    for k in range(K):
        mean = numpy_member_forward(module.actor, k, obs)
        ratio = np.exp(numpy_gaussian_logp(actions, mean, log_std[k]) - behaviour_logp)
        # Eq. 18 over all rows, the ensemble's included.
        task = (np.clip(ratio, 0.0, 1.0 + eps) * adv).mean()
        assert stats[TASK_LOSS][k] == pytest.approx(-task, rel=1e-4, abs=1e-6)
        assert stats[MEAN_RATIO][k] == pytest.approx(ratio.mean(), rel=1e-4)
        # Critic k: its own rows (never the ensemble's), or every row when shared.
        rows = np.ones_like(member, bool) if shared_critic else member == k
        v = numpy_member_forward(module.critic, k, obs[rows])[:, 0]
        assert stats[VF_LOSS][k] == pytest.approx(((v - targets[rows]) ** 2).mean(), rel=1e-4)


def test_training_reports_the_ensembles_steps_and_returns(ray_session):
    config = (
        DEPOConfig()
        .environment("Hopper-v5")
        .env_runners(num_env_runners=0)
        .training(num_policies=K, train_batch_size=400, minibatch_size=200, num_ensemble_envs=1)
        .rl_module(model_config={"fcnet_hiddens": [32, 32]})
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        runners = algo.train()["env_runners"]
        steps = [runners[behaviour_key(i, K, NUM_ENV_STEPS_SAMPLED_MEMBER)] for i in range(K + 1)]
        # One env copy each (give or take the autoreset steps of done episodes), and
        # together every step sampled.
        assert sum(steps) == runners["num_env_steps_sampled"]
        assert max(steps) - min(steps) <= K + 1 and min(steps) >= 95, steps
        assert behaviour_key(K, K, EPISODE_RETURN_MEAN) == f"ensemble/{EPISODE_RETURN_MEAN}"
        assert np.isfinite(runners[behaviour_key(K, K, EPISODE_RETURN_MEAN)])
        assert np.isfinite(runners[member_key(0, EPISODE_RETURN_MEAN)])
    finally:
        algo.stop()


@pytest.mark.parametrize(
    "setting, match",
    [
        ({"num_ensemble_envs": -1}, "num_ensemble_envs=-1 is invalid"),
        ({"num_ensemble_envs": True}, "num_ensemble_envs=True is invalid"),
        ({"num_ensemble_envs": 1.5}, "num_ensemble_envs=1.5 is invalid"),
        (
            {"num_ensemble_envs": 1, "use_data_sharing": False},
            "the ensemble's rows would train no member",
        ),
    ],
)
def test_bad_ensemble_env_settings_are_refused_with_the_fix(setting, match):
    with pytest.raises(ValueError, match=match):
        DEPOConfig().environment(ENV).training(**setting).validate()


def test_env_copies_follow_k_plus_e_and_must_be_a_multiple_of_it():
    config = DEPOConfig().training(num_policies=4, num_ensemble_envs=2)
    assert config.num_envs_per_env_runner == 6
    config.env_runners(num_envs_per_env_runner=8)
    with pytest.raises(
        ValueError, match="not a multiple of num_policies \\+ num_ensemble_envs = 6"
    ):
        config.environment(ENV).validate()
    config.env_runners(num_envs_per_env_runner=12)
    config.environment(ENV).validate()
    assert DEPOConfig().num_envs_per_env_runner == 5  # the default: members only


@pytest.mark.parametrize("name, value", [("num_ensemble_envs", 1), ("num_policies", 3)])
def test_a_model_config_that_disagrees_with_the_setting_is_refused(name, value):
    config = DEPOConfig().environment(ENV).rl_module(model_config={name: value})
    with pytest.raises(ValueError, match=rf"model_config {name}={value} disagrees with {name}="):
        config.validate()
    config.training(**{name: value})  # agreeing: accepted
    config.validate()


def test_the_setting_survives_the_config_round_trips():
    config = DEPOConfig().training(num_policies=3, num_ensemble_envs=1)
    again = DEPOConfig.from_dict(config.to_dict())
    assert (again.num_ensemble_envs, again.num_envs_per_env_runner) == (1, 4)
    # The env copies still follow K + E when K changes later (as Tune resolves it).
    again.training(num_policies=4)
    assert again.num_envs_per_env_runner == 5
    assert again.model_config["num_ensemble_envs"] == 1


def test_a_non_finite_reward_on_the_ensembles_rows_names_the_ensemble():
    from rllib_depo.depo_advantages import check_finite_inputs

    rewards = torch.tensor([1.0, float("nan"), 2.0])
    with pytest.raises(ValueError, match="the Eq. 6 ensemble's rewards contain NaN at 1 of its 1"):
        check_finite_inputs(torch.zeros(3, 2), rewards, torch.tensor([0, 3, 1]), num_policies=3)


def test_ippo_refuses_ensemble_env_copies():
    with pytest.raises(ValueError, match="IPPO|the ensemble's rows would train no member"):
        IPPOConfig().environment(ENV).training(num_ensemble_envs=1).validate()
