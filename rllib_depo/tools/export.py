"""Export a checkpoint's deployed policy as a plain observation -> action model.

``rllib-depo export CHECKPOINT -o policy.onnx`` (or ``policy.pt`` for TorchScript)
writes a deterministic model that runs without Ray or RLlib:

1. the checkpoint's observation filter (RLlib's ``MeanStdFilter``, if the run used
   one) with its saved statistics: ``clip((obs - mean) / (std + 1e-6), +-clip)``;
2. the policy's action: for DEPO / IPPO the Eq. 6 average of the members' means (of
   the executed, clipped means with ``bounded_diversity``) by default, or one member,
   or median / elite / voting (Table 3) as in ``rllib-depo evaluate``; for PPO its
   Gaussian's mean;
3. RLlib's mapping to the env's units: ``normalize_actions`` unsquashes [-1, 1] onto
   the action box and clips to it, ``clip_actions`` clips.

Input ``obs``: float32 ``(batch, obs_dim)``; output ``action``: float32
``(batch, act_dim)``, what RLlib's deterministic evaluation sends to ``env.step``.
"""

import os
from typing import Optional

import numpy as np
import torch
from torch import nn

from rllib_depo.names import AVERAGE
from rllib_depo.tools.errors import UserInputError

FORMATS = {".onnx": "onnx", ".pt": "torchscript", ".ts": "torchscript"}


class _EnsembleMean(nn.Module):
    """DEPO / IPPO: the deterministic action of one aggregation or member (Eq. 6, Table 3)."""

    def __init__(self, module, mode):
        super().__init__()
        self.actor = module.actor
        self.critic = module.critic if mode == "voting" else None
        self.mode = mode
        self.bounded = bool(module.bounded_diversity)
        self.register_buffer("low", module.action_low.clone())
        self.register_buffer("high", module.action_high.clone())

    def forward(self, x):
        means = self.actor(x)  # (K, B, A)
        if isinstance(self.mode, int):
            return means[self.mode]
        if self.mode == "voting":
            member = self.critic(x).squeeze(-1).argmax(dim=0)  # (B,)
            index = member[None, :, None].expand(1, -1, means.shape[-1])
            return means.gather(0, index)[0]
        if self.bounded:
            means = torch.maximum(torch.minimum(means, self.high), self.low)
        return means.mean(dim=0)


class _GaussianMean(nn.Module):
    """RLlib's PPO module: the mean half of its diagonal Gaussian's inputs.

    With a state-independent log-std (``free_log_std``) only the head's mean net is
    used: the head's concatenation with the expanded log-std would be traced with the
    example's batch size.
    """

    def __init__(self, module, act_dim: int):
        super().__init__()
        self.module = module
        self.act_dim = act_dim
        head = getattr(module, "pi", None)
        self.mean_net = head.net if hasattr(head, "net") and hasattr(head, "log_std") else None

    def forward(self, x):
        from ray.rllib.core.columns import Columns
        from ray.rllib.core.models.base import ACTOR, ENCODER_OUT

        if self.mean_net is not None:
            return self.mean_net(self.module.encoder({Columns.OBS: x})[ENCODER_OUT][ACTOR])
        return self.module.forward_inference({Columns.OBS: x})[Columns.ACTION_DIST_INPUTS][
            ..., : self.act_dim
        ]


class DeployedPolicy(nn.Module):
    """Observation filter, deterministic policy and action mapping in one module."""

    def __init__(
        self,
        policy: nn.Module,
        obs_filter,
        action_space,
        normalize_actions: bool,
        clip_actions: bool,
    ):
        super().__init__()
        self.policy = policy
        self.filtered = obs_filter is not None
        mean, std, clip, demean, destd = obs_filter or (np.zeros(1), np.ones(1), None, False, False)
        self.register_buffer("obs_mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer(
            "obs_scale", torch.as_tensor(np.asarray(std) + 1e-6, dtype=torch.float32)
        )
        self.demean, self.destd = bool(demean), bool(destd)
        self.obs_clip = float(clip) if clip else None
        low = np.asarray(action_space.low, dtype=np.float32)
        high = np.asarray(action_space.high, dtype=np.float32)
        bounded = bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)))
        self.unsquash = bool(normalize_actions and bounded)
        self.clip = bool(clip_actions and not self.unsquash)
        self.register_buffer("low", torch.as_tensor(low))
        self.register_buffer("high", torch.as_tensor(high))

    def forward(self, obs):
        x = obs.float()
        if self.filtered:
            if self.demean:
                x = x - self.obs_mean
            if self.destd:
                x = x / self.obs_scale
            if self.obs_clip is not None:
                x = torch.clamp(x, -self.obs_clip, self.obs_clip)
        a = self.policy(x)
        if self.unsquash:
            a = self.low + (a + 1.0) * (self.high - self.low) / 2.0
            a = torch.maximum(torch.minimum(a, self.high), self.low)
        elif self.clip:
            a = torch.maximum(torch.minimum(a, self.high), self.low)
        return a


def _mean_std_filter_state(runner):
    """(mean, std, clip, demean, destd) of the env runner's MeanStdFilter, or None."""
    from ray.rllib.connectors.env_to_module import MeanStdFilter

    pieces = [
        c for c in getattr(runner._env_to_module, "connectors", []) if isinstance(c, MeanStdFilter)
    ]
    if not pieces:
        return None
    if len(pieces) > 1:
        raise UserInputError(
            "the checkpoint's env runner has more than one MeanStdFilter; export supports one."
        )
    piece = pieces[0]
    if piece._filters is None:
        piece._init_new_filters()
    (flt,) = piece._filters.values()
    stats = flt.running_stats
    if not hasattr(stats, "mean"):
        raise UserInputError("export supports a MeanStdFilter over one Box observation only.")
    return (
        np.asarray(stats.mean, dtype=np.float64),
        np.asarray(stats.std, dtype=np.float64),
        flt.clip,
        flt.demean,
        flt.destd,
    )


def deployed_policy(
    checkpoint: str, aggregation: Optional[str] = None, member: Optional[int] = None
):
    """(the DeployedPolicy of ``checkpoint``, its observation dim, the policy's name)."""
    from rllib_depo.tools.evaluation import CheckpointPolicy

    loaded = CheckpointPolicy(checkpoint)
    try:
        name = loaded.set_policy(aggregation, member)
        module = loaded.module
        action_space = loaded.runner.env.single_action_space
        if loaded.is_depo:
            mode = module.policy_mode
            if mode in ("elite", "median"):
                chosen = int(
                    (module.elite_member if mode == "elite" else module.median_member).item()
                )
                mode = chosen if chosen >= 0 else AVERAGE
            policy = _EnsembleMean(module, AVERAGE if mode == "ensemble" else mode)
        else:
            policy = _GaussianMean(module, int(np.prod(action_space.shape)))
        config = loaded._config
        deployed = DeployedPolicy(
            policy,
            _mean_std_filter_state(loaded.runner),
            action_space,
            config.normalize_actions,
            config.clip_actions,
        ).eval()
        obs_dim = int(np.prod(loaded.runner.env.single_observation_space.shape))
    finally:
        loaded.close()
    return deployed, obs_dim, name


def export(
    checkpoint: str, out_path: str, aggregation: Optional[str] = None, member: Optional[int] = None
) -> str:
    """Writes the deployed policy of ``checkpoint`` to ``out_path`` (.onnx, or .pt / .ts for
    TorchScript); returns the exported policy's name."""
    fmt = FORMATS.get(os.path.splitext(out_path)[1].lower())
    if fmt is None:
        raise UserInputError(
            f"export path {out_path!r} must end in .onnx (ONNX) or .pt / .ts (TorchScript)."
        )
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
        raise UserInputError(f"export path {out_path!r}: folder {parent} does not exist.")
    if fmt == "onnx":
        try:
            import onnx  # noqa: F401  (torch's exporter needs it)
        except ImportError:
            raise UserInputError(
                'ONNX export needs `pip install "rllib-depo[export]"` (onnx, onnxruntime).'
            ) from None
    deployed, obs_dim, name = deployed_policy(checkpoint, aggregation, member)
    example = torch.zeros(2, obs_dim)
    with torch.no_grad():
        if fmt == "onnx":
            torch.onnx.export(
                deployed,
                (example,),
                out_path,
                input_names=["obs"],
                output_names=["action"],
                dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
                dynamo=False,
            )
        else:
            torch.jit.trace(deployed, (example,)).save(out_path)
    return name
