"""Tests of the pure tensor math in ``rllib_depo/objectives.py``.

Every numeric check compares against an independent reference written here from
the paper's equations (plain numpy loops, no vectorisation tricks shared with the
implementation), against ``torch.distributions`` / RLlib's own GAE, or against a
property the math guarantees. All inputs come from fixed seeds.
"""

import math

import numpy as np
import pytest
import torch

from rllib_depo import objectives as obj

F64 = torch.float64


def _rng(seed):
    return np.random.default_rng(seed)


def _t(x, dtype=F64):
    # A copy: the numpy references must never share memory with tensors that
    # an in-place function (polyak_update) writes to.
    return torch.tensor(np.array(x), dtype=dtype)


# --------------------------------------------------------------------------- #
# numpy references, written from the equations with plain loops
# --------------------------------------------------------------------------- #


def ref_two_side_clip(ratio, adv, eps):
    """Eq. 18 elementwise: clip(rho, 0, 1 + eps) * A."""
    out = np.empty_like(ratio)
    for i in np.ndindex(ratio.shape):
        rho = ratio[i]
        clipped = min(max(rho, 0.0), 1.0 + eps)
        out[i] = clipped * adv[i]
    return out


def ref_ppo_clip(ratio, adv, eps):
    """Eq. 5 elementwise: min(rho A, clip(rho, 1 - eps, 1 + eps) A)."""
    out = np.empty_like(ratio)
    for i in np.ndindex(ratio.shape):
        rho, a = ratio[i], adv[i]
        clipped = min(max(rho, 1.0 - eps), 1.0 + eps)
        out[i] = min(rho * a, clipped * a)
    return out


def ref_diversity_reward(means, targets):
    """r[k, b] = (1/K) sum_i ||means[k, b] - targets[i, b]||^2, triple loop."""
    K, B, A = means.shape
    out = np.zeros((K, B))
    for k in range(K):
        for b in range(B):
            total = 0.0
            for i in range(K):
                sq = 0.0
                for a in range(A):
                    diff = means[k, b, a] - targets[i, b, a]
                    sq += diff * diff
                total += sq
            out[k, b] = total / K
    return out


def _dot(x, y):
    return float(sum(float(a) * float(b) for a, b in zip(x, y)))


def _norm(x):
    return math.sqrt(_dot(x, x))


def ref_fuse_row(g_t, g_d):
    """Eq. 20 on one flat vector pair; task gradient where d is undefined."""
    n_t, n_d = _norm(g_t), _norm(g_d)
    if n_t == 0.0 or n_d == 0.0:
        return np.array(g_t, dtype=np.float64)
    b = [a / n_t + c / n_d for a, c in zip(g_t, g_d)]
    n_b = _norm(b)
    if n_b == 0.0:
        return np.array(g_t, dtype=np.float64)
    d = [v / n_b for v in b]
    p_t = _dot(g_t, d)
    p_d = _dot(g_d, d)
    mag = (p_t + min(p_d, p_t)) / 2.0
    return np.array([mag * v for v in d])


def ref_fuse(g_t, g_d):
    g_t = np.asarray(g_t, dtype=np.float64)
    g_d = np.asarray(g_d, dtype=np.float64)
    out = np.empty_like(g_t)
    for idx in np.ndindex(g_t.shape[:-1]):
        out[idx] = ref_fuse_row(list(g_t[idx]), list(g_d[idx]))
    return out


def ref_bisector(g_t, g_d):
    """Unit bisector d of Eq. 20 per row (random, non-degenerate inputs)."""
    out = np.empty_like(g_t)
    for idx in np.ndindex(g_t.shape[:-1]):
        zt = g_t[idx] / _norm(g_t[idx])
        zd = g_d[idx] / _norm(g_d[idx])
        b = zt + zd
        out[idx] = b / _norm(b)
    return out


def ref_reverse_scan(x, c):
    """y[t] = x[t] + c[t] * y[t + 1], y[T] = 0, backward loop (broadcast c)."""
    x = np.asarray(x, dtype=np.float64)
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), x.shape)
    y = np.zeros_like(x)
    nxt = np.zeros_like(x[0])
    for t in range(x.shape[0] - 1, -1, -1):
        nxt = x[t] + c[t] * nxt
        y[t] = nxt
    return y


def ref_gae_chunks(chunks, gamma, lam):
    """GAE from its definition, chunk by chunk.

    ``chunks`` is a list of (rewards[n], values[n + 1], terminated) where the last
    value is the bootstrap row v(s_n). Returns advantages of the n real rows:
    A_t = sum_{l >= 0} (gamma lam)^l delta_{t+l} inside the chunk, with
    delta_t = r_t + gamma v(s_{t+1}) - v(s_t) and v(s_n) := 0 when terminated.
    """
    out = []
    for rewards, values, terminated in chunks:
        n = len(rewards)
        deltas = []
        for t in range(n):
            if t == n - 1 and terminated:
                v_next = 0.0
            else:
                v_next = values[t + 1]
            deltas.append(rewards[t] + gamma * v_next - values[t])
        adv = []
        for t in range(n):
            total = 0.0
            for l in range(n - t):
                total += (gamma * lam) ** l * deltas[t + l]
            adv.append(total)
        out.append(np.array(adv))
    return out


# --------------------------------------------------------------------------- #
# Two-side clip (Eq. 18) and PPO clip (Eq. 5)
# --------------------------------------------------------------------------- #

_SPECIAL_RATIOS = [0.0, 1e-6, 0.05, 0.5, 0.79, 0.8, 0.81, 1.0, 1.19, 1.2, 1.21, 2.0, 10.0, 1e3]


def _clip_inputs(seed):
    rng = _rng(seed)
    ratio = np.exp(1.5 * rng.standard_normal(400))  # far below and far above the range
    ratio = np.concatenate([ratio, np.array(_SPECIAL_RATIOS * 2)])
    adv = 3.0 * rng.standard_normal(ratio.shape)
    n_special = len(_SPECIAL_RATIOS)
    adv[-2 * n_special : -n_special] = np.abs(adv[-2 * n_special : -n_special]) + 0.1
    adv[-n_special:] = -np.abs(adv[-n_special:]) - 0.1
    return ratio, adv


@pytest.mark.parametrize("eps", [0.2, 0.05, 0.5])
def test_two_side_clip_matches_numpy(eps):
    ratio, adv = _clip_inputs(1)
    assert (ratio < 1 - eps).any() and (ratio > 1 + eps).any() and (adv < 0).any()
    got = obj.two_side_clip(_t(ratio), _t(adv), eps).numpy()
    np.testing.assert_allclose(got, ref_two_side_clip(ratio, adv, eps), rtol=1e-12, atol=1e-12)
    # Batched (2-D) input gives the same numbers elementwise.
    got2 = obj.two_side_clip(_t(ratio[:400].reshape(20, 20)), _t(adv[:400].reshape(20, 20)), eps)
    np.testing.assert_allclose(got2.numpy().ravel(), got[:400], rtol=0, atol=0)


@pytest.mark.parametrize("eps", [0.2, 0.05, 0.5])
def test_ppo_clip_matches_numpy(eps):
    ratio, adv = _clip_inputs(2)
    got = obj.ppo_clip(_t(ratio), _t(adv), eps).numpy()
    np.testing.assert_allclose(got, ref_ppo_clip(ratio, adv, eps), rtol=1e-12, atol=1e-12)


def test_two_side_clip_is_bounded_below_for_negative_advantages_ppo_is_not():
    eps = 0.2
    ratio = _t([2.0, 10.0, 1e3])
    adv = _t([-1.0, -1.0, -1.0])
    tsc = obj.two_side_clip(ratio, adv, eps)
    ppo = obj.ppo_clip(ratio, adv, eps)
    np.testing.assert_allclose(tsc.numpy(), [-(1 + eps)] * 3, rtol=1e-12)
    np.testing.assert_allclose(ppo.numpy(), [-2.0, -10.0, -1e3], rtol=1e-12)


def test_clip_gradients_wrt_ratio():
    eps = 0.2
    rng = _rng(3)
    # Stay away from the kinks at 1 +- eps so the derivative is unambiguous.
    lo = rng.uniform(0.05, 0.7, 50)
    mid = rng.uniform(0.9, 1.1, 50)
    hi = rng.uniform(1.3, 50.0, 50)
    ratio_np = np.concatenate([lo, mid, hi] * 2)
    adv_np = np.concatenate(
        [np.abs(rng.standard_normal(150)) + 0.1, -np.abs(rng.standard_normal(150)) - 0.1]
    )

    def grads(fn):
        r = _t(ratio_np).requires_grad_(True)
        fn(r, _t(adv_np), eps).sum().backward()
        return r.grad.numpy()

    g_tsc, g_ppo = grads(obj.two_side_clip), grads(obj.ppo_clip)

    # Analytic derivatives, from the definitions.
    exp_tsc = np.where(ratio_np < 1 + eps, adv_np, 0.0)
    exp_ppo = np.empty_like(ratio_np)
    for i, (rho, a) in enumerate(zip(ratio_np, adv_np)):
        clipped = min(max(rho, 1 - eps), 1 + eps)
        inside = 1 - eps < rho < 1 + eps
        exp_ppo[i] = a if (rho * a < clipped * a or inside) else 0.0
    np.testing.assert_allclose(g_tsc, exp_tsc, rtol=1e-12, atol=0)
    np.testing.assert_allclose(g_ppo, exp_ppo, rtol=1e-12, atol=0)

    neg_hi = (adv_np < 0) & (ratio_np > 1 + eps)
    assert neg_hi.sum() == 50
    # The point of TSC: no gradient above 1+eps for negative advantages...
    assert np.all(g_tsc[neg_hi] == 0.0)
    # ...while PPO keeps pushing (gradient = A != 0).
    assert np.all(g_ppo[neg_hi] != 0.0)
    np.testing.assert_allclose(g_ppo[neg_hi], adv_np[neg_hi], rtol=1e-12)


# --------------------------------------------------------------------------- #
# Diversity reward (Eq. 19 against delayed targets)
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("K,B,A", [(1, 4, 3), (2, 5, 1), (5, 7, 6), (3, 1, 17)])
def test_diversity_reward_matches_numpy(K, B, A):
    rng = _rng(10 + K * 100 + B * 10 + A)
    means = rng.uniform(-1, 1, (K, B, A))
    targets = rng.uniform(-1, 1, (K, B, A))
    got = obj.diversity_reward(_t(means), _t(targets))
    assert got.shape == (K, B)
    np.testing.assert_allclose(
        got.numpy(), ref_diversity_reward(means, targets), rtol=1e-10, atol=1e-12
    )
    # float32 input works and agrees at float32 precision.
    got32 = obj.diversity_reward(_t(means, torch.float32), _t(targets, torch.float32))
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(
        got32.numpy(), ref_diversity_reward(means, targets), rtol=1e-5, atol=1e-6
    )


def test_diversity_reward_hand_example():
    # Two members on one state, 1-D actions at 0 and 1, targets = current means:
    # r_0 = (0^2 + 1^2) / 2 = 0.5, r_1 = (1^2 + 0^2) / 2 = 0.5.
    means = _t([[[0.0]], [[1.0]]])
    np.testing.assert_allclose(obj.diversity_reward(means, means.clone()).numpy(), [[0.5], [0.5]])
    # Targets shifted by 2 for member 1 only: r_0 = (0 + 9)/2, r_1 = (1 + 4)/2.
    targets = _t([[[0.0]], [[3.0]]])
    np.testing.assert_allclose(obj.diversity_reward(means, targets).numpy(), [[4.5], [2.5]])


def test_diversity_reward_single_member_self_target_is_zero():
    rng = _rng(11)
    means = _t(rng.uniform(-1, 1, (1, 9, 4)))
    got = obj.diversity_reward(means, means.clone())
    assert got.shape == (1, 9)
    assert torch.all(got.abs() < 1e-12)
    means32 = means.float()
    assert torch.all(obj.diversity_reward(means32, means32.clone()).abs() < 1e-12)


def test_diversity_reward_gradient_matches_analytic_and_is_finite_at_zero_distance():
    rng = _rng(12)
    K, B, A = 3, 6, 4
    means_np = rng.uniform(-1, 1, (K, B, A))
    targets_np = means_np.copy()
    targets_np[1] += 0.3  # member 0 and 2 have zero distance to their own target
    means = _t(means_np).requires_grad_(True)
    obj.diversity_reward(means, _t(targets_np)).sum().backward()
    # d/dmu_k of (1/K) sum_i ||mu_k - t_i||^2 = (2/K) sum_i (mu_k - t_i)
    expected = np.zeros_like(means_np)
    for k in range(K):
        for i in range(K):
            expected[k] += 2.0 / K * (means_np[k] - targets_np[i])
    assert torch.isfinite(means.grad).all()
    np.testing.assert_allclose(means.grad.numpy(), expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "shape_m,shape_t",
    [
        ((2, 3, 4), (2, 3, 5)),
        ((2, 3, 4), (3, 3, 4)),
        ((3, 4), (3, 4)),
        ((1, 2, 3, 4), (1, 2, 3, 4)),
    ],
)
def test_diversity_reward_shape_error(shape_m, shape_t):
    with pytest.raises(ValueError):
        obj.diversity_reward(torch.zeros(shape_m), torch.zeros(shape_t))


# --------------------------------------------------------------------------- #
# Gradient fusion (Eq. 20)
# --------------------------------------------------------------------------- #


def _fusion_inputs(shape, seed):
    rng = _rng(seed)
    g_t = rng.standard_normal(shape)
    g_d = rng.standard_normal(shape) * rng.uniform(0.01, 10.0, shape[:-1] + (1,))
    return g_t, g_d


@pytest.mark.parametrize("shape", [(5, 11), (2, 3, 7), (1, 1), (4, 2), (300,)])
def test_fuse_gradients_matches_numpy(shape):
    g_t, g_d = _fusion_inputs(shape, 20 + len(shape) * 7 + shape[-1])
    got = obj.fuse_gradients(_t(g_t), _t(g_d))
    assert got.shape == g_t.shape
    np.testing.assert_allclose(got.numpy(), ref_fuse(g_t, g_d), rtol=1e-9, atol=1e-12)
    got32 = obj.fuse_gradients(_t(g_t, torch.float32), _t(g_d, torch.float32))
    np.testing.assert_allclose(got32.numpy(), ref_fuse(g_t, g_d), rtol=1e-4, atol=1e-5)


def test_fuse_gradients_hand_example():
    # g_t = e1, g_d = e2: d = (1, 1)/sqrt2, both projections 1/sqrt2, g = (1/2, 1/2).
    got = obj.fuse_gradients(_t([1.0, 0.0]), _t([0.0, 1.0]))
    np.testing.assert_allclose(got.numpy(), [0.5, 0.5], rtol=1e-12)
    # g_d = 3 e2 is longer but min() caps it at g_t's projection: still (1/2, 1/2).
    got = obj.fuse_gradients(_t([1.0, 0.0]), _t([0.0, 3.0]))
    np.testing.assert_allclose(got.numpy(), [0.5, 0.5], rtol=1e-12)
    # g_d = 0.2 e2: d = (1, 1)/sqrt2, p_t = 1/sqrt2, p_d = 0.2/sqrt2,
    # g = (1.2/sqrt2)/2 * (1, 1)/sqrt2 = (0.3, 0.3).
    got = obj.fuse_gradients(_t([1.0, 0.0]), _t([0.0, 0.2]))
    np.testing.assert_allclose(got.numpy(), [0.3, 0.3], rtol=1e-12)


def test_fuse_gradients_nonnegative_with_both_and_norm_bounds():
    rng = _rng(21)
    P = 13
    g_t = rng.standard_normal((400, P))
    g_d = rng.standard_normal((400, P)) * rng.uniform(0.01, 10.0, (400, 1))
    # Nearly opposite and nearly aligned pairs too.
    g_d[:50] = -g_t[:50] + 1e-3 * rng.standard_normal((50, P))
    g_d[50:100] = g_t[50:100] + 1e-3 * rng.standard_normal((50, P))
    g_d[100:150] = -g_t[100:150] * rng.uniform(0.1, 10, (50, 1)) + 0.5 * rng.standard_normal(
        (50, P)
    )
    fused = obj.fuse_gradients(_t(g_t), _t(g_d)).numpy()
    assert np.isfinite(fused).all()
    d = ref_bisector(g_t, g_d)
    for r in range(g_t.shape[0]):
        n_t, n_d = _norm(g_t[r]), _norm(g_d[r])
        tol = 1e-9 * (1.0 + n_t * n_d + n_t * n_t)
        assert _dot(fused[r], g_t[r]) >= -tol
        assert _dot(fused[r], g_d[r]) >= -tol
        p_t = _dot(g_t[r], d[r])
        assert _norm(fused[r]) <= p_t + 1e-9 * (1 + n_t)
        assert p_t <= n_t + 1e-9 * (1 + n_t)
        # Fused is parallel to d.
        np.testing.assert_allclose(fused[r], _norm(fused[r]) * d[r], rtol=1e-7, atol=1e-9)


def test_fuse_gradients_identical_and_parallel_inputs():
    rng = _rng(22)
    g_t = rng.standard_normal((6, 9))
    got = obj.fuse_gradients(_t(g_t), _t(g_t.copy()))
    np.testing.assert_allclose(got.numpy(), g_t, rtol=1e-12, atol=1e-14)
    # g_d = c g_t, c > 0: g = (1 + min(c, 1)) / 2 * g_t.
    c = np.array([0.1, 0.5, 1.0, 2.0, 10.0, 1e-3])[:, None]
    got = obj.fuse_gradients(_t(g_t), _t(c * g_t))
    np.testing.assert_allclose(
        got.numpy(), (1 + np.minimum(c, 1.0)) / 2 * g_t, rtol=1e-12, atol=1e-14
    )


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_fuse_gradients_degenerate_cases_return_task_gradient(dtype):
    rng = _rng(23)
    P = 8
    g_t = rng.standard_normal((6, P))
    g_d = rng.standard_normal((6, P))
    g_d[0] = 0.0  # no diversity gradient
    g_t[1] = 0.0  # no task gradient
    g_t[2] = 0.0  # both zero
    g_d[2] = 0.0
    g_d[3] = -g_t[3]  # exactly opposite
    g_d[4] = -3.0 * g_t[4]  # opposite, different length
    # row 5 stays a regular pair
    tt, td = _t(g_t, dtype), _t(g_d, dtype)
    if dtype == torch.float32:
        td[3] = -tt[3]
    got = obj.fuse_gradients(tt, td)
    assert torch.isfinite(got).all()
    for r in range(5):
        assert torch.equal(got[r], tt[r]), r
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    np.testing.assert_allclose(
        got[5].numpy(), ref_fuse_row(list(g_t[5]), list(g_d[5])), rtol=tol, atol=tol
    )


def test_fuse_gradients_degenerate_single_vectors():
    g = _t([0.3, -1.2, 2.0])
    z = torch.zeros(3, dtype=F64)
    for g_t, g_d in [(g, z), (z, g), (z, z), (g, -g)]:
        got = obj.fuse_gradients(g_t, g_d)
        assert torch.isfinite(got).all()
        assert torch.equal(got, g_t)


def test_fuse_gradients_rows_are_independent():
    g_t, g_d = _fusion_inputs((2, 3, 10), 24)
    base = obj.fuse_gradients(_t(g_t), _t(g_d))
    rng = _rng(25)
    for change in ("task", "div", "zero", "opposite"):
        g_t2, g_d2 = g_t.copy(), g_d.copy()
        if change == "task":
            g_t2[1, 2] = 100 * rng.standard_normal(10)
        elif change == "div":
            g_d2[1, 2] = 1e-6 * rng.standard_normal(10)
        elif change == "zero":
            g_d2[1, 2] = 0.0
        else:
            g_d2[1, 2] = -g_t2[1, 2]
        got = obj.fuse_gradients(_t(g_t2), _t(g_d2))
        mask = np.ones((2, 3), dtype=bool)
        mask[1, 2] = False
        assert torch.equal(got[torch.as_tensor(mask)], base[torch.as_tensor(mask)]), change
        np.testing.assert_allclose(
            got[1, 2].numpy(),
            ref_fuse_row(list(g_t2[1, 2]), list(g_d2[1, 2])),
            rtol=1e-9,
            atol=1e-12,
        )


def test_fuse_gradients_shape_mismatch_raises():
    with pytest.raises(ValueError):
        obj.fuse_gradients(torch.zeros(3, 4), torch.zeros(3, 5))
    with pytest.raises(ValueError):
        obj.fuse_gradients(torch.zeros(2, 3, 4), torch.zeros(3, 4))


# --------------------------------------------------------------------------- #
# cosine similarity
# --------------------------------------------------------------------------- #


def test_cosine_similarity_matches_numpy():
    rng = _rng(30)
    a = rng.standard_normal((2, 5, 9))
    b = rng.standard_normal((2, 5, 9)) * 7.0
    got = obj.cosine_similarity(_t(a), _t(b))
    assert got.shape == (2, 5)
    expected = np.empty((2, 5))
    for idx in np.ndindex(2, 5):
        expected[idx] = _dot(a[idx], b[idx]) / (_norm(a[idx]) * _norm(b[idx]))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-10, atol=1e-12)
    assert torch.all(got.abs() <= 1.0 + 1e-12)


def test_cosine_similarity_special_cases():
    rng = _rng(31)
    a = _t(rng.standard_normal(6))
    np.testing.assert_allclose(obj.cosine_similarity(a, a).item(), 1.0, rtol=1e-12)
    np.testing.assert_allclose(obj.cosine_similarity(a, -2.5 * a).item(), -1.0, rtol=1e-12)
    np.testing.assert_allclose(
        obj.cosine_similarity(_t([1.0, 0.0]), _t([0.0, 5.0])).item(), 0.0, atol=1e-15
    )
    z = torch.zeros(6, dtype=F64)
    for x, y in [(a, z), (z, a), (z, z)]:
        got = obj.cosine_similarity(x, y)
        assert torch.isfinite(got) and got.item() == 0.0


# --------------------------------------------------------------------------- #
# Polyak update (Eq. 21)
# --------------------------------------------------------------------------- #


def _param_sets(seed):
    rng = _rng(seed)
    shapes = [(3, 4), (5,), (2, 2, 2), ()]
    targets = [rng.standard_normal(s) for s in shapes]
    params = [rng.standard_normal(s) for s in shapes]
    return targets, params


@pytest.mark.parametrize("tau", [0.005, 0.3, 0.999, 1.0])
def test_polyak_update_matches_numpy(tau):
    tgt_np, src_np = _param_sets(40)
    targets = [_t(x) for x in tgt_np]
    params = [_t(x) for x in src_np]
    ids = [id(x) for x in targets]
    ret = obj.polyak_update(targets, params, tau)
    assert ret is None
    assert [id(x) for x in targets] == ids  # same tensor objects, updated in place
    for t_, tn, sn, p in zip(targets, tgt_np, src_np, params):
        expected = np.empty_like(tn)
        for i in np.ndindex(tn.shape):
            expected[i] = (1.0 - tau) * tn[i] + tau * sn[i]
        np.testing.assert_allclose(t_.numpy(), expected, rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(p.numpy(), sn)  # sources untouched


def test_polyak_update_tau_one_copies_and_works_on_module_parameters():
    torch.manual_seed(41)
    src = torch.nn.Linear(4, 3)
    tgt = torch.nn.Linear(4, 3)
    obj.polyak_update(tgt.parameters(), src.parameters(), 1.0)
    for a, b in zip(tgt.parameters(), src.parameters()):
        assert torch.equal(a, b)
        assert a.data_ptr() != b.data_ptr()
    # The update itself must not be recorded by autograd.
    for p in tgt.parameters():
        assert p.grad_fn is None and p.requires_grad


def test_polyak_update_repeated_converges_geometrically():
    target = [torch.zeros(3, dtype=F64)]
    source = [torch.ones(3, dtype=F64)]
    tau = 0.1
    for _ in range(10):
        obj.polyak_update(target, source, tau)
    np.testing.assert_allclose(target[0].numpy(), 1.0 - (1.0 - tau) ** 10, rtol=1e-12)


@pytest.mark.parametrize("tau", [0.0, -0.1, 1.0001, 2.0, float("nan")])
def test_polyak_update_rejects_tau_outside_unit_interval(tau):
    tgt_np, src_np = _param_sets(42)
    targets = [_t(x) for x in tgt_np]
    with pytest.raises(ValueError):
        obj.polyak_update(targets, [_t(x) for x in src_np], tau)
    for t_, tn in zip(targets, tgt_np):
        np.testing.assert_array_equal(t_.numpy(), tn)


def test_polyak_update_rejects_length_mismatch():
    with pytest.raises(ValueError):
        obj.polyak_update([torch.zeros(2)], [torch.zeros(2), torch.zeros(2)], 0.5)


# --------------------------------------------------------------------------- #
# Ensemble average (Eq. 6)
# --------------------------------------------------------------------------- #


def test_ensemble_average_is_mean_over_members():
    rng = _rng(50)
    K, B, A = 5, 4, 3
    actions = rng.uniform(-1, 1, (K, B, A))
    expected = np.zeros((B, A))
    for k in range(K):
        expected += actions[k]
    expected /= K
    got = obj.ensemble_average(_t(actions))
    assert got.shape == (B, A)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-15)
    # Other dim.
    got1 = obj.ensemble_average(_t(actions), dim=1)
    expected1 = np.zeros((K, A))
    for b in range(B):
        expected1 += actions[:, b]
    np.testing.assert_allclose(got1.numpy(), expected1 / B, rtol=1e-12, atol=1e-15)
    # K = 1 is the identity.
    np.testing.assert_array_equal(obj.ensemble_average(_t(actions[:1])).numpy(), actions[0])


# --------------------------------------------------------------------------- #
# Diagonal Gaussian helpers vs torch.distributions.Normal
# --------------------------------------------------------------------------- #

# objectives.py builds log(2 pi) from a float32 tensor, so float64 results carry
# an absolute error of ~1e-8 per action dim; the float64 tolerance allows that.
_GAUSS_TOL = {torch.float32: dict(rtol=1e-5, atol=1e-5), F64: dict(rtol=1e-9, atol=1e-6)}


def _gauss_inputs(dtype, seed):
    g = torch.Generator().manual_seed(seed)
    shape = (3, 7, 4)
    mean = torch.randn(shape, generator=g, dtype=F64)
    log_std = 0.7 * torch.randn(shape, generator=g, dtype=F64)
    actions = mean + torch.randn(shape, generator=g, dtype=F64) * 2.0
    return actions.to(dtype), mean.to(dtype), log_std.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_gaussian_log_prob_matches_torch_normal(dtype):
    actions, mean, log_std = _gauss_inputs(dtype, 60)
    got = obj.gaussian_log_prob(actions, mean, log_std)
    assert got.shape == (3, 7) and got.dtype == dtype
    ref = (
        torch.distributions.Normal(mean.double(), log_std.double().exp())
        .log_prob(actions.double())
        .sum(-1)
    )
    np.testing.assert_allclose(got.double().numpy(), ref.numpy(), **_GAUSS_TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_gaussian_kl_matches_torch_normal(dtype):
    _, mean_p, log_std_p = _gauss_inputs(dtype, 61)
    _, mean_q, log_std_q = _gauss_inputs(dtype, 62)
    got = obj.gaussian_kl(mean_p, log_std_p, mean_q, log_std_q)
    assert got.shape == (3, 7)
    p = torch.distributions.Normal(mean_p.double(), log_std_p.double().exp())
    q = torch.distributions.Normal(mean_q.double(), log_std_q.double().exp())
    ref = torch.distributions.kl_divergence(p, q).sum(-1)
    np.testing.assert_allclose(
        got.double().numpy(),
        ref.numpy(),
        rtol=1e-5 if dtype == torch.float32 else 1e-10,
        atol=1e-5 if dtype == torch.float32 else 1e-10,
    )
    assert torch.all(got >= -1e-6)
    # KL(p || p) = 0.
    self_kl = obj.gaussian_kl(mean_p, log_std_p, mean_p, log_std_p)
    assert torch.all(self_kl.abs() < 1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_gaussian_entropy_matches_torch_normal(dtype):
    _, mean, log_std = _gauss_inputs(dtype, 63)
    got = obj.gaussian_entropy(log_std)
    assert got.shape == (3, 7)
    ref = torch.distributions.Normal(mean.double(), log_std.double().exp()).entropy().sum(-1)
    np.testing.assert_allclose(got.double().numpy(), ref.numpy(), **_GAUSS_TOL[dtype])


def test_gaussian_log_prob_gradients_match_torch_normal():
    actions, mean, log_std = _gauss_inputs(F64, 64)
    m1, s1 = mean.clone().requires_grad_(True), log_std.clone().requires_grad_(True)
    obj.gaussian_log_prob(actions, m1, s1).sum().backward()
    m2, s2 = mean.clone().requires_grad_(True), log_std.clone().requires_grad_(True)
    torch.distributions.Normal(m2, s2.exp()).log_prob(actions).sum().backward()
    np.testing.assert_allclose(m1.grad.numpy(), m2.grad.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(s1.grad.numpy(), s2.grad.numpy(), rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- #
# Reverse discounted scan
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("T", [1, 2, 3, 4, 5, 7, 8, 9, 64, 1000])
def test_reverse_discounted_scan_matches_backward_loop(T):
    rng = _rng(70 + T)
    x = rng.standard_normal(T)
    c = rng.uniform(0.0, 1.0, T)
    c[rng.random(T) < 0.1] = 0.0  # episode boundaries
    c[rng.random(T) < 0.1] = 1.0
    xt, ct = _t(x), _t(c)
    got = obj.reverse_discounted_scan(xt, ct)
    assert got.shape == (T,)
    np.testing.assert_allclose(got.numpy(), ref_reverse_scan(x, c), rtol=1e-10, atol=1e-10)
    # Inputs are not modified.
    np.testing.assert_array_equal(xt.numpy(), x)
    np.testing.assert_array_equal(ct.numpy(), c)


@pytest.mark.parametrize("T", [1, 2, 3, 7, 64, 1000])
def test_reverse_discounted_scan_2d_with_broadcast_coefficients(T):
    rng = _rng(80 + T)
    K = 4
    x = rng.standard_normal((T, K))
    c = rng.uniform(0.0, 1.0, (T, 1))
    c[rng.random(T) < 0.1] = 0.0
    got = obj.reverse_discounted_scan(_t(x), _t(c))
    assert got.shape == (T, K)
    np.testing.assert_allclose(got.numpy(), ref_reverse_scan(x, c), rtol=1e-10, atol=1e-10)
    # Each column equals the 1-D scan of that column.
    for k in range(K):
        col = obj.reverse_discounted_scan(_t(x[:, k]), _t(c[:, 0]))
        np.testing.assert_allclose(got[:, k].numpy(), col.numpy(), rtol=1e-12, atol=1e-12)


def test_reverse_discounted_scan_constant_discount_closed_form():
    # x = 1, c = g: y[t] = (1 - g^(T - t)) / (1 - g).
    T, g = 37, 0.9
    got = obj.reverse_discounted_scan(torch.ones(T, dtype=F64), torch.full((T,), g, dtype=F64))
    expected = [(1 - g ** (T - t)) / (1 - g) for t in range(T)]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


# --------------------------------------------------------------------------- #
# GAE over concatenated chunks (RLlib's row convention)
# --------------------------------------------------------------------------- #

# (real length, ends with "terminated" or "truncated")
_CHUNKS = [
    (5, "truncated"),
    (1, "terminated"),
    (8, "terminated"),
    (3, "truncated"),
    (1, "truncated"),
    (12, "terminated"),
    (6, "truncated"),
]


def _build_batch(seed, K=None, chunks=_CHUNKS):
    """Concatenated chunks, each followed by a bootstrap row (flags False there)."""
    rng = _rng(seed)
    tail = () if K is None else (K,)
    rewards, values, term, trunc, real = [], [], [], [], []
    per_chunk = []
    for n, kind in chunks:
        r = rng.standard_normal((n + 1,) + tail)
        v = (
            rng.standard_normal((n + 1,) + tail) * 3.0
        )  # bootstrap value nonzero even when terminated
        te = np.zeros(n + 1, dtype=bool)
        tr = np.zeros(n + 1, dtype=bool)
        if kind == "terminated":
            te[n - 1] = True
        else:
            tr[n - 1] = True
        rewards.append(r)
        values.append(v)
        term.append(te)
        trunc.append(tr)
        real.append(np.r_[np.ones(n, dtype=bool), False])
        per_chunk.append((r[:n], v, kind == "terminated"))
    return (
        np.concatenate(rewards),
        np.concatenate(values),
        np.concatenate(term),
        np.concatenate(trunc),
        np.concatenate(real),
        per_chunk,
    )


def _ref_gae_batch(per_chunk, gamma, lam, K=None):
    if K is None:
        return np.concatenate(ref_gae_chunks(per_chunk, gamma, lam))
    cols = []
    for k in range(K):
        cols.append(
            np.concatenate(
                ref_gae_chunks([(r[:, k], v[:, k], te) for r, v, te in per_chunk], gamma, lam)
            )
        )
    return np.stack(cols, axis=1)


_GAMMA_LAMBDA = [(0.99, 0.95), (0.9, 1.0), (0.5, 0.0), (1.0, 1.0), (0.0, 0.7)]


@pytest.mark.parametrize("gamma,lam", _GAMMA_LAMBDA)
def test_gae_matches_reference_1d(gamma, lam):
    rewards, values, term, trunc, real, per_chunk = _build_batch(90)
    adv = obj.gae(
        _t(rewards), _t(values), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam
    )
    assert adv.shape == rewards.shape
    expected = _ref_gae_batch(per_chunk, gamma, lam)
    np.testing.assert_allclose(adv.numpy()[real], expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("gamma,lam", _GAMMA_LAMBDA)
def test_gae_matches_rllib_compute_value_targets(gamma, lam):
    vp = pytest.importorskip("ray.rllib.utils.postprocessing.value_predictions")
    rewards, values, term, trunc, real, _ = _build_batch(91)
    adv = obj.gae(
        _t(rewards), _t(values), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam
    )
    targets = vp.compute_value_targets(
        values.copy(), rewards.copy(), term.astype(np.float64), trunc.astype(np.float64), gamma, lam
    )
    rllib_adv = targets.astype(np.float64) - values
    np.testing.assert_allclose(adv.numpy()[real], rllib_adv[real], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("gamma,lam", _GAMMA_LAMBDA[:3])
def test_gae_2d_values_per_row_flags(gamma, lam):
    K = 3
    rewards, values, term, trunc, real, per_chunk = _build_batch(92, K=K)
    adv = obj.gae(
        _t(rewards), _t(values), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam
    )
    assert adv.shape == rewards.shape
    expected = _ref_gae_batch(per_chunk, gamma, lam, K=K)
    np.testing.assert_allclose(adv.numpy()[real], expected, rtol=1e-10, atol=1e-10)
    # Each column equals the 1-D computation and RLlib's.
    vp = pytest.importorskip("ray.rllib.utils.postprocessing.value_predictions")
    for k in range(K):
        col = obj.gae(
            _t(rewards[:, k]),
            _t(values[:, k]),
            torch.as_tensor(term),
            torch.as_tensor(trunc),
            gamma,
            lam,
        )
        np.testing.assert_allclose(
            adv[:, k].numpy()[real], col.numpy()[real], rtol=1e-12, atol=1e-12
        )
        tgt = vp.compute_value_targets(
            values[:, k].copy(),
            rewards[:, k].copy(),
            term.astype(np.float64),
            trunc.astype(np.float64),
            gamma,
            lam,
        )
        np.testing.assert_allclose(
            adv[:, k].numpy()[real], (tgt - values[:, k])[real], rtol=1e-5, atol=1e-5
        )


def test_gae_float32_and_terminated_bootstrap_ignored():
    gamma, lam = 0.99, 0.95
    rewards, values, term, trunc, real, per_chunk = _build_batch(93)
    base = obj.gae(
        _t(rewards, torch.float32),
        _t(values, torch.float32),
        torch.as_tensor(term),
        torch.as_tensor(trunc),
        gamma,
        lam,
    )
    assert base.dtype == torch.float32
    np.testing.assert_allclose(
        base.numpy()[real], _ref_gae_batch(per_chunk, gamma, lam), rtol=1e-4, atol=1e-4
    )
    # Changing the bootstrap value of a terminated chunk and every bootstrap reward
    # leaves all real rows unchanged; changing a truncated chunk's bootstrap value does not.
    boot = np.flatnonzero(~real)
    term_boot = [i for i in boot if term[i - 1]]
    trunc_boot = [i for i in boot if trunc[i - 1]]
    assert term_boot and trunc_boot
    r2, v2 = rewards.copy(), values.copy()
    r2[boot] += 100.0
    v2[term_boot] += 100.0
    again = obj.gae(_t(r2), _t(v2), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam)
    ref = obj.gae(
        _t(rewards), _t(values), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam
    )
    np.testing.assert_allclose(again.numpy()[real], ref.numpy()[real], rtol=1e-12, atol=1e-12)
    v3 = values.copy()
    v3[trunc_boot[0]] += 100.0
    moved = obj.gae(_t(rewards), _t(v3), torch.as_tensor(term), torch.as_tensor(trunc), gamma, lam)
    assert not np.allclose(moved.numpy()[real], ref.numpy()[real])


# --------------------------------------------------------------------------- #
# Masked standardisation
# --------------------------------------------------------------------------- #


def _ref_masked_standardize_1d(x, mask):
    vals = [x[i] for i in range(len(x)) if mask[i]]
    n = len(vals)
    mean = sum(vals) / n
    var = sum((v - mean) ** 2 for v in vals) / n
    return (x - mean) / math.sqrt(var)


def test_masked_standardize_1d_ignores_masked_rows():
    rng = _rng(100)
    T = 50
    x = rng.standard_normal(T) * 4.0 + 2.0
    mask = rng.random(T) < 0.6
    x[~mask] = 1e6 * rng.standard_normal((~mask).sum())  # would dominate the stats if used
    got = obj.masked_standardize(_t(x), torch.as_tensor(mask)).numpy()
    np.testing.assert_allclose(
        got[mask], _ref_masked_standardize_1d(x, mask)[mask], rtol=1e-10, atol=1e-10
    )
    np.testing.assert_allclose(got[mask].mean(), 0.0, atol=1e-10)
    np.testing.assert_allclose(got[mask].std(), 1.0, rtol=1e-10)
    # Values in masked rows do not affect valid rows.
    x2 = x.copy()
    x2[~mask] = -123.0
    got2 = obj.masked_standardize(_t(x2), torch.as_tensor(mask)).numpy()
    np.testing.assert_allclose(got2[mask], got[mask], rtol=1e-12, atol=1e-12)


def test_masked_standardize_2d_per_column_and_other_dim():
    rng = _rng(101)
    T, K = 40, 3
    x = rng.standard_normal((T, K)) * np.array([1.0, 10.0, 0.1]) + np.array([0.0, -5.0, 3.0])
    mask = rng.random(T) < 0.5
    got = obj.masked_standardize(_t(x), torch.as_tensor(mask), dim=0).numpy()
    for k in range(K):
        np.testing.assert_allclose(
            got[mask, k], _ref_masked_standardize_1d(x[:, k], mask)[mask], rtol=1e-10, atol=1e-10
        )
        np.testing.assert_allclose(got[mask, k].mean(), 0.0, atol=1e-10)
        np.testing.assert_allclose(got[mask, k].std(), 1.0, rtol=1e-10)
    # Along dim=1 of the transposed array: same numbers.
    got_t = obj.masked_standardize(_t(x.T.copy()), torch.as_tensor(mask), dim=1).numpy()
    np.testing.assert_allclose(got_t[:, mask], got[mask].T, rtol=1e-12, atol=1e-12)


def test_masked_standardize_all_valid_equals_plain_standardize():
    rng = _rng(102)
    x = rng.standard_normal(30) * 3 + 1
    got = obj.masked_standardize(_t(x), torch.ones(30, dtype=torch.bool)).numpy()
    np.testing.assert_allclose(got, (x - x.mean()) / x.std(), rtol=1e-10, atol=1e-12)
