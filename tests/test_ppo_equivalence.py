"""DEPO's code with one member and IPPO's settings (PPO's surrogate, Eq. 5; PPO's KL
penalty and adaptive rule; one gradient clip over actor and critic) against RLlib 2.61's
own PPO on the same episodes and the same weights: the learner connector's value
targets and advantages (DEPO's GAE, `depo_advantages.py`, against RLlib's
`GeneralAdvantageEstimation`), the loss and its gradients, and whole updates.

Reference: RLlib's `PPOTorchLearner` and `DefaultPPOTorchRLModule`, built by
`ppo_config_like` from the same config, with DEPO member 0's weights copied in. What
differs between the two is named and measured here rather than hidden by tolerances:
RLlib standardises advantages over every row of the batch, the bootstrap row each
episode gets (``AddOneTsToEpisodesAndTruncate``, outside the loss mask) included; DEPO
over the rows the loss uses.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import connector_batch, numpy_kl_rule, small_depo_config
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo import IPPOConfig, ppo_config_like
from rllib_depo.names import KL_SIGNAL

ENV = "Hopper-v5"
BATCH = 300


def _pairs(depo_module, ppo_module):
    """(DEPO tensor for member 0, RLlib PPO tensor) for every trainable weight."""
    a, c = depo_module.actor.net, depo_module.critic.net
    p = dict(ppo_module.named_parameters())
    out = []
    for i, (layer, net) in enumerate(
        [(0, "encoder.actor_encoder.net.mlp.0"), (2, "encoder.actor_encoder.net.mlp.2")]
        + [(4, "pi.net.mlp.0")]
    ):
        out += [(a[layer].weight, p[f"{net}.weight"]), (a[layer].bias, p[f"{net}.bias"])]
    for layer, net in [
        (0, "encoder.critic_encoder.net.mlp.0"),
        (2, "encoder.critic_encoder.net.mlp.2"),
        (4, "vf.net.mlp.0"),
    ]:
        out += [(c[layer].weight, p[f"{net}.weight"]), (c[layer].bias, p[f"{net}.bias"])]
    out.append((depo_module.log_std, p["pi.log_std"]))
    return out


def _as_ppo(depo_tensor, ppo_tensor):
    """Member 0's slice of a DEPO tensor in the layout of RLlib's tensor."""
    t = depo_tensor[0]
    if t.dim() == 2 and t.shape[0] == 1 and ppo_tensor.dim() == 1:  # a bias (1, out)
        t = t[0]
    elif t.dim() == 2:  # (in, out) against torch.nn.Linear's (out, in)
        t = t.T
    assert t.shape == ppo_tensor.shape
    return t


def _learners(**training):
    """DEPO's learner (IPPO, K = 1), RLlib's PPO learner with the same weights, and
    300 env steps sampled by the DEPO member; then member 0 moved (the same move in
    both) so the ratios are not 1 and PPO's clip binds on some rows."""
    cfg = small_depo_config(env=ENV, k=1, batch=BATCH, config_cls=IPPOConfig, **training)
    depo = cfg.build_learner(env=gym.make(ENV))
    ppo = ppo_config_like(cfg).build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": depo.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=BATCH)
    dm = depo.module[DEFAULT_MODULE_ID].unwrapped()
    pm = ppo.module[DEFAULT_MODULE_ID].unwrapped()
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for d, p in _pairs(dm, pm):
            d.add_(0.15 * torch.randn(d.shape, generator=gen))
            p.copy_(_as_ppo(d, p))
    return cfg, depo, ppo, episodes


def _ppo_loss(ppo, batch):
    module = ppo.module[DEFAULT_MODULE_ID]
    return ppo.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID,
        config=ppo.config.get_config_for_module(DEFAULT_MODULE_ID),
        batch=batch,
        fwd_out=module.forward_train(batch),
    )


def _depo_loss(depo, batch):
    module = depo.module[DEFAULT_MODULE_ID].unwrapped()
    loss = depo.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID,
        config=depo.config.get_config_for_module(DEFAULT_MODULE_ID),
        batch=batch,
        fwd_out=module.forward_train(batch),
    )
    depo._depo_iteration.clear()
    depo._depo_minibatch.clear()
    return loss


def test_value_targets_and_advantages_match_rllibs_gae():
    """Value targets: equal on every row the loss uses. Advantages: RLlib's are
    (VT - V) standardised over all rows (numpy reproduces them), DEPO's the same
    (VT - V) standardised over the loss's rows."""
    _, depo, ppo, episodes = _learners()
    bd, bp = connector_batch(depo, episodes), connector_batch(ppo, episodes)
    valid = bp[Columns.LOSS_MASK].numpy().astype(bool)
    np.testing.assert_array_equal(bd[Columns.LOSS_MASK].numpy(), valid)
    np.testing.assert_array_equal(bd[Columns.OBS].numpy(), bp[Columns.OBS].numpy())
    assert (~valid).sum() == len(episodes)  # one bootstrap row per episode
    vt_d = bd[Postprocessing.VALUE_TARGETS].double().numpy()
    vt_p = bp[Postprocessing.VALUE_TARGETS].double().numpy()
    np.testing.assert_allclose(vt_d[valid], vt_p[valid], rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        values = ppo.module[DEFAULT_MODULE_ID].compute_values(bp).double().numpy()
    raw = vt_p - values
    rllib = (raw - raw.mean()) / max(1e-4, raw.std())
    np.testing.assert_allclose(
        bp[Postprocessing.ADVANTAGES].double().numpy(), rllib, rtol=1e-4, atol=1e-5
    )
    own = (raw[valid] - raw[valid].mean()) / raw[valid].std()
    np.testing.assert_allclose(
        bd[Postprocessing.ADVANTAGES].double().numpy()[valid], own, rtol=1e-4, atol=1e-5
    )


def _same_batch(depo, ppo, episodes):
    """Both learners' batches with RLlib's advantages in both, so that what is
    compared next is the loss alone."""
    bd, bp = connector_batch(depo, episodes), connector_batch(ppo, episodes)
    bd[Postprocessing.ADVANTAGES] = bp[Postprocessing.ADVANTAGES].clone()
    return bd, bp


def test_loss_and_gradients_match_rllibs_ppo_learner():
    """On one batch (RLlib's advantages in both): the same total loss, and the same
    gradient on every weight of the actor, the log-std and the critic."""
    _, depo, ppo, episodes = _learners()
    bd, bp = _same_batch(depo, ppo, episodes)
    dm = depo.module[DEFAULT_MODULE_ID].unwrapped()
    pm = ppo.module[DEFAULT_MODULE_ID].unwrapped()
    with torch.no_grad():
        logp = (
            pm.get_train_action_dist_cls()
            .from_logits(pm.forward_train(bp)[Columns.ACTION_DIST_INPUTS])
            .logp(bp[Columns.ACTIONS])
        )
        ratio = torch.exp(logp - bp[Columns.ACTION_LOGP])[bp[Columns.LOSS_MASK]]
    clipped = ((ratio - 1).abs() > ppo.config.clip_param).float().mean()
    assert 0.05 < clipped < 0.95  # the clip binds on some rows, not all
    loss_p = _ppo_loss(ppo, bp)
    loss_d = _depo_loss(depo, bd)
    np.testing.assert_allclose(loss_d.item(), loss_p.item(), rtol=1e-5)
    pairs = _pairs(dm, pm)
    grads_d = torch.autograd.grad(loss_d, [d for d, _ in pairs])
    grads_p = torch.autograd.grad(loss_p, [p for _, p in pairs])
    for (d, p), gd, gp in zip(pairs, grads_d, grads_p):
        np.testing.assert_allclose(
            _as_ppo(gd, p).numpy(), gp.numpy(), rtol=1e-4, atol=1e-6 * gp.abs().max().item()
        )


class _RLlibAdvantages:
    """DEPO's advantage connector with its advantages replaced by RLlib's (given)."""

    def __init__(self, connector, advantages):
        self.connector, self.advantages = connector, advantages

    def __call__(self, **kwargs):
        out = self.connector(**kwargs)
        out[DEFAULT_MODULE_ID][Postprocessing.ADVANTAGES] = self.advantages.clone()
        return out


def _depo_update(depo, episodes, advantages, epochs=3):
    """DEPO's `update` on every row as one minibatch, with RLlib's ``advantages``."""
    pipeline = depo._learner_connector.connectors
    original = pipeline[-1]
    pipeline[-1] = _RLlibAdvantages(original, advantages)
    try:
        return depo.update(
            episodes=copy.deepcopy(episodes), num_epochs=epochs, minibatch_size=len(advantages)
        )[DEFAULT_MODULE_ID]
    finally:
        pipeline[-1] = original


@pytest.mark.parametrize("kl_window", ["last", "mean"])
def test_updates_match_rllibs_ppo_learner(kl_window):
    """Whole `update` calls, three epochs of one minibatch of every row, RLlib's
    advantages in both: each weight moves as in RLlib's PPO (the gradient clip and
    Adam included). The KL PPO's rule reads, against references from RLlib's PPO
    alone (its logged ``mean_kl_loss`` is the last minibatch's KL; twins updated for
    1, 2 and 3 epochs give the KL of minibatches 1, 2 and 3): "last" reads minibatch
    3's, "mean" the mean of the three. ``kl_target`` is set between the two, so the
    coefficient agrees with RLlib's under "last" and not under "mean"."""
    cfg, depo0, ppo0, episodes = _learners()
    depo_state, ppo_state = depo0.get_state(), ppo0.get_state()
    bp = connector_batch(ppo0, episodes)
    rows = len(bp[Columns.OBS])
    c0 = cfg.kl_coeff

    def ppo_run(config, epochs):
        learner = ppo_config_like(config).build_learner(env=gym.make(ENV))
        learner.set_state(ppo_state)
        logged = learner.update(
            episodes=copy.deepcopy(episodes), num_epochs=epochs, minibatch_size=rows
        )[DEFAULT_MODULE_ID]
        return learner, float(logged["mean_kl_loss"].peek())

    kls = [ppo_run(cfg, epochs)[1] for epochs in (1, 2, 3)]
    last, mean = kls[2], float(np.mean(kls))
    assert abs(last - mean) > 0.01 * last  # the two windows read different KLs
    target = (last + mean) / 4  # 2 * target lies between them
    assert numpy_kl_rule(c0, last, target) != numpy_kl_rule(c0, mean, target)
    cfg = small_depo_config(
        env=ENV, k=1, batch=BATCH, config_cls=IPPOConfig, kl_window=kl_window, kl_target=target
    )
    ppo, rllib_kl = ppo_run(cfg, 3)
    assert rllib_kl == pytest.approx(last, rel=1e-6)
    depo = cfg.build_learner(env=gym.make(ENV))
    depo.set_state(depo_state)
    logged = _depo_update(depo, episodes, bp[Postprocessing.ADVANTAGES])
    dm = depo.module[DEFAULT_MODULE_ID].unwrapped()
    pm = ppo.module[DEFAULT_MODULE_ID].unwrapped()
    start = depo0.module[DEFAULT_MODULE_ID].unwrapped()
    for (d, p), (d0, _) in zip(_pairs(dm, pm), _pairs(start, pm)):
        moved_d = (_as_ppo(d, p) - _as_ppo(d0, p)).detach().numpy()
        moved_p = (p - _as_ppo(d0, p)).detach().numpy()
        assert np.abs(moved_p).max() > 0  # every weight moved
        np.testing.assert_allclose(moved_d, moved_p, rtol=1e-3, atol=1e-3 * np.abs(moved_p).max())
    signal = float(logged[f"member_0/{KL_SIGNAL}"].peek())
    coeff_d = float(depo.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID][0])
    coeff_p = float(ppo.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID])
    assert coeff_p == pytest.approx(numpy_kl_rule(c0, last, target), rel=1e-6)
    expected = last if kl_window == "last" else mean
    assert signal == pytest.approx(expected, rel=1e-4)
    assert coeff_d == pytest.approx(numpy_kl_rule(c0, expected, target), rel=1e-6)
    assert (coeff_d == pytest.approx(coeff_p, rel=1e-6)) == (kl_window == "last")


@pytest.mark.parametrize("setting", [{"use_two_side_clip": True}, {"grad_clip_scope": "network"}])
def test_the_comparison_sees_another_surrogate_or_clip_scope(setting):
    """The comparisons above can fail: with DEPO's two-side clip (Eq. 18) the
    gradients differ from RLlib's PPO, and with separate actor / critic clips the
    updated weights do."""
    _, depo, ppo, episodes = _learners(**setting)
    bd, bp = _same_batch(depo, ppo, episodes)
    dm = depo.module[DEFAULT_MODULE_ID].unwrapped()
    pm = ppo.module[DEFAULT_MODULE_ID].unwrapped()
    pairs = _pairs(dm, pm)
    if "use_two_side_clip" in setting:
        grads_d = torch.autograd.grad(_depo_loss(depo, bd), [d for d, _ in pairs])
        grads_p = torch.autograd.grad(_ppo_loss(ppo, bp), [p for _, p in pairs])
        gap = max(
            float((_as_ppo(gd, p) - gp).abs().max() / gp.abs().max())
            for (_, p), gd, gp in zip(pairs, grads_d, grads_p)
        )
    else:
        rows = len(bp[Columns.OBS])
        before = [p.detach().clone() for _, p in pairs]
        _depo_update(depo, episodes, bp[Postprocessing.ADVANTAGES])
        ppo.update(episodes=copy.deepcopy(episodes), num_epochs=3, minibatch_size=rows)
        # How far apart the two moves are, per weight, against RLlib's move.
        with torch.no_grad():
            gap = max(
                float((_as_ppo(d, p) - p).abs().max() / (p - b).abs().max())
                for (d, p), b in zip(_pairs(dm, pm), before)
            )
    assert gap > 1e-2  # ten times the tolerance of the comparisons above
