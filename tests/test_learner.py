"""DEPOTorchLearner and DEPOAdvantages on a fixed batch of real Hopper-v5 episodes.

Each check uses an independent reference: a numpy forward of the member's weight
slices, a plain GAE loop, a numpy Eq. 20.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    module_of,
    numpy_gaussian_logp,
    numpy_kl_rule,
    numpy_member_forward,
    small_depo_config,
)
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo.names import DIV_REWARDS, KL, KL_COEFF, MEMBER_INDEX_COLUMN, member_key

ENV = "Hopper-v5"  # terminates early under random policies: both episode ends occur


def build(k=3, batch=600, **training):
    cfg = small_depo_config(env=ENV, k=k, batch=batch, **training)
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=batch)
    return cfg, learner, runner, episodes


@pytest.fixture(scope="module")
def setup():
    return build(k=3, batch=600, normalize_advantages=False, critic_on_shared_batch=False)


def connector_batch(learner, episodes):
    out = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )
    return {
        k: (v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v))
        for k, v in out[DEFAULT_MODULE_ID].items()
    }


def member_of(ep):
    ids = np.asarray(ep.get_extra_model_outputs(MEMBER_INDEX_COLUMN))
    assert (ids == ids[0]).all(), "an episode changed behaviour member"
    return int(ids[0])


def test_every_member_samples_its_share_and_logs_its_own_logprob(setup):
    cfg, learner, runner, episodes = setup
    module = module_of(learner)
    steps = np.zeros(3)
    for ep in episodes:
        m = member_of(ep)
        steps[m] += len(ep)
        obs = np.asarray(ep.get_observations(slice(0, len(ep))))
        actions = np.asarray(ep.get_actions())
        logp = np.asarray(ep.get_extra_model_outputs(Columns.ACTION_LOGP))
        mean = numpy_member_forward(module.actor, m, obs)
        ref = numpy_gaussian_logp(
            actions, mean, module.log_std[m].detach().numpy().astype(np.float64)
        )
        np.testing.assert_allclose(logp, ref, rtol=1e-4, atol=1e-4)
    # n = N/K each, less one step per reset of that member's env copies.
    n_eps = np.bincount([member_of(ep) for ep in episodes], minlength=3)
    assert (steps <= 600 / 3 + 3).all() and (steps >= 600 / 3 - n_eps - 3).all(), (steps, n_eps)


def test_task_advantages_are_gae_with_the_behaviour_critic(setup):
    cfg, learner, runner, episodes = setup
    module = module_of(learner)
    batch = connector_batch(learner, episodes)
    gamma, lam = cfg.gamma, cfg.lambda_
    advs, terminated_seen = [], False
    for ep in episodes:
        m = member_of(ep)
        obs = np.asarray(ep.get_observations(slice(0, len(ep) + 1)))  # s_0 .. s_T
        rewards = np.asarray(ep.get_rewards(), dtype=np.float64)
        v = numpy_member_forward(module.critic, m, obs)[:, 0]
        if ep.is_terminated:
            v[-1] = 0.0
            terminated_seen = True
        adv, running = np.zeros(len(ep)), 0.0
        for t in reversed(range(len(ep))):
            delta = rewards[t] + gamma * v[t + 1] - v[t]
            running = delta + gamma * lam * running
            adv[t] = running
        advs.append(adv)
    assert terminated_seen
    valid = batch[Columns.LOSS_MASK].astype(bool)
    np.testing.assert_allclose(
        batch[Postprocessing.ADVANTAGES][valid], np.concatenate(advs), rtol=2e-4, atol=2e-4
    )
    behaviour_v = np.concatenate(
        [
            numpy_member_forward(
                module.critic, member_of(ep), np.asarray(ep.get_observations(slice(0, len(ep))))
            )[:, 0]
            for ep in episodes
        ]
    )
    np.testing.assert_allclose(
        batch[Postprocessing.VALUE_TARGETS][valid],
        np.concatenate(advs) + behaviour_v,
        rtol=2e-4,
        atol=2e-4,
    )


def test_single_member_diversity_is_zero_until_its_target_moves():
    cfg, learner, runner, episodes = build(k=1, batch=300, tau=0.5)
    batch = connector_batch(learner, episodes)
    assert batch[DIV_REWARDS].shape[1] == 1
    assert np.all(batch[DIV_REWARDS] == 0.0)
    learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=300)
    batch = connector_batch(learner, episodes)
    assert np.all(batch[DIV_REWARDS] >= 0.0) and batch[DIV_REWARDS].mean() > 0.0


def test_one_update_moves_every_member_and_targets_by_tau():
    tau = 0.3
    cfg, learner, runner, episodes = build(k=3, batch=600, tau=tau)
    module = module_of(learner)
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    coeffs_before = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].detach().clone().numpy()
    results = learner.update(episodes=copy.deepcopy(episodes), num_epochs=2, minibatch_size=300)
    after = {n: p.detach().clone() for n, p in module.named_parameters()}
    for name, p in after.items():
        if name.startswith("target_actor"):
            continue
        for k in range(3):
            assert not torch.equal(p[k], before[name][k]), (name, k)
    # Eq. 21 once per update() call, after the SGD epochs.
    for (name, t), (_, a) in zip(
        module.target_actor.named_parameters(), module.actor.named_parameters()
    ):
        ref = (1 - tau) * before["target_actor." + name] + tau * a.detach()
        torch.testing.assert_close(t.detach(), ref, rtol=1e-6, atol=1e-7)
    # PPO's adaptive-KL rule, per member.
    stats = results[DEFAULT_MODULE_ID]
    coeffs_after = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].detach().numpy()
    for k in range(3):
        kl = float(stats[member_key(k, KL)].peek())
        assert coeffs_after[k] == pytest.approx(numpy_kl_rule(coeffs_before[k], kl, cfg.kl_target))
        assert float(stats[member_key(k, KL_COEFF)].peek()) == pytest.approx(coeffs_after[k])


def _minibatch(learner, episodes):
    batch = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )[DEFAULT_MODULE_ID]
    return {k: torch.as_tensor(v) for k, v in batch.items()}


def test_critic_k_learns_only_from_the_rows_member_k_collected(setup):
    cfg, learner, runner, episodes = setup
    module = module_of(learner)
    batch = _minibatch(learner, episodes)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)

    def critic_grads(b):
        fwd = module.forward_train(b)
        loss = learner.compute_loss_for_module(
            module_id=DEFAULT_MODULE_ID, config=config, batch=b, fwd_out=fwd
        )
        learner._depo_minibatch.clear()
        return torch.autograd.grad(loss, list(module.critic.parameters()))

    ref = critic_grads(batch)
    moved = dict(batch)
    others = batch[MEMBER_INDEX_COLUMN] != 0
    moved[Postprocessing.VALUE_TARGETS] = torch.where(
        others, batch[Postprocessing.VALUE_TARGETS] + 5.0, batch[Postprocessing.VALUE_TARGETS]
    )
    new = critic_grads(moved)
    for g0, g1 in zip(ref, new):
        torch.testing.assert_close(g0[0], g1[0])  # member 0 sees only its own rows
        assert not torch.allclose(g0[1], g1[1])


def _numpy_fuse(gt, gd):
    z = lambda x: x / np.linalg.norm(x)  # noqa: E731
    d = z(z(gt) + z(gd))
    return (gt @ d + min(gd @ d, gt @ d)) / 2 * d


def test_actor_gradient_is_the_eq20_fusion_of_task_and_diversity_gradients(setup):
    cfg, learner, runner, episodes = setup
    module = module_of(learner)
    batch = _minibatch(learner, episodes)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    actor = list(module.actor.parameters()) + [module.log_std]
    fwd = module.forward_train(batch)
    task = learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
    )
    div = learner._depo_minibatch[DEFAULT_MODULE_ID].div_loss
    g_t = (
        torch.cat(
            [g.reshape(3, -1) for g in torch.autograd.grad(task, actor, retain_graph=True)], 1
        )
        .double()
        .numpy()
    )
    g_d = (
        torch.cat([g.reshape(3, -1) for g in torch.autograd.grad(div, actor, retain_graph=True)], 1)
        .double()
        .numpy()
    )
    # Unclipped (compute_gradients): Eq. 20 exactly, length included.
    raw = learner.compute_gradients({DEFAULT_MODULE_ID: task})
    fused = torch.cat([raw[p].reshape(3, -1) for p in actor], 1).double().numpy()
    for k in range(3):
        ref = _numpy_fuse(g_t[k], g_d[k])
        np.testing.assert_allclose(fused[k], ref, rtol=1e-4, atol=1e-9 * np.abs(ref).max())
        assert fused[k] @ g_t[k] >= 0 and fused[k] @ g_d[k] >= 0
    # Clipped (postprocess_gradients): the same direction, scaled by each member's own
    # factor min(1, grad_clip / ||member k's whole gradient||).
    others = list(module.critic.parameters()) + list(module.dvn.parameters())
    clipped = learner.postprocess_gradients(dict(raw))
    for k in range(3):
        whole = np.sqrt(sum(float(raw[p][k].double().pow(2).sum()) for p in actor + others))
        factor = min(1.0, cfg.grad_clip / (whole + 1e-6))
        got = torch.cat([clipped[p][k].reshape(-1) for p in actor]).double().numpy()
        np.testing.assert_allclose(got, fused[k] * factor, rtol=1e-5, atol=1e-12)


def test_identical_members_stay_identical_through_updates():
    """Same weights + same shared batch => same updates: no member reads another's
    gradient memory (a strided gradient once made fused Adam do exactly that)."""
    # Critics on the shared batch too, so that per-member clipping sees equal norms.
    cfg, learner, runner, _ = build(
        k=3, batch=300, use_diversity=False, critic_on_shared_batch=True
    )
    module = module_of(learner)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(p[0:1].expand_as(p))
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    for _ in range(2):
        learner.update(episodes=runner.sample(num_timesteps=300), num_epochs=2, minibatch_size=150)
    for name, p in module.actor.named_parameters():
        for k in range(1, 3):
            torch.testing.assert_close(p[k], p[0], rtol=0, atol=0, msg=name)
