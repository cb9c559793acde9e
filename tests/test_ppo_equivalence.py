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
from conftest import connector_batch, small_depo_config
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing

from rllib_depo import IPPOConfig, ppo_config_like
from rllib_depo.names import KL, KL_SIGNAL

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


@pytest.mark.parametrize("kl_window", ["last", "mean"])
def test_updates_match_rllibs_ppo_learner(kl_window):
    """Whole `update` calls, three epochs of one minibatch of every row, RLlib's
    advantages in both: the weights after them match RLlib's PPO (the gradient clip
    and Adam included). The KL PPO's rule read is RLlib's (its logged ``mean_kl_loss``,
    the last minibatch's) where ``kl_window="last"``, and with it the coefficient;
    with "mean" it is the mean over the three minibatches, which differs."""
    _, depo, ppo, episodes = _learners(kl_window=kl_window)
    bp = connector_batch(ppo, episodes)
    rows = len(bp[Columns.OBS])
    pipeline = depo._learner_connector.connectors
    original = pipeline[-1]
    pipeline[-1] = _RLlibAdvantages(original, bp[Postprocessing.ADVANTAGES])
    try:
        logged_d = depo.update(episodes=copy.deepcopy(episodes), num_epochs=3, minibatch_size=rows)[
            DEFAULT_MODULE_ID
        ]
    finally:
        pipeline[-1] = original
    logged_p = ppo.update(episodes=copy.deepcopy(episodes), num_epochs=3, minibatch_size=rows)[
        DEFAULT_MODULE_ID
    ]
    dm = depo.module[DEFAULT_MODULE_ID].unwrapped()
    pm = ppo.module[DEFAULT_MODULE_ID].unwrapped()
    for d, p in _pairs(dm, pm):
        np.testing.assert_allclose(
            _as_ppo(d, p).detach().numpy(), p.detach().numpy(), rtol=1e-4, atol=1e-5
        )
    signal = float(logged_d[f"member_0/{KL_SIGNAL}"].peek())
    rllib_kl = float(logged_p["mean_kl_loss"].peek())
    mean_kl = float(logged_d[f"member_0/{KL}"].peek())
    coeff_d = float(depo.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID][0])
    coeff_p = float(ppo.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID])
    if kl_window == "last":
        assert signal == pytest.approx(rllib_kl, rel=1e-4)
        assert coeff_d == pytest.approx(coeff_p, rel=1e-6)
    else:
        assert signal == pytest.approx(mean_kl, rel=1e-6)
        assert abs(signal - rllib_kl) > 0.01 * rllib_kl
