"""DEPO's torch learner: TSC loss, DVN, FDM gradient fusion, per member, batched over K.

Per minibatch (docs/design.md §1, steps 6-7), for all K members at once:

- task loss: Two-side Clip surrogate (Eq. 18) of the shared batch with
  ``rho = pi_k / pi_i`` (i the row's behaviour member, Eq. 10), plus
  ``kl_coeff_k * KL(pi_i || pi_k)`` (``kl_reference="own"``: KL(pi_k_old || pi_k));
- diversity loss: the same surrogate with member k's diversity advantages;
- critic k: squared error to the task value targets on the rows k collected;
- DVN k: squared error to its diversity value targets on all rows.

Two backward passes give the diversity gradient g_d and the task gradient g_t
of all members; with several learners both are averaged across learners; then
Eq. 20 fuses them per member over the actor's parameters (`compute_gradients`),
each member's gradient is clipped on its own (`postprocess_gradients_for_module`,
``grad_clip_scope``) and the optimizer steps every member whose gradients are
finite (`apply_gradients`).

Hand-offs between these hooks: `_Minibatch` (one minibatch's diversity loss and
the members that must skip it) and `_Iteration` (statistics summed over the
iteration's minibatches, read once in `after_gradient_based_update`).
"""

import contextlib
import logging
from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np
import torch
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from rllib_depo import objectives
from rllib_depo.depo_learner import DEPOLearner, kl_target_now
from rllib_depo.names import (
    ACTION_STD,
    ACTOR_GRAD_NORM,
    BETA,
    BOOTSTRAP_MASK,
    CRITIC_GRAD_NORM,
    DIV_ADVANTAGES,
    DIV_REWARDS,
    DIV_VALUE_TARGETS,
    DIVERSITY_LOSS,
    DIVERSITY_METRICS,
    DIVERSITY_REWARD_MEAN,
    DVN_GRAD_NORM,
    DVN_LOSS,
    DVN_METRICS,
    DVN_VALUES,
    KL,
    KL_COEFF,
    KL_SIGNAL,
    KL_TARGET,
    LEARNER_METRICS,
    LOG_STD,
    MEAN_RATIO,
    MEANS,
    MEANS_OUT_OF_BOUNDS,
    MEMBER_INDEX_COLUMN,
    MEMBER_SPREAD,
    MEMBER_SPREAD_COLUMN,
    OBJECTIVE_SIMILARITY,
    OLD_LOG_STD,
    OLD_MEANS,
    OUT_OF_BOUNDS_COLUMN,
    SKIPPED_UPDATES,
    STEP_KL,
    TASK_LOSS,
    VF_LOSS,
    member_key,
)

logger = logging.getLogger(__name__)


# CPU flags (Linux /proc/cpuinfo "flags" on x86, "Features" on Arm) of bf16 matrix
# instructions: x86 AVX512-BF16 and AMX-BF16, Arm BF16.
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def native_bf16_cpu(cpuinfo: Optional[str] = None) -> bool:
    """Whether this CPU multiplies bf16 matrices in hardware (``cpuinfo``: the text of
    /proc/cpuinfo, read when None; False where there is none to read).

    oneDNN's own check (``torch.ops.mkldnn._is_mkldnn_bf16_supported``) is true on any
    AVX512 CPU, where it emulates bf16: measured on an AVX512 Xeon without AVX512-BF16
    (torch 2.13, one thread), a (5, 1024, 256) x (5, 256, 256) bmm took 44 ms in bf16
    against 15 ms in fp32, and the learner at the paper's settings 1.9x its fp32 time.
    """
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            flags.update(value.split())
    return bool(flags & NATIVE_BF16_FLAGS)


def check_precision(precision: str, device: torch.device):
    """The autocast dtype of ``learner_precision`` on ``device`` (None for fp32).

    Raises a ValueError before training when the device or the torch build cannot
    run bf16 matmuls natively (CPUs without AVX512-BF16/AMX would emulate them,
    slower than fp32: see ``native_bf16_cpu``).
    """
    if precision == "fp32":
        return None
    if precision != "bf16":
        raise ValueError(f"learner_precision={precision!r} is unknown: use 'fp32' or 'bf16'.")
    if device.type == "cuda":
        supported = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        where = f"GPU {torch.cuda.get_device_name(device) if torch.cuda.is_available() else device}"
    elif device.type == "cpu":
        mkldnn = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        supported = bool(mkldnn is not None and mkldnn()) and native_bf16_cpu()
        where = (
            "this CPU / torch build (no bf16 matrix instructions: AVX512-BF16, AMX-BF16 or "
            "Arm BF16 among the CPU flags, and a torch build with oneDNN)"
        )
    else:
        supported, where = False, f"device {device}"
    if not supported:
        raise ValueError(
            f"learner_precision='bf16' is not supported on {where}: bf16 would be emulated "
            "or fail. Use learner_precision='fp32' (the default)."
        )
    return torch.bfloat16


@dataclass
class _Minibatch:
    """From `compute_loss_for_module` to `compute_gradients` to `apply_gradients`."""

    div_loss: Optional[TensorType] = None  # summed over members; None without diversity
    skip: Optional[TensorType] = None  # (K,) bool: members whose gradients were not finite


@dataclass
class _Iteration:
    """Per-member statistics summed over an iteration's minibatches (metric name -> (K,)),
    and the last minibatch's (``kl_window="last"``)."""

    sums: Dict[str, TensorType] = field(default_factory=dict)
    last: Dict[str, TensorType] = field(default_factory=dict)
    minibatches: int = 0
    skipped: Optional[TensorType] = None  # (K,) minibatch steps each member skipped

    def add(self, stats: Dict[str, TensorType]) -> None:
        for name, value in stats.items():
            value = value.detach()
            self.sums[name] = self.sums[name] + value if name in self.sums else value.clone()
            self.last[name] = value


def own_rows_index(member: torch.Tensor, num_policies: int):
    """``(B,)`` behaviour-member ids to a padded ``(K, M)`` row index and validity mask.

    Row ``idx[k, j]`` is the j-th row collected by member k; ``valid[k, j]`` is
    false on padding. Lets critic k run only on its own rows, batched over K. Rows
    of the Eq. 6 ensemble (index K, sorted last) belong to no member.
    """
    order = torch.argsort(member, stable=True)
    counts = torch.bincount(member, minlength=num_policies)[:num_policies]
    width = max(int(counts.max().item()), 1)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.arange(width, device=member.device)
    valid = pos[None, :] < counts[:, None]
    gather = (starts[:, None] + pos[None, :]).clamp(max=member.shape[0] - 1)
    return order[gather], valid


class DEPOTorchLearner(DEPOLearner, PPOTorchLearner):
    """Torch implementation of DEPO's update; see the module docstring."""

    @override(DEPOLearner)
    def build(self) -> None:
        super().build()
        self._autocast_dtype = check_precision(self.config.learner_precision, self._device)
        self._depo_minibatch: Dict[ModuleID, _Minibatch] = {}
        self._depo_iteration: Dict[ModuleID, _Iteration] = {}

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config=None) -> None:
        # One Adam over the trainable tensors (target actors excluded). Adam is
        # elementwise, so members share no optimizer state.
        params = [p for p in self.get_parameters(self._module[module_id]) if p.requires_grad]
        try:  # The fused kernel is ~6x faster on CPU and GPU; same algorithm.
            optimizer = torch.optim.Adam(params, fused=True)
        except (RuntimeError, TypeError, ValueError):
            optimizer = torch.optim.Adam(params)
        self.register_optimizer(
            module_id=module_id,
            optimizer=optimizer,
            params=params,
            lr_or_lr_schedule=config.lr,
        )

    @staticmethod
    def _param_groups(module, config):
        """Member-stacked parameters: actor (mean net, log-std), critic, DVN (empty
        without diversity or DVN)."""
        actor = list(module.actor.parameters()) + [module.log_std]
        critic = list(module.critic.parameters())
        dvn = list(module.dvn.parameters()) if config.use_diversity and config.use_dvn else []
        return actor, critic, dvn

    @override(TorchLearner)
    def _uncompiled_update(self, batch: Dict, **kwargs):
        """RLlib's update with the forward pass on the unwrapped module.

        DEPO takes its two gradients with ``torch.autograd.grad`` and averages
        them across learners itself, so DDP's reducer must never see the
        forward pass.
        """
        self._compute_off_policyness(batch)
        with self._autocast():
            fwd_out = {
                mid: self.module[mid].unwrapped().forward_train(mbatch)
                for mid, mbatch in batch.items()
            }
            loss_per_module = self.compute_losses(fwd_out=fwd_out, batch=batch)
        gradients = self.compute_gradients(loss_per_module)
        postprocessed_gradients = self.postprocess_gradients(gradients)
        self.apply_gradients(postprocessed_gradients)
        return fwd_out, loss_per_module, {}

    def _autocast(self):
        """bf16 autocast for the networks' matmuls (``learner_precision="bf16"``), else nothing.

        The loss casts every network output to fp32 at once, so only the layers
        (and their backward passes) run in bf16; weights, gradients and Adam stay fp32.
        """
        if self._autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self._device.type, dtype=self._autocast_dtype)

    @override(PPOTorchLearner)
    def compute_loss_for_module(
        self, *, module_id: ModuleID, config, batch: Dict[str, Any], fwd_out: Dict[str, TensorType]
    ) -> TensorType:
        module = self.module[module_id].unwrapped()
        K = module.num_policies
        # Network outputs in fp32 from here on (bf16 under learner_precision="bf16").
        means = fwd_out[MEANS].float()  # (K, B, A)
        log_std = fwd_out[LOG_STD].float()[:, None, :]  # (K, 1, A)
        actions = batch[Columns.ACTIONS].float()
        mask = (
            batch[Columns.LOSS_MASK].float()
            if Columns.LOSS_MASK in batch
            else torch.ones_like(batch[Columns.ACTION_LOGP])
        )
        behaviour = batch[MEMBER_INDEX_COLUMN].long()
        # (K, B) weight of row b in member k's actor and DVN losses: the whole
        # shared batch (Eq. 10), or k's own rows ("w/o Sharing"), times k's
        # bootstrap subset ("w/ Mask").
        weights = mask[None].expand(K, -1)
        if not config.use_data_sharing:
            weights = (
                weights * (behaviour[None] == torch.arange(K, device=mask.device)[:, None]).float()
            )
        if BOOTSTRAP_MASK in batch:
            weights = weights * batch[BOOTSTRAP_MASK].float().transpose(0, 1)
        num_valid = weights.sum(dim=-1).clamp_min(1.0)

        def masked_mean(x):  # (K, B) -> (K,)
            return (x * weights).sum(dim=-1) / num_valid

        surrogate = objectives.two_side_clip if config.use_two_side_clip else objectives.ppo_clip
        # rho = pi_k(a|s) / pi_i(a|s), i the behaviour member (Eqs. 9-10).
        logp = objectives.gaussian_log_prob(actions[None], means, log_std)
        # Rows a member does not train on get log-ratio 0, and the log-ratio is
        # capped at 20: exp() of a huge value would turn the zero gradient of the
        # clipped surrogate into NaN (0 * inf). Exact for TSC (rho > 1+eps has no
        # gradient); negligible for PPO's clip.
        log_ratio = torch.where(weights > 0, logp - batch[Columns.ACTION_LOGP].float()[None], 0.0)
        ratio = torch.exp(log_ratio.clamp(max=20.0))
        # Task objective, Eq. 18 (Eq. 5 with TSC off), on the shared batch.
        advantages = batch[Postprocessing.ADVANTAGES]
        # (B,) A_{pi_i} shared by all members, or (B, K) with value replay.
        advantages = advantages[None] if advantages.dim() == 1 else advantages.transpose(0, 1)
        task_surrogate = masked_mean(surrogate(ratio, advantages, config.clip_param))
        step_kl = None
        if OLD_MEANS in batch:
            # KL(pi_k_old || pi_k): member k's own step this iteration.
            step_kl = masked_mean(
                objectives.gaussian_kl(
                    batch[OLD_MEANS].float().transpose(0, 1),  # (K, B, A)
                    batch[OLD_LOG_STD].float().transpose(0, 1),
                    means,
                    log_std,
                )
            )
        if config.kl_reference == "own" and step_kl is not None:
            # kl_reference="own": the penalty is member k's trust region to itself.
            kl = step_kl
        else:
            # The paper's KL(pi_i || pi_k) to each row's behaviour member (Eqs. 12-14).
            ref_mean, ref_log_std = (
                x[None] for x in batch[Columns.ACTION_DIST_INPUTS].float().chunk(2, dim=-1)
            )
            kl = masked_mean(objectives.gaussian_kl(ref_mean, ref_log_std, means, log_std))
        entropy = objectives.gaussian_entropy(fwd_out[LOG_STD].float())
        entropy_coeff = self.entropy_coeff_schedulers_per_module[module_id].get_current_value()
        task_loss = -task_surrogate
        total = task_loss - entropy_coeff * entropy
        if config.use_kl_loss:
            total = total + self.curr_kl_coeffs_per_module[module_id] * kl

        # Critic k on the rows member k collected (or on all rows).
        obs = batch[Columns.OBS].float()
        if config.critic_on_shared_batch:
            values = module.critic_values(obs).float()
            vf_err = (values - batch[Postprocessing.VALUE_TARGETS][None]).pow(2)
            vf_loss = masked_mean(torch.clamp(vf_err, 0, config.vf_clip_param))
        else:
            idx, valid = own_rows_index(behaviour, K)
            values = module.critic_values(obs[idx]).float()  # (K, M)
            vf_err = (values - batch[Postprocessing.VALUE_TARGETS][idx]).pow(2)
            own_mask = valid.float() * mask[idx]
            vf_loss = (torch.clamp(vf_err, 0, config.vf_clip_param) * own_mask).sum(
                -1
            ) / own_mask.sum(-1).clamp_min(1.0)
        total = total + config.vf_loss_coeff * vf_loss

        zeros = torch.zeros(K, device=means.device)
        div_loss = dvn_loss = div_reward_mean = zeros
        if config.use_diversity:
            div_adv = batch[DIV_ADVANTAGES].float().transpose(0, 1)  # (K, B)
            div_loss = -masked_mean(surrogate(ratio, div_adv, config.clip_param))
            div_reward_mean = masked_mean(batch[DIV_REWARDS].float().transpose(0, 1))
            if config.use_dvn:
                dvn_err = (
                    fwd_out[DVN_VALUES].float() - batch[DIV_VALUE_TARGETS].float().transpose(0, 1)
                ).pow(2)
                dvn_loss = masked_mean(dvn_err)
                total = total + dvn_loss
        self._depo_minibatch[module_id] = _Minibatch(
            div_loss=div_loss.sum() if config.use_diversity else None
        )

        stats = {
            TASK_LOSS: task_loss,
            DIVERSITY_LOSS: div_loss,
            VF_LOSS: vf_loss,
            DVN_LOSS: dvn_loss,
            KL: kl,
            **({STEP_KL: step_kl.detach()} if step_kl is not None else {}),
            MEAN_RATIO: masked_mean(ratio),
            DIVERSITY_REWARD_MEAN: div_reward_mean,
            MEMBER_SPREAD: masked_mean(batch[MEMBER_SPREAD_COLUMN].float().transpose(0, 1)),
            MEANS_OUT_OF_BOUNDS: masked_mean(batch[OUT_OF_BOUNDS_COLUMN].float().transpose(0, 1)),
            ACTION_STD: log_std.exp().mean(dim=(1, 2)),
        }
        iteration = self._depo_iteration.setdefault(module_id, _Iteration())
        iteration.add(stats)
        iteration.minibatches += 1
        # Members are independent: the gradient of the sum is each member's own.
        return total.sum()

    def _average_across_learners(self, flat: torch.Tensor) -> torch.Tensor:
        if self._is_distributed():
            torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
            flat = flat / torch.distributed.get_world_size()
        return flat

    @override(TorchLearner)
    def compute_gradients(self, loss_per_module: Dict[ModuleID, TensorType], **kwargs) -> ParamDict:
        for optim in self._optimizer_parameters:
            optim.zero_grad(set_to_none=True)
        grads: ParamDict = {}
        for module_id, task_loss in loss_per_module.items():
            module = self.module[module_id].unwrapped()
            config = self.config.get_config_for_module(module_id)
            K = module.num_policies
            actor, critic, dvn = self._param_groups(module, config)
            others = critic + dvn
            handoff = self._depo_minibatch.setdefault(module_id, _Minibatch())
            div_loss = handoff.div_loss
            # Two backward passes for all K members: g_d, then g_t (+ critic, DVN).
            div_grads = (
                torch.autograd.grad(div_loss, actor, retain_graph=True)
                if div_loss is not None
                else None
            )
            task_grads = torch.autograd.grad(task_loss, actor + others)

            # Flatten per member: (K, P_actor), (K, P_actor), (K, P_others).
            flat_t = torch.cat([g.reshape(K, -1) for g in task_grads[: len(actor)]], dim=1)
            flat_o = torch.cat([g.reshape(K, -1) for g in task_grads[len(actor) :]], dim=1)
            flat_d = (
                torch.cat([g.reshape(K, -1) for g in div_grads], dim=1)
                if div_grads is not None
                else None
            )
            if self._is_distributed():
                # Fusion is non-linear: average g_t and g_d across learners first.
                pieces = [p for p in (flat_t, flat_o, flat_d) if p is not None]
                sizes = [p.shape[1] for p in pieces]
                pieces = list(
                    torch.split(
                        self._average_across_learners(torch.cat(pieces, dim=1)), sizes, dim=1
                    )
                )
                flat_t, flat_o = pieces[0], pieces[1]
                flat_d = pieces[2] if flat_d is not None else None
            # One finiteness check from per-member norms (a norm is finite iff every
            # entry is, barring overflow past 3e38, which is skipped as well).
            norm_o = flat_o.norm(dim=1)
            norms = [flat_t.norm(dim=1), norm_o] + (
                [flat_d.norm(dim=1)] if flat_d is not None else []
            )
            bad = self._check_finite(module_id, torch.stack(norms), flat_t, flat_o, flat_d)
            handoff.skip = bad
            if bad is not None:
                # Those members skip this step: zero gradients keep the fusion finite.
                flat_t, flat_o = (torch.where(bad[:, None], 0.0, x) for x in (flat_t, flat_o))
                flat_d = torch.where(bad[:, None], 0.0, flat_d) if flat_d is not None else None
            if flat_d is not None:
                if config.fusion == "bisector":
                    fused = objectives.fuse_gradients(flat_t, flat_d)  # Eq. 20, per member
                else:
                    beta = torch.as_tensor(self.depo_betas[module_id], device=flat_t.device)
                    fusion = (
                        objectives.extra_loss_fusion
                        if config.fusion == "extra_loss"
                        else objectives.adaptive_bisector_fusion
                    )
                    fused = fusion(flat_t, flat_d, beta)
                similarity = objectives.cosine_similarity(flat_t, flat_d)
            else:
                fused = flat_t
                similarity = None
            if similarity is not None:
                self._depo_iteration.setdefault(module_id, _Iteration()).add(
                    {OBJECTIVE_SIMILARITY: similarity}
                )

            # Unclipped per-parameter gradients (clipped in postprocess_gradients_for_module).
            for flat, group in ((fused, actor), (flat_o, others)):
                offset = 0
                for p in group:
                    n = p[0].numel()
                    # A new contiguous tensor: a strided view is read as flat memory by fused Adam.
                    grads[self.get_param_ref(p)] = (
                        flat[:, offset : offset + n].reshape(p.shape).contiguous()
                    )
                    offset += n
        return grads

    @staticmethod
    def _clip_factor(norm: torch.Tensor, max_norm: float) -> torch.Tensor:
        """``(K,)`` norms to ``(K, 1)`` factors ``min(1, max_norm / norm)``."""
        return torch.clamp(max_norm / (norm + 1e-6), max=1.0).unsqueeze(1)

    def _is_distributed(self) -> bool:
        return (
            self.config.num_learners > 1
            and torch.distributed.is_available()
            and torch.distributed.is_initialized()
        )

    def _check_finite(self, module_id, norms, flat_t, flat_o, flat_d):
        """The members whose gradients are not finite (a ``(K,)`` bool tensor), or None.

        One check over the members' gradient norms ``(3, K)`` (instead of RLlib's one
        per tensor); a warning names the members and the gradient concerned. Those
        members skip this minibatch's step (`apply_gradients`); the others step.
        """
        if bool(torch.isfinite(norms).all()):
            return None
        bad = ~torch.isfinite(norms).all(dim=0)
        parts = []
        for k in torch.nonzero(bad).flatten().tolist():
            names = [
                name
                for name, g in (
                    ("task gradient", flat_t),
                    ("diversity gradient", flat_d),
                    ("critic/DVN gradient", flat_o),
                )
                if g is not None and not bool(torch.isfinite(g[k]).all())
            ]
            parts.append(
                f"member {k}: non-finite {', '.join(names) or 'gradient norm (overflow past 3e38)'}"
            )
        logger.warning(
            f"DEPO skipped a minibatch step of module {module_id!r} for {'; '.join(parts)}. Their "
            "weights and optimizer state were left unchanged; the other members stepped. Check "
            "the env's rewards/observations for inf/NaN and the learning rate."
        )
        return bad

    @override(TorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """Sets the (already clipped, checked) gradients and steps each optimizer.

        Members whose gradients were not finite are left exactly as they were
        (weights and Adam moments; Adam's step count is shared by all members of a
        tensor and advances when any member steps), so NaN never reaches them and
        healthy members still step. RLlib's torch LR schedulers (``_torch_lr_scheduler_classes``)
        are created here as RLlib creates them and stepped by RLlib after the update.
        """
        for ref, grad in gradients_dict.items():
            self._params[ref].grad = grad
        for module_id, optimizer_names in self._module_optimizers.items():
            handoff = self._depo_minibatch.pop(module_id, None)
            bad = handoff.skip if handoff is not None else None
            for optimizer_name in optimizer_names:
                optimizer = self.get_optimizer(module_id, optimizer_name)
                self._ensure_lr_schedulers(module_id, optimizer_name, optimizer)
                if bad is None:
                    optimizer.step()
                    continue
                if bool(bad.all()):
                    continue  # nobody steps: the optimizer is left exactly as it was
                # Member k owns slice [k] of every parameter and of its Adam moments.
                kept = [
                    (t, t[bad].clone())
                    for group in optimizer.param_groups
                    for p in group["params"]
                    for t in [p]
                    + [
                        v
                        for v in optimizer.state.get(p, {}).values()
                        if torch.is_tensor(v) and v.dim() > 0
                    ]
                ]
                optimizer.step()
                with torch.no_grad():
                    for t, old in kept:
                        t[bad] = old
            if bad is not None:
                iteration = self._depo_iteration.setdefault(module_id, _Iteration())
                iteration.skipped = bad.long() + (
                    iteration.skipped if iteration.skipped is not None else 0
                )

    def _ensure_lr_schedulers(self, module_id, optimizer_name, optimizer) -> None:
        """RLlib's `TorchLearner.apply_gradients` creates the user's LR schedulers on the
        first step; DEPO steps its optimizers itself, so it does the same."""
        if self._lr_scheduler_classes is None:
            return
        if optimizer_name in self._lr_schedulers.get(module_id, {}):
            return
        classes = self._lr_scheduler_classes
        if isinstance(classes, dict):
            classes = classes[module_id]
        self._lr_schedulers.setdefault(module_id, {})[optimizer_name] = [
            c(optimizer) for c in classes
        ]

    @override(TorchLearner)
    def postprocess_gradients_for_module(self, *, module_id, config=None, module_gradients_dict):
        """Clips each member's gradient on its own, where RLlib clips (its own clip would
        take one norm over all K members).

        ``grad_clip_scope="member"`` (the paper's): member k's fused actor, critic and
        DVN gradient together to global norm ``grad_clip``; ``"network"``: its actor,
        critic and DVN each to ``grad_clip``.
        """
        config = config or self.config.get_config_for_module(module_id)
        module = self.module[module_id].unwrapped()
        nets = [
            [self.get_param_ref(p) for p in net if self.get_param_ref(p) in module_gradients_dict]
            for net in self._param_groups(module, config)
        ]
        K = module.num_policies

        def sq_norms(refs):  # (K,) squared norms of each member's slice
            return sum(module_gradients_dict[r].reshape(K, -1).pow(2).sum(dim=1) for r in refs)

        # Each network's norm before clipping, whatever the scope (diagnostics).
        squares = [sq_norms(refs) if refs else None for refs in nets]
        self._depo_iteration.setdefault(module_id, _Iteration()).add(
            {
                name: sq.sqrt()
                for name, sq in zip((ACTOR_GRAD_NORM, CRITIC_GRAD_NORM, DVN_GRAD_NORM), squares)
                if sq is not None
            }
        )
        if config.grad_clip is None:
            return module_gradients_dict
        squares = [sq for sq in squares if sq is not None]
        nets = [refs for refs in nets if refs]
        if config.grad_clip_scope == "member":
            nets = [[r for refs in nets for r in refs]]
            squares = [sum(squares)]
        out = dict(module_gradients_dict)
        for refs, sq in zip(nets, squares):
            factor = self._clip_factor(sq.sqrt(), config.grad_clip)  # (K, 1)
            for r in refs:
                g = module_gradients_dict[r]
                out[r] = g * factor.reshape((K,) + (1,) * (g.dim() - 1))
        return out

    @override(DEPOLearner)
    def before_gradient_based_update(self, *, timesteps: Dict[str, Any]) -> None:
        super().before_gradient_based_update(timesteps=timesteps)
        self._depo_iteration.clear()

    @override(PPOTorchLearner)
    def _update_module_kl_coeff(
        self, *, module_id: ModuleID, config, kl_loss, kl_target: Optional[float] = None
    ) -> None:
        """PPO's adaptive KL rule, per member: coefficient k x1.5 where member k's mean
        KL exceeds 2 ``kl_target``, x0.5 where it is below ``kl_target`` / 2
        (``kl_target`` this iteration's, `kl_target_now`; the config's if not given),
        then no lower than ``kl_coeff_min``."""
        target = config.kl_target if kl_target is None else kl_target
        coeffs = self.curr_kl_coeffs_per_module[module_id]
        kl = torch.as_tensor(kl_loss, dtype=coeffs.dtype, device=coeffs.device)
        factor = torch.where(
            kl > 2.0 * target,
            torch.full_like(coeffs, 1.5),
            torch.where(kl < 0.5 * target, torch.full_like(coeffs, 0.5), torch.ones_like(coeffs)),
        )
        coeffs.data *= factor
        coeffs.data.clamp_(min=float(config.kl_coeff_min))

    @override(DEPOLearner)
    def after_gradient_based_update(self, *, timesteps: Dict[str, Any]) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        for module_id, iteration in list(self._depo_iteration.items()):
            if not iteration.minibatches:
                continue
            module = self.module[module_id].unwrapped()
            config = self.config.get_config_for_module(module_id)
            names = sorted(iteration.sums)
            # Means over minibatches (and learners): metric name -> (K,) numpy.
            stacked = torch.stack([iteration.sums[n] for n in names]) / iteration.minibatches
            values = dict(zip(names, self._average_across_learners(stacked).cpu().numpy()))
            logged = {}
            if config.use_kl_loss:
                # PPO's rule reads the penalty's KL, or ("own_step") member k's own step,
                # against this iteration's kl_target (kl_target_schedule, if set): its
                # mean over the minibatches, or (kl_window="last") the last one's.
                signal = STEP_KL if config.kl_adaptation == "own_step" else KL
                kl = (
                    self._average_across_learners(iteration.last[signal].clone()).cpu().numpy()
                    if config.kl_window == "last"
                    else values[signal]
                )
                kl_target = kl_target_now(config, timesteps)
                self._update_module_kl_coeff(
                    module_id=module_id, config=config, kl_loss=kl, kl_target=kl_target
                )
                if config.kl_target_schedule is not None:
                    logged[KL_TARGET] = kl_target
                for k, v in enumerate(kl):
                    logged[member_key(k, KL_SIGNAL)] = float(v)
            # Delayed-update targets, Eq. 21, once per iteration.
            if config.use_diversity and config.use_delayed_update:
                objectives.polyak_update(
                    module.target_actor.parameters(), module.actor.parameters(), config.tau
                )
            # What this run does not compute is not logged: a 0 would read as a
            # measurement in results and plots.
            unmeasured = (
                set(DIVERSITY_METRICS)
                if not config.use_diversity
                else set()
                if config.use_dvn
                else set(DVN_METRICS)
            )
            for name in (*LEARNER_METRICS, STEP_KL):
                if name in unmeasured or name not in values:
                    continue
                for k, v in enumerate(values[name]):
                    logged[member_key(k, name)] = float(v)
            for k, c in enumerate(self.curr_kl_coeffs_per_module[module_id].detach().cpu().numpy()):
                logged[member_key(k, KL_COEFF)] = float(c)
            means_over_members = [MEMBER_SPREAD, MEANS_OUT_OF_BOUNDS, ACTION_STD]
            if config.use_diversity:
                means_over_members += [DIVERSITY_REWARD_MEAN, OBJECTIVE_SIMILARITY]  # Figs. 5, 7
            for name in means_over_members:
                logged[name] = float(np.mean(values[name]))
            # Minibatch steps each member skipped this iteration (non-finite gradients).
            skipped = (
                iteration.skipped.tolist()
                if iteration.skipped is not None
                else [0] * module.num_policies
            )
            for k, n in enumerate(skipped):
                logged[member_key(k, SKIPPED_UPDATES)] = int(n)
            logged[SKIPPED_UPDATES] = int(sum(skipped))
            if config.use_diversity and config.fusion != "bisector":
                beta = self.adapt_fusion_beta(module_id, values[DIVERSITY_REWARD_MEAN])
                for k, b in enumerate(beta):
                    logged[member_key(k, BETA)] = float(b)
                logged[BETA] = float(np.mean(beta))
            self.metrics.log_dict(logged, key=module_id, window=1)
