"""Each Sec. 4.4 ablation switch changes the quantity it names, checked on a fixed batch."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import module_of, numpy_gaussian_logp, numpy_member_forward, small_depo_config
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo import IPPOConfig
from rllib_depo.names import (
    BOOTSTRAP_MASK,
    DIV_ADVANTAGES,
    DIV_REWARDS,
    MEMBER_INDEX_COLUMN,
    TASK_LOSS,
)

ENV = "Hopper-v5"
K = 3


def build(batch=450, config_cls=None, **training):
    cfg = small_depo_config(env=ENV, k=K, batch=batch, config_cls=config_cls, **training)
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return cfg, learner, runner.sample(num_timesteps=batch)


def shared_batch(learner, episodes):
    out = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )
    return {k: torch.as_tensor(v) for k, v in out[DEFAULT_MODULE_ID].items()}


def losses(learner, batch):
    module = module_of(learner)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    fwd = module.forward_train(batch)
    task = learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
    )
    div = learner._depo_minibatch[DEFAULT_MODULE_ID].div_loss
    return task, div


def actor_grad(learner, batch, which="task", member=0):
    module = module_of(learner)
    task, div = losses(learner, batch)
    params = list(module.actor.parameters()) + [module.log_std]
    grads = torch.autograd.grad(task if which == "task" else div, params)
    return torch.cat([g[member].reshape(-1) for g in grads])


def perturb_rows(batch, rows):
    moved = dict(batch)
    moved[Postprocessing.ADVANTAGES] = torch.where(
        rows, batch[Postprocessing.ADVANTAGES] + 3.0, batch[Postprocessing.ADVANTAGES]
    )
    if DIV_ADVANTAGES in batch:
        moved[DIV_ADVANTAGES] = torch.where(
            rows[:, None], batch[DIV_ADVANTAGES] - 2.0, batch[DIV_ADVANTAGES]
        )
    return moved


@pytest.mark.parametrize("sharing", [True, False])
def test_without_sharing_member_k_ignores_other_members_rows(sharing):
    cfg, learner, eps = build(use_data_sharing=sharing)
    batch = shared_batch(learner, eps)
    others = batch[MEMBER_INDEX_COLUMN] != 0
    for which in ("task", "div"):
        same = torch.allclose(
            actor_grad(learner, batch, which),
            actor_grad(learner, perturb_rows(batch, others), which),
        )
        assert same != sharing, which


def test_bootstrap_masks_give_each_member_its_own_subset():
    cfg, learner, eps = build(batch=900, use_bootstrap_masks=True, bootstrap_mask_prob=0.5)
    batch = shared_batch(learner, eps)
    mask = batch[BOOTSTRAP_MASK]
    assert mask.shape == (len(mask), K) and mask.dtype == torch.bool
    assert 0.4 < mask.float().mean() < 0.6
    for i in range(K):
        for j in range(i + 1, K):
            assert not torch.equal(mask[:, i], mask[:, j])
    # Member 0's gradients ignore rows outside its subset, not those inside.
    assert torch.allclose(
        actor_grad(learner, batch), actor_grad(learner, perturb_rows(batch, ~mask[:, 0]))
    )
    assert not torch.allclose(
        actor_grad(learner, batch), actor_grad(learner, perturb_rows(batch, mask[:, 0]))
    )


def _gae(rewards, values, gamma, lam):
    adv, running = np.zeros(len(rewards)), 0.0
    for t in reversed(range(len(rewards))):
        running = rewards[t] + gamma * values[t + 1] - values[t] + gamma * lam * running
        adv[t] = running
    return adv


def test_value_replay_takes_member_ks_advantages_from_member_ks_critic():
    cfg, learner, eps = build(use_value_replay=True, normalize_advantages=False)
    module = module_of(learner)
    batch = shared_batch(learner, eps)
    adv = batch[Postprocessing.ADVANTAGES].numpy()
    assert adv.shape[1] == K
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    for k in range(K):
        ref = []
        for ep in eps:
            v = numpy_member_forward(
                module.critic, k, np.asarray(ep.get_observations(slice(0, len(ep) + 1)))
            )[:, 0]
            if ep.is_terminated:
                v[-1] = 0.0
            ref.append(
                _gae(np.asarray(ep.get_rewards(), dtype=np.float64), v, cfg.gamma, cfg.lambda_)
            )
        np.testing.assert_allclose(adv[valid, k], np.concatenate(ref), rtol=2e-4, atol=2e-4)


def test_without_dvn_the_diversity_advantage_is_the_discounted_diversity_return():
    cfg, learner, eps = build(use_dvn=False, normalize_advantages=False)
    batch = shared_batch(learner, eps)
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    r = batch[DIV_REWARDS].numpy()
    ref, start = [], 0
    for ep in eps:
        n = len(ep) + 1
        g = np.zeros((len(ep), K))
        running = np.zeros(K)
        for t in reversed(range(len(ep))):
            running = r[start + t] + cfg.gamma * running
            g[t] = running
        ref.append(g)
        start += n
    np.testing.assert_allclose(
        batch[DIV_ADVANTAGES].numpy()[valid], np.concatenate(ref), rtol=1e-4, atol=1e-5
    )
    module = module_of(learner)
    before = [p.detach().clone() for p in module.dvn.parameters()]
    learner.update(episodes=copy.deepcopy(eps), num_epochs=1, minibatch_size=450)
    assert all(torch.equal(a, b) for a, b in zip(before, module.dvn.parameters()))


def test_without_delayed_update_diversity_is_against_the_current_members():
    cfg, learner, eps = build(use_delayed_update=False)
    module = module_of(learner)
    with torch.no_grad():  # make targets differ from the members: must be ignored
        for p in module.target_actor.parameters():
            p.add_(1.0)
    batch = shared_batch(learner, eps)
    obs = batch[Columns.OBS].numpy()
    means = np.stack([numpy_member_forward(module.actor, k, obs) for k in range(K)])
    ref = ((means[:, None] - means[None]) ** 2).sum(-1).mean(1).T  # (N, K)
    np.testing.assert_allclose(batch[DIV_REWARDS].numpy(), ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("tsc", [True, False])
def test_two_side_clip_switch_changes_only_the_surrogate(tsc):
    cfg, learner, eps = build(use_two_side_clip=tsc, use_diversity=False, kl_coeff=0.0)
    module = module_of(learner)
    batch = shared_batch(learner, eps)
    with torch.no_grad():  # move member 1 so that ratios leave the clip range
        module.actor.net[-1].bias[1] += 0.8
    learner._depo_iteration.clear()
    losses(learner, batch)
    task_loss = learner._depo_iteration[DEFAULT_MODULE_ID].sums[TASK_LOSS].numpy()
    obs, act = batch[Columns.OBS].numpy(), batch[Columns.ACTIONS].numpy()
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    adv = batch[Postprocessing.ADVANTAGES].numpy()
    eps_clip = cfg.clip_param
    for k in range(K):
        logp = numpy_gaussian_logp(
            act, numpy_member_forward(module.actor, k, obs), module.log_std[k].detach().numpy()
        )
        rho = np.exp(logp - batch[Columns.ACTION_LOGP].numpy())
        if tsc:
            surr = np.clip(rho, 0, 1 + eps_clip) * adv
        else:
            surr = np.minimum(rho * adv, np.clip(rho, 1 - eps_clip, 1 + eps_clip) * adv)
        assert task_loss[k] == pytest.approx(-surr[valid].mean(), rel=1e-3, abs=1e-5)


def _flat(grads, params, k):
    return torch.cat([grads[p][k].reshape(-1) for p in params]).double().numpy()


@pytest.mark.parametrize("fusion", ["extra_loss", "adaptive_bisector"])
def test_adaptive_fusions_combine_gradients_as_the_paper_says(fusion):
    cfg, learner, eps = build(fusion=fusion, fusion_beta=0.3, grad_clip=None)
    module = module_of(learner)
    batch = shared_batch(learner, eps)
    params = list(module.actor.parameters()) + [module.log_std]
    task, div = losses(learner, batch)
    g_t = torch.autograd.grad(task, params, retain_graph=True)
    g_d = torch.autograd.grad(div, params, retain_graph=True)
    grads = learner.compute_gradients({DEFAULT_MODULE_ID: task})
    beta = 0.3
    for k in range(K):
        gt = torch.cat([g[k].reshape(-1) for g in g_t]).double().numpy()
        gd = torch.cat([g[k].reshape(-1) for g in g_d]).double().numpy()
        if fusion == "extra_loss":
            ref = gt + beta * gd
        else:
            d = (1 - beta) * gt / np.linalg.norm(gt) + beta * gd / np.linalg.norm(gd)
            d /= np.linalg.norm(d)
            ref = ((1 - beta) * gt @ d + beta * gd @ d) * d
        np.testing.assert_allclose(_flat(grads, params, k), ref, rtol=1e-3, atol=1e-7)


def test_beta_follows_diversity_against_its_running_mean():
    cfg, learner, eps = build(fusion="adaptive_bisector", fusion_beta=0.5, beta_window=3)
    seq = [np.array([1.0, 1.0, 1.0]), np.array([0.5, 2.0, 1.0]), np.array([0.1, 3.0, 0.9])]
    betas = [learner.adapt_fusion_beta(DEFAULT_MODULE_ID, d).copy() for d in seq]
    np.testing.assert_allclose(betas[0], [0.5, 0.5, 0.5])  # no history yet
    np.testing.assert_allclose(betas[1], [0.55, 0.45, 0.45])  # below / above / equal to mean 1.0
    np.testing.assert_allclose(betas[2], [0.6, 0.4, 0.5])  # means 0.75, 1.5, 1.0
    for i in range(30):  # member 0 ever less diverse, member 1 ever more: beta stays in [0, 1]
        learner.adapt_fusion_beta(DEFAULT_MODULE_ID, np.array([0.5**i * 0.05, 4.0 + i, 0.9]))
    b = learner.depo_betas[DEFAULT_MODULE_ID]
    assert b[0] == pytest.approx(1.0) and b[1] == pytest.approx(0.0)
    assert len(learner.depo_diversity_history[DEFAULT_MODULE_ID]) == 3


def test_without_diversity_only_the_task_gradient_trains_the_actor():
    cfg, learner, eps = build(use_diversity=False)
    batch = shared_batch(learner, eps)
    assert DIV_REWARDS not in batch and DIV_ADVANTAGES not in batch
    task, div = losses(learner, batch)
    assert div is None
    module = module_of(learner)
    params = list(module.actor.parameters()) + [module.log_std]
    ref = torch.autograd.grad(task, params, retain_graph=True)
    grads = learner.compute_gradients({DEFAULT_MODULE_ID: task})  # before clipping
    for p, g in zip(params, ref):  # exactly the task gradient, length included
        torch.testing.assert_close(grads[p], g, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize(
    "training, absent",
    [
        (
            dict(use_diversity=False),
            {
                "diversity_loss",
                "dvn_loss",
                "diversity_reward_mean",
                "objective_similarity",
                "dvn_grad_norm",
            },
        ),
        (dict(use_dvn=False), {"dvn_loss", "dvn_grad_norm"}),
        (dict(), set()),
    ],
)
def test_metrics_a_run_does_not_compute_are_not_logged(training, absent):
    # A logged 0 would read as a measured "no diversity" in results and plots.
    cfg, learner, eps = build(**training)
    stats = learner.update(episodes=copy.deepcopy(eps), num_epochs=1, minibatch_size=450)[
        DEFAULT_MODULE_ID
    ]
    per_member = {
        "task_loss",
        "vf_loss",
        "kl",
        "mean_ratio",
        "diversity_loss",
        "dvn_loss",
        "diversity_reward_mean",
        "objective_similarity",
        "actor_grad_norm",
        "critic_grad_norm",
        "dvn_grad_norm",
    }
    for name in per_member:
        for k in range(K):
            assert (f"member_{k}/{name}" in stats) == (name not in absent), (name, k)
    for name in ("diversity_reward_mean", "objective_similarity"):
        assert (name in stats) == (name not in absent), name
    if not absent:
        assert float(stats["diversity_reward_mean"].peek()) > 0  # measured, and Eq. 19's r_d >= 0


def test_ippo_is_depo_without_sharing_diversity_or_tsc():
    cfg, learner, eps = build(config_cls=IPPOConfig)
    assert (cfg.use_data_sharing, cfg.use_diversity, cfg.use_two_side_clip) == (False, False, False)
    batch = shared_batch(learner, eps)
    others = batch[MEMBER_INDEX_COLUMN] != 0
    assert torch.allclose(
        actor_grad(learner, batch), actor_grad(learner, perturb_rows(batch, others))
    )


@pytest.mark.parametrize(
    "settings, message",
    [
        (dict(fusion="sum"), "fusion='sum' is unknown"),
        (dict(aggregation="mode"), "aggregation='mode' is unknown"),
        (
            dict(use_bootstrap_masks=True, use_data_sharing=False),
            "use_bootstrap_masks=True with use_data_sharing=False",
        ),
        (dict(use_bootstrap_masks=True, bootstrap_mask_prob=0.0), "bootstrap_mask_prob=0.0"),
        (
            dict(use_value_replay=True, use_data_sharing=False),
            "use_value_replay=True with use_data_sharing=False",
        ),
        (
            dict(use_diversity=False, fusion="extra_loss"),
            "fusion='extra_loss' has no effect with use_diversity=False",
        ),
        (dict(use_diversity=False, use_dvn=False), "use_dvn=False has no effect"),
        (dict(beta_window=0), "beta_window=0"),
        (dict(fusion="adaptive_bisector", fusion_beta=3.0), "fusion_beta=3.0 must lie in"),
        (dict(grad_clip_by="value"), "grad_clip_by='value'"),
    ],
)
def test_invalid_ablation_combinations_are_rejected(settings, message):
    cfg = small_depo_config(env=ENV, k=K).training(**settings)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        cfg.validate()


def test_ippo_refuses_depo_mechanisms():
    cfg = IPPOConfig().environment(ENV).training(use_diversity=True)
    with pytest.raises(ValueError, match="IPPO trains independent PPO policies: use_diversity"):
        cfg.validate()


def test_exploration_off_and_parallel_evaluation_are_rejected():
    with pytest.raises(ValueError, match="explore=False in the training config"):
        small_depo_config(env=ENV, k=K).env_runners(explore=False).validate()
    with pytest.raises(ValueError, match="evaluation_parallel_to_training=True"):
        small_depo_config(env=ENV, k=K).evaluation(
            evaluation_interval=1, evaluation_parallel_to_training=True
        ).validate()


def test_use_kl_loss_false_drops_the_kl_term():
    cfg, learner, eps = build(use_kl_loss=False, kl_coeff=50.0, use_diversity=False)
    module = module_of(learner)
    batch = shared_batch(learner, eps)
    with torch.no_grad():  # members away from the behaviour policies: KL > 0
        module.actor.net[-1].bias.add_(0.5)
    task_off, _ = losses(learner, batch)
    learner.config.get_config_for_module(DEFAULT_MODULE_ID).use_kl_loss = True
    task_on, _ = losses(learner, batch)
    assert float(task_on) > float(task_off) + 1.0


def test_huge_ratios_on_rows_a_member_skips_do_not_make_nan():
    cfg, learner, eps = build(use_data_sharing=False)
    batch = shared_batch(learner, eps)
    # Behaviour log-probs far below member 0's on rows member 0 does not train on:
    # pi_0 / pi_i overflows float32 there.
    others = batch[MEMBER_INDEX_COLUMN] != 0
    batch[Columns.ACTION_LOGP] = torch.where(
        others, batch[Columns.ACTION_LOGP] - 200.0, batch[Columns.ACTION_LOGP]
    )
    g = actor_grad(learner, batch, "task", member=0)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
