"""The default mechanisms, numerically, against numpy references of the same weights:
advantage standardisation, the DVN's GAE, targets and loss, the KL rule's branches,
``entropy_coeff``, ``vf_loss_coeff``, ``critic_on_shared_batch`` and which critic
values each row in ``compute_values``."""

import copy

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
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo.names import (
    DIV_ADVANTAGES,
    DIV_REWARDS,
    DIV_VALUE_TARGETS,
    DVN_LOSS,
    KL_COEFF,
    MEMBER_INDEX_COLUMN,
    VF_LOSS,
    member_key,
)

ENV = "Hopper-v5"
K = 3


def build(batch=300, **training):
    cfg = small_depo_config(env=ENV, k=K, batch=batch, **training)
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return cfg, learner, runner.sample(num_timesteps=batch)


def test_advantages_are_standardised_task_over_the_shared_batch_diversity_per_member():
    _, raw_learner, episodes = build(normalize_advantages=False)
    _, learner, _ = build(normalize_advantages=True)
    learner.module.set_state(raw_learner.module.get_state())
    raw, std = connector_batch(raw_learner, episodes), connector_batch(learner, episodes)
    valid = raw[Columns.LOSS_MASK].numpy().astype(bool)
    a = raw[Postprocessing.ADVANTAGES].double().numpy()[valid]
    np.testing.assert_allclose(
        std[Postprocessing.ADVANTAGES].double().numpy()[valid],
        (a - a.mean()) / a.std(),
        rtol=1e-4,
        atol=1e-5,
    )
    d = raw[DIV_ADVANTAGES].double().numpy()[valid]  # (N, K): each member on its own
    np.testing.assert_allclose(
        std[DIV_ADVANTAGES].double().numpy()[valid],
        (d - d.mean(0)) / d.std(0),
        rtol=1e-4,
        atol=1e-5,
    )
    assert np.abs(d.mean(0)).max() > 1e-3  # standardisation really changed something


def test_dvn_advantages_targets_and_loss_follow_gae_with_the_dvn_as_baseline():
    cfg, learner, episodes = build(normalize_advantages=False, tau=0.5)
    # Move the targets away from the actors so the diversity rewards are not ~0.
    with torch.no_grad():
        for p in module_of(learner).target_actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    module = module_of(learner)
    batch = connector_batch(learner, episodes)
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    rewards_col = batch[DIV_REWARDS].double().numpy()[valid]
    adv_ref, target_ref, offset = [], [], 0
    for ep in episodes:
        n = len(ep)
        obs = np.asarray(ep.get_observations(slice(0, n + 1)))
        values = np.stack([numpy_member_forward(module.dvn, k, obs)[:, 0] for k in range(K)], 1)
        nxt = values[1:].copy()
        if ep.is_terminated:
            nxt[-1] = 0.0
        r = rewards_col[offset : offset + n]
        adv = np.stack(
            [
                numpy_gae(r[:, k], values[:-1, k], nxt[:, k], cfg.gamma, cfg.lambda_)
                for k in range(K)
            ],
            1,
        )
        adv_ref.append(adv)
        target_ref.append(adv + values[:-1])
        offset += n
    adv_ref, target_ref = np.concatenate(adv_ref), np.concatenate(target_ref)
    np.testing.assert_allclose(
        batch[DIV_ADVANTAGES].double().numpy()[valid], adv_ref, rtol=2e-4, atol=2e-5
    )
    np.testing.assert_allclose(
        batch[DIV_VALUE_TARGETS].double().numpy()[valid], target_ref, rtol=2e-4, atol=2e-5
    )
    assert np.abs(adv_ref).max() > 1e-3
    # The DVN loss: mean squared error of each member's DVN against its targets, all rows.
    _, stats = loss_and_stats(learner, batch)
    obs = batch[Columns.OBS].double().numpy()[valid]
    dvn = np.stack([numpy_member_forward(module.dvn, k, obs)[:, 0] for k in range(K)], 1)
    np.testing.assert_allclose(stats[DVN_LOSS], ((dvn - target_ref) ** 2).mean(0), rtol=1e-4)


def test_kl_rule_raises_lowers_or_keeps_each_members_coefficient():
    cfg, learner, _ = build(kl_coeff=0.4, kl_target=0.01)
    learner._update_module_kl_coeff(
        module_id=DEFAULT_MODULE_ID, config=cfg, kl_loss=np.array([0.05, 0.001, 0.01])
    )
    np.testing.assert_allclose(
        learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy(), [0.6, 0.2, 0.4]
    )
    # Logged per member after an update, and checkpointed with the learner.
    state = learner.get_state()
    _, other, _ = build(kl_coeff=0.4, kl_target=0.01)
    other.set_state(state)
    np.testing.assert_allclose(
        other.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy(), [0.6, 0.2, 0.4]
    )


def test_kl_coefficient_of_each_member_is_logged_after_an_update():
    _, learner, episodes = build()
    results = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=300)
    coeffs = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy()
    for k in range(K):
        assert float(results[DEFAULT_MODULE_ID][member_key(k, KL_COEFF)].peek()) == pytest.approx(
            coeffs[k]
        )


@pytest.mark.parametrize("name, coeff", [("entropy_coeff", 0.3), ("vf_loss_coeff", 2.5)])
def test_entropy_and_value_coefficients_scale_their_terms_in_the_loss(name, coeff):
    _, base, episodes = build(**{name: 0.0})
    _, scaled, _ = build(**{name: coeff})
    scaled.module.set_state(base.module.get_state())
    batch = connector_batch(base, episodes)
    loss0, stats = loss_and_stats(base, batch)
    loss1, _ = loss_and_stats(scaled, batch)
    log_std = module_of(base).log_std.detach().double().numpy()
    if name == "entropy_coeff":  # - c * sum_k H(pi_k), H of a diagonal Gaussian
        term = -(log_std + 0.5 * (1 + np.log(2 * np.pi))).sum()
    else:  # + c * sum_k vf_loss_k
        term = stats[VF_LOSS].sum()
    assert loss1 - loss0 == pytest.approx(coeff * term, rel=1e-4)


@pytest.mark.parametrize("shared", [False, True])
def test_critic_k_trains_on_its_own_rows_or_on_the_whole_shared_batch(shared):
    _, learner, episodes = build(critic_on_shared_batch=shared)
    batch = connector_batch(learner, episodes)
    _, stats = loss_and_stats(learner, batch)
    module = module_of(learner)
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    obs = batch[Columns.OBS].double().numpy()
    targets = batch[Postprocessing.VALUE_TARGETS].double().numpy()
    member = batch[MEMBER_INDEX_COLUMN].numpy()
    for k in range(K):
        rows = valid if shared else valid & (member == k)
        v = numpy_member_forward(module.critic, k, obs[rows])[:, 0]
        assert stats[VF_LOSS][k] == pytest.approx(((v - targets[rows]) ** 2).mean(), rel=1e-4)


def test_compute_values_uses_each_rows_behaviour_critic():
    _, learner, episodes = build()
    module = module_of(learner)
    batch = connector_batch(learner, episodes)
    obs = batch[Columns.OBS]
    member = batch[MEMBER_INDEX_COLUMN].long()
    values = (
        module.compute_values({Columns.OBS: obs, MEMBER_INDEX_COLUMN: member})
        .detach()
        .double()
        .numpy()
    )
    critics = np.stack(
        [numpy_member_forward(module.critic, k, obs.double().numpy())[:, 0] for k in range(K)]
    )
    np.testing.assert_allclose(
        values, critics[member.numpy(), np.arange(len(member))], rtol=1e-4, atol=1e-5
    )
    # Without the column (e.g. a user's call): the mean of all critics.
    mean = module.compute_values({Columns.OBS: obs}).detach().double().numpy()
    np.testing.assert_allclose(mean, critics.mean(0), rtol=1e-4, atol=1e-5)
