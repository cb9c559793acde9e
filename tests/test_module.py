"""DEPOTorchRLModule: shapes, routing of sub-envs to members, independence, aggregation."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import numpy_member_forward
from ray.rllib.core.columns import Columns

from rllib_depo.names import DVN_VALUES, LOG_STD, MEANS, MEMBER_INDEX_COLUMN
from rllib_depo.torch.depo_torch_rl_module import DEPOTorchRLModule

OBS = gym.spaces.Box(-10.0, 10.0, (4,), np.float32)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def make_module(k=3, inference_only=False, **model_config):
    torch.manual_seed(0)
    cfg = {"num_policies": k, "fcnet_hiddens": [16, 8], "fcnet_activation": "tanh", **model_config}
    module = DEPOTorchRLModule(
        observation_space=OBS, action_space=ACT, inference_only=inference_only, model_config=cfg
    )
    with torch.no_grad():  # distinct log-stds so that routing mistakes show in them too
        module.log_std.copy_(torch.linspace(-1.0, 0.5, k * 2).reshape(k, 2))
    return module


def obs_batch(b, seed=1):
    return torch.as_tensor(np.random.default_rng(seed).normal(size=(b, 4)), dtype=torch.float32)


def test_shapes_and_honoured_model_config():
    m = make_module(k=3)
    obs = obs_batch(6)
    out = m.forward_exploration({Columns.OBS: obs})
    assert out[Columns.ACTION_DIST_INPUTS].shape == (6, 4)
    assert out[MEMBER_INDEX_COLUMN].tolist() == [0, 1, 2, 0, 1, 2]
    train = m.forward_train({Columns.OBS: obs})
    assert train[MEANS].shape == (3, 6, 2)
    assert train[LOG_STD].shape == (3, 2)
    assert train[DVN_VALUES].shape == (3, 6)
    assert m.compute_values(
        {Columns.OBS: obs, MEMBER_INDEX_COLUMN: out[MEMBER_INDEX_COLUMN]}
    ).shape == (6,)
    # fcnet_hiddens [16, 8] and tanh, as configured.
    shapes = [tuple(p.shape) for n, p in m.actor.named_parameters() if n.endswith("weight")]
    assert shapes == [(3, 4, 16), (3, 16, 8), (3, 8, 2)]
    assert isinstance(m.actor.net[1], torch.nn.Tanh)


@pytest.mark.parametrize("b", [6, 12, 5, 7])
def test_sub_env_j_is_driven_by_member_j_mod_k(b):
    m = make_module(k=3)
    obs = obs_batch(b)
    out = m.forward_exploration({Columns.OBS: obs})
    dist = out[Columns.ACTION_DIST_INPUTS].numpy()
    for j in range(b):
        k = j % 3
        mean_ref = numpy_member_forward(m.actor, k, obs[j : j + 1].numpy(), "tanh")[0]
        np.testing.assert_allclose(dist[j, :2], mean_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(dist[j, 2:], m.log_std[k].detach().numpy(), rtol=1e-6)
        assert out[MEMBER_INDEX_COLUMN][j].item() == k


def test_ensemble_inference_is_the_eq6_average_and_member_mode_acts_alone():
    m = make_module(k=3)
    obs = obs_batch(5)
    refs = np.stack([numpy_member_forward(m.actor, k, obs.numpy(), "tanh") for k in range(3)])
    inf = m.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS].numpy()
    np.testing.assert_allclose(inf[:, :2], refs.mean(0), rtol=1e-5, atol=1e-6)
    # Exploring, the average of K independent Gaussian samples has variance sum(s^2)/K^2.
    m.set_policy_mode("ensemble")
    exp = m.forward_exploration({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS].numpy()
    std = np.exp(m.log_std.detach().numpy())
    np.testing.assert_allclose(np.exp(exp[0, 2:]), np.sqrt((std**2).sum(0)) / 3, rtol=1e-5)
    m.set_policy_mode(2)
    for fwd in (m.forward_inference, m.forward_exploration):
        out = fwd({Columns.OBS: obs})
        np.testing.assert_allclose(
            out[Columns.ACTION_DIST_INPUTS].numpy()[:, :2], refs[2], rtol=1e-5, atol=1e-6
        )
        assert set(out[MEMBER_INDEX_COLUMN].tolist()) == {2}


def test_sampled_ensemble_action_distribution_matches_averaged_member_samples():
    m = make_module(k=3)
    m.set_policy_mode("ensemble")
    obs = obs_batch(1).expand(20000, 4)
    dist_in = m.forward_exploration({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
    mean, log_std = dist_in.chunk(2, -1)
    ens = (mean + torch.exp(log_std) * torch.randn_like(mean)).numpy()
    # Reference: draw from each member, then average (Eq. 6).
    means = np.stack(
        [numpy_member_forward(m.actor, k, obs[:1].numpy(), "tanh")[0] for k in range(3)]
    )
    std = np.exp(m.log_std.detach().numpy())
    rng = np.random.default_rng(0)
    ref = (means[None] + std[None] * rng.normal(size=(20000, 3, 2))).mean(1)
    np.testing.assert_allclose(ens.mean(0), ref.mean(0), atol=0.02)
    np.testing.assert_allclose(ens.std(0), ref.std(0), rtol=0.05)


def test_one_members_loss_leaves_every_other_member_at_zero_gradient():
    m = make_module(k=4)
    obs = obs_batch(10)
    out = m.forward_train({Columns.OBS: obs})
    loss = out[MEANS][1].pow(2).sum() + out[LOG_STD][1].sum() + out[DVN_VALUES][1].sum()
    loss = loss + m.critic_values(obs)[1].sum()
    loss.backward()
    for name, p in m.named_parameters():
        if p.grad is None:
            assert name.startswith("target_actor")
            continue
        for k in range(4):
            if k == 1:
                assert p.grad[k].abs().sum() > 0, name
            else:
                assert torch.all(p.grad[k] == 0), (name, k)


def test_members_start_with_different_weights_and_targets_start_as_copies():
    m = make_module(k=5)
    for name, p in m.named_parameters():
        if name == "log_std":
            continue
        flat = p.detach().reshape(5, -1)
        for i in range(5):
            for j in range(i + 1, 5):
                assert not torch.equal(flat[i], flat[j]), name
    for p, t in zip(m.actor.parameters(), m.target_actor.parameters()):
        assert torch.equal(p, t) and not t.requires_grad


def test_inference_only_module_drops_learner_parts():
    full = make_module(k=2)
    light = make_module(k=2, inference_only=True)
    assert not hasattr(light, "dvn") and not hasattr(light, "target_actor")
    state = full.get_state(inference_only=True)
    assert not any(k.startswith(("dvn", "target_actor")) for k in state)
    light.set_state(state)
    obs = obs_batch(4)
    a = full.forward_exploration({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
    b = light.forward_exploration({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
    assert torch.equal(a, b)


def test_unsupported_spaces_and_modes_are_rejected_with_a_reason():
    with pytest.raises(ValueError, match="continuous"):
        DEPOTorchRLModule(
            observation_space=OBS, action_space=gym.spaces.Discrete(3), model_config={}
        )
    with pytest.raises(ValueError, match="flat 1-D Box observation"):
        DEPOTorchRLModule(
            observation_space=gym.spaces.Box(0, 1, (3, 3)), action_space=ACT, model_config={}
        )
    m = make_module(k=3)
    for bad in (3, -1, "median?"):
        with pytest.raises(ValueError, match="policy mode"):
            m.set_policy_mode(bad)


def _set_constant_critics(module, values):
    """Critic k outputs values[k] everywhere (hand-built voting case)."""
    with torch.no_grad():
        last = [m for m in module.critic.net if hasattr(m, "weight")][-1]
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(values, dtype=torch.float32).reshape(-1, 1, 1))


def test_voting_acts_with_the_member_whose_critic_is_highest():
    m = make_module(k=3)
    obs = obs_batch(4)
    refs = np.stack([numpy_member_forward(m.actor, k, obs.numpy(), "tanh") for k in range(3)])
    m.set_policy_mode("voting")
    for best, values in ((1, [0.0, 5.0, 2.0]), (2, [0.0, -1.0, 0.5]), (0, [3.0, 1.0, 2.0])):
        _set_constant_critics(m, values)
        out = m.forward_inference({Columns.OBS: obs})
        np.testing.assert_allclose(
            out[Columns.ACTION_DIST_INPUTS].numpy()[:, :2], refs[best], rtol=1e-5, atol=1e-6
        )
        assert set(out[MEMBER_INDEX_COLUMN].tolist()) == {best}
    # State-dependent values: each row picks the member whose critic is highest there.
    torch.manual_seed(3)
    m2 = make_module(k=3)
    obs = obs_batch(64)
    values = np.stack(
        [numpy_member_forward(m2.critic, k, obs.numpy(), "tanh")[:, 0] for k in range(3)]
    )
    best = values.argmax(0)
    assert len(set(best.tolist())) > 1
    m2.set_policy_mode("voting")
    out = m2.forward_inference({Columns.OBS: obs})
    assert out[MEMBER_INDEX_COLUMN].tolist() == best.tolist()
    means = np.stack([numpy_member_forward(m2.actor, k, obs.numpy(), "tanh") for k in range(3)])
    np.testing.assert_allclose(
        out[Columns.ACTION_DIST_INPUTS].numpy()[:, :2],
        means[best, np.arange(64)],
        rtol=1e-5,
        atol=1e-6,
    )


def test_elite_and_median_act_with_the_selected_members_and_average_before():
    m = make_module(k=3)
    obs = obs_batch(4)
    refs = np.stack([numpy_member_forward(m.actor, k, obs.numpy(), "tanh") for k in range(3)])
    for mode in ("elite", "median"):
        m.set_policy_mode(mode)  # not evaluated yet: the Eq. 6 average
        out = m.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS].numpy()
        np.testing.assert_allclose(out[:, :2], refs.mean(0), rtol=1e-5, atol=1e-6)
    m.set_selected_members(elite=2, median=0)
    for mode, k in (("elite", 2), ("median", 0)):
        m.set_policy_mode(mode)
        out = m.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS].numpy()
        np.testing.assert_allclose(out[:, :2], refs[k], rtol=1e-5, atol=1e-6)
    # The choice is module state: it travels with weights and checkpoints.
    other = make_module(k=3)
    other.set_state(m.get_state())
    assert other.elite_member.item() == 2 and other.median_member.item() == 0


def test_configured_aggregation_is_what_inference_uses():
    m = make_module(k=3, aggregation="voting")
    _set_constant_critics(m, [0.0, 0.0, 9.0])
    obs = obs_batch(3)
    ref = numpy_member_forward(m.actor, 2, obs.numpy(), "tanh")
    out = m.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS].numpy()
    np.testing.assert_allclose(out[:, :2], ref, rtol=1e-5, atol=1e-6)
    # Exploring in training mode still routes sub-env j to member j mod K.
    assert m.forward_exploration({Columns.OBS: obs})[MEMBER_INDEX_COLUMN].tolist() == [0, 1, 2]


def test_forward_train_runs_the_dvns_only_where_the_loss_uses_them():
    from rllib_depo import DEPOConfig, IPPOConfig

    obs = obs_batch(6)
    full = make_module(k=3).forward_train({Columns.OBS: obs})
    lean = make_module(k=3, train_dvn=False).forward_train({Columns.OBS: obs})
    assert DVN_VALUES not in lean and DVN_VALUES in full
    assert torch.equal(lean[MEANS], full[MEANS])  # same seed, same weights
    # DEPOConfig sets it from the settings the loss reads (use_diversity, use_dvn).
    assert DEPOConfig().model_config["train_dvn"] is False  # defaults: no diversity
    assert DEPOConfig.paper().model_config["train_dvn"] is True
    assert DEPOConfig.paper().training(use_dvn=False).model_config["train_dvn"] is False
    assert IPPOConfig().model_config["train_dvn"] is False
    # A model_config that contradicts the loss is refused before anything is built.
    bad = DEPOConfig.paper().environment("Pendulum-v1").rl_module(model_config={"train_dvn": False})
    with pytest.raises(ValueError, match="train_dvn.*use_diversity=True"):
        bad.validate()


@pytest.mark.parametrize("shared_input", [True, False])
def test_relu_ensemble_weight_gradients_match_numpy_backprop(shared_input):
    """The fused layer (baddbmm with the bias inside) and in-place ReLU give member k's
    weight and bias gradients of sum(out * G) as hand-derived backprop in numpy does."""
    from rllib_depo.torch.ensemble_mlp import EnsembleMLP

    torch.manual_seed(3)
    k_members, b = 3, 7
    net = EnsembleMLP(k_members, 4, [6, 5], 2, "relu")
    assert net.net[1].inplace
    rng = np.random.default_rng(0)
    x = rng.normal(size=(b, 4) if shared_input else (k_members, b, 4))
    g = rng.normal(size=(k_members, b, 2))
    out = net(torch.as_tensor(x, dtype=torch.float32))
    grads = torch.autograd.grad(
        (out * torch.as_tensor(g, dtype=torch.float32)).sum(), list(net.parameters())
    )
    for k in range(k_members):
        ws = [lin.weight.detach().numpy()[k].astype(np.float64) for lin in net.net[::2]]
        bs = [lin.bias.detach().numpy()[k, 0].astype(np.float64) for lin in net.net[::2]]
        h = [x if shared_input else x[k]]
        for i, (w, bias) in enumerate(zip(ws, bs)):
            z = h[-1] @ w + bias
            h.append(np.maximum(z, 0.0) if i < len(ws) - 1 else z)
        np.testing.assert_allclose(out[k].detach().numpy(), h[-1], rtol=1e-5, atol=1e-5)
        delta, expected = g[k], []
        for i in reversed(range(len(ws))):
            expected = [h[i].T @ delta, delta.sum(0, keepdims=True)] + expected
            delta = (delta @ ws[i].T) * (h[i] > 0)
        for got, want in zip(grads, expected):
            np.testing.assert_allclose(got[k].numpy(), want, rtol=1e-4, atol=1e-5)
