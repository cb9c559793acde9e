"""Pure tensor math of DEPO, apart from Ray (imports torch only).

Every function is batched over leading dimensions and names the equation of the
paper ("Ensemble Policy Optimization with Diversity Regularization") it
implements. The RLlib learner, connector and module call these functions; the
tests check them against independent numpy references.
"""

import math
from typing import Iterable

import torch

_LOG_2PI = math.log(2.0 * math.pi)

# Below this norm a gradient (or the sum of two unit vectors) counts as zero and
# Eq. 20 falls back to the task gradient.
_FUSION_EPS = 1e-12


def two_side_clip(ratio: torch.Tensor, advantages: torch.Tensor, clip_param: float) -> torch.Tensor:
    """Two-side Clip surrogate, Eq. 18: ``clip(rho, 0, 1 + eps) * A`` elementwise.

    Unlike PPO's clip (Eq. 5) the objective stays bounded for negative
    advantages: a ratio above ``1 + eps`` gets no gradient whatever the sign of A.
    """
    return torch.clamp(ratio, 0.0, 1.0 + clip_param) * advantages


def ppo_clip(ratio: torch.Tensor, advantages: torch.Tensor, clip_param: float) -> torch.Tensor:
    """PPO's clipped surrogate, Eq. 5: ``min(rho A, clip(rho, 1-eps, 1+eps) A)``."""
    return torch.minimum(
        ratio * advantages,
        torch.clamp(ratio, 1.0 - clip_param, 1.0 + clip_param) * advantages,
    )


def diversity_reward(means: torch.Tensor, target_means: torch.Tensor) -> torch.Tensor:
    """Diversity reward, Eq. 19 against delayed targets (Eq. 21, Sec. 3.5).

    ``r[k, b] = (1/K) * sum_i ||means[k, b] - target_means[i, b]||^2``: member k's
    action mean against every member's delayed-update target, its own included,
    so K=1 is defined (Table 2).

    Args:
        means: ``(K, B, A)`` current action means mu_k(s_b).
        target_means: ``(K, B, A)`` action means of the target actors.

    Returns:
        ``(K, B)`` diversity rewards.
    """
    if means.shape != target_means.shape or means.dim() != 3:
        raise ValueError(
            f"means {tuple(means.shape)} and target_means {tuple(target_means.shape)} "
            "must both be (K, B, A)."
        )
    # (B, K, A) x (B, K, A) -> (B, K, K) exact pairwise distances, no mm trick.
    dist = torch.cdist(
        means.transpose(0, 1),
        target_means.transpose(0, 1),
        compute_mode="donot_use_mm_for_euclid_dist",
    )
    return dist.pow(2).mean(dim=-1).transpose(0, 1)


def fuse_gradients(task_grad: torch.Tensor, div_grad: torch.Tensor) -> torch.Tensor:
    """Feasible Direction Method gradient fusion, Eq. 20, batched over leading dims.

    ``d = Z(Z(g_t) + Z(g_d))`` with ``Z(x) = x / ||x||``, then
    ``g = (g_t . d + min(g_d . d, g_t . d)) / 2 * d``.

    The result has a non-negative dot product with both gradients and is never
    longer than ``g_t . d <= ||g_t||``. Where d is undefined (g_t or g_d zero,
    or the two opposite, ``||Z(g_t) + Z(g_d)|| <= 1e-6``) the task gradient is
    returned unchanged; in that fallback the dot product with g_d is negative.

    Args:
        task_grad: ``(..., P)`` flattened task gradient g_t.
        div_grad: ``(..., P)`` flattened diversity gradient g_d.

    Returns:
        ``(..., P)`` fused gradient.
    """
    if task_grad.shape != div_grad.shape:
        raise ValueError(
            f"task_grad {tuple(task_grad.shape)} and div_grad {tuple(div_grad.shape)} "
            "must have the same shape."
        )
    norm_t = task_grad.norm(dim=-1, keepdim=True)
    norm_d = div_grad.norm(dim=-1, keepdim=True)
    z_t = task_grad / norm_t.clamp_min(_FUSION_EPS)
    z_d = div_grad / norm_d.clamp_min(_FUSION_EPS)
    bisector = z_t + z_d
    norm_b = bisector.norm(dim=-1, keepdim=True)
    d = bisector / norm_b.clamp_min(_FUSION_EPS)
    proj_t = (task_grad * d).sum(dim=-1, keepdim=True)
    proj_d = (div_grad * d).sum(dim=-1, keepdim=True)
    fused = 0.5 * (proj_t + torch.minimum(proj_d, proj_t)) * d
    # Unit vectors that cancel leave |z_t + z_d| ~ 0: treat as opposite.
    degenerate = (norm_t <= _FUSION_EPS) | (norm_d <= _FUSION_EPS) | (norm_b <= 1e-6)
    return torch.where(degenerate, task_grad, fused)


def cosine_similarity(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Objective similarity cos<g_t, g_d> of Sec. 4.3 / Fig. 5 over the last dim (0 if either is 0)."""
    norm_a = a.norm(dim=-1)
    norm_b = b.norm(dim=-1)
    cos = (a * b).sum(dim=-1) / (norm_a.clamp_min(_FUSION_EPS) * norm_b.clamp_min(_FUSION_EPS))
    return torch.where(
        (norm_a <= _FUSION_EPS) | (norm_b <= _FUSION_EPS), torch.zeros_like(cos), cos
    )


@torch.no_grad()
def polyak_update(
    target_params: Iterable[torch.Tensor], params: Iterable[torch.Tensor], tau: float
) -> None:
    """Delayed-update target, Eq. 21, in place: ``target <- (1 - tau) target + tau latest``."""
    if not 0.0 < tau <= 1.0:
        raise ValueError(f"tau={tau} must lie in (0, 1] (Eq. 21).")
    targets = list(target_params)
    sources = list(params)
    if len(targets) != len(sources):
        raise ValueError(f"{len(targets)} target tensors for {len(sources)} source tensors.")
    torch._foreach_mul_(targets, 1.0 - tau)
    torch._foreach_add_(targets, sources, alpha=tau)


def ensemble_average(actions: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Test-time aggregation, Eq. 6: the uniform average of the members' actions."""
    return actions.mean(dim=dim)


def gaussian_log_prob(
    actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """log pi(a|s) of a diagonal Gaussian, summed over the last (action) dim."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * _LOG_2PI).sum(-1)


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """KL(p || q) of diagonal Gaussians, summed over the last dim (the KL of Eq. 12)."""
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    mean_term = (mean_p - mean_q).pow(2) * torch.exp(-2.0 * log_std_q)
    return (log_std_q - log_std_p + 0.5 * (var_ratio + mean_term - 1.0)).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over the last dim."""
    return (log_std + 0.5 * (1.0 + _LOG_2PI)).sum(-1)


def reverse_discounted_scan(x: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """Solves ``y[t] = x[t] + coeffs[t] * y[t + 1]`` (``y[T] = 0``) along dim 0.

    A log-depth (Hillis-Steele) scan of affine maps: ``ceil(log2 T)`` vector
    steps instead of a Python loop over T time steps. Exact up to float rounding.
    ``coeffs`` broadcasts against ``x`` by torch's trailing-dim rule: for
    ``x`` of shape ``(T, K)`` pass per-row coefficients as ``(T, 1)``.
    """
    y = x.clone()
    c = coeffs.expand_as(x).clone()
    span = 1
    length = x.shape[0]
    while span < length:
        y_next = y.clone()
        y_next[:-span] += c[:-span] * y[span:]
        c_next = c.clone()
        c_next[:-span] *= c[span:]
        y, c = y_next, c_next
        span *= 2
    return y


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminateds: torch.Tensor,
    truncateds: torch.Tensor,
    gamma: float,
    lambda_: float,
) -> torch.Tensor:
    """GAE(gamma, lambda) advantages over concatenated episode chunks, dim 0 = time.

    TD residuals are Eq. 2's ``r_t + gamma v(s_{t+1}) - v(s_t)``. Row convention is
    RLlib's (``AddOneTsToEpisodesAndTruncate``): each chunk ends with one extra
    bootstrap row holding v(s_T); ``terminateds[t]`` drops the bootstrap of step
    t, ``truncateds[t]`` stops the recursion at a chunk boundary but keeps the
    bootstrap. Extra trailing dims of ``rewards``/``values`` (e.g. K diversity
    streams) are computed at once; flags are per row.
    """
    shape = (values.shape[0],) + (1,) * (values.dim() - 1)
    non_terminal = 1.0 - terminateds.to(values.dtype).reshape(shape)
    propagate = non_terminal * (1.0 - truncateds.to(values.dtype).reshape(shape))
    next_values = torch.cat([values[1:], torch.zeros_like(values[:1])], dim=0)
    deltas = rewards + gamma * non_terminal * next_values - values
    return reverse_discounted_scan(deltas, gamma * lambda_ * propagate)


def masked_standardize(x: torch.Tensor, mask: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Standardises ``x`` along ``dim`` using only rows where ``mask`` is true.

    ``mask`` has either x's shape (one mask per column) or just x's ``dim`` axis.
    """
    if mask.shape == x.shape:
        m = mask.to(x.dtype)
    else:
        shape = [1] * x.dim()
        shape[dim] = x.shape[dim]
        m = mask.to(x.dtype).reshape(shape)
    n = m.sum(dim=dim, keepdim=True).clamp_min(1.0)
    mean = (x * m).sum(dim=dim, keepdim=True) / n
    var = ((x - mean).pow(2) * m).sum(dim=dim, keepdim=True) / n
    return (x - mean) / var.sqrt().clamp_min(1e-4)


def extra_loss_fusion(
    task_grad: torch.Tensor, div_grad: torch.Tensor, beta: torch.Tensor
) -> torch.Tensor:
    """ "Extra Loss" ablation (Sec. 4.4, Hong et al. 2018): ``g = g_t + beta * g_d``.

    ``beta`` has the leading shape of the gradients (one value per member).
    """
    return task_grad + beta.unsqueeze(-1) * div_grad


def adaptive_bisector_fusion(
    task_grad: torch.Tensor, div_grad: torch.Tensor, beta: torch.Tensor
) -> torch.Tensor:
    """ "w/ Ada. Div." ablation (Table 4): direction ``d = Z((1-beta) Z(g_t) + beta Z(g_d))``.

    The magnitude is ``(1-beta) g_t.d + beta g_d.d``: unlike Eq. 20 the diversity
    projection is not bounded by the task's (no min), as the paper describes.
    At beta = 0.5 the direction is Eq. 20's bisector. Degenerate cases (a zero
    gradient, a zero combined direction) fall back to g_t.
    """
    b = beta.unsqueeze(-1)
    norm_t = task_grad.norm(dim=-1, keepdim=True)
    norm_d = div_grad.norm(dim=-1, keepdim=True)
    combo = (1.0 - b) * task_grad / norm_t.clamp_min(_FUSION_EPS) + b * div_grad / norm_d.clamp_min(
        _FUSION_EPS
    )
    norm_c = combo.norm(dim=-1, keepdim=True)
    d = combo / norm_c.clamp_min(_FUSION_EPS)
    magnitude = (1.0 - b) * (task_grad * d).sum(-1, keepdim=True) + b * (div_grad * d).sum(
        -1, keepdim=True
    )
    degenerate = (norm_t <= _FUSION_EPS) | (norm_d <= _FUSION_EPS) | (norm_c <= 1e-6)
    return torch.where(degenerate, task_grad, magnitude * d)


def adapt_beta(
    beta: torch.Tensor,
    diversity: torch.Tensor,
    running_mean: torch.Tensor,
    step: float = 0.05,
    low: float = 0.0,
    high: float = float("inf"),
) -> torch.Tensor:
    """The ablations' beta rule (Sec. 4.4): ``+step`` where a member's diversity is
    below its running mean over past iterations, ``-step`` otherwise; clipped to
    ``[low, high]``."""
    moved = torch.where(diversity < running_mean, beta + step, beta - step)
    return moved.clamp(low, high)


def behaviour_values(values: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """``(K, B)`` critic values and ``(B,)`` behaviour indices -> ``(B,)`` values.

    Eq. 10's ``v_{pi_i}(s)``: the critic of the member i that collected the row. On
    rows the Eq. 6 ensemble collected (index K, ``num_ensemble_envs``; not in the
    paper) the mean of all K critics.
    """
    values = torch.cat([values, values.mean(dim=0, keepdim=True)], dim=0)
    return values[member, torch.arange(values.shape[1], device=values.device)]
