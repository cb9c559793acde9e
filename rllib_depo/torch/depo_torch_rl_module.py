"""DEPO's RLModule: K members (actor, critic, DVN, delayed target) batched in one module.

One RLModule (module id ``default_policy``) holds the whole ensemble so that all
K members are computed with one batched matmul per layer (`EnsembleMLP`).

Acting (see `policy_mode`; the deployed default is model_config ``aggregation``):
- ``None`` (training, the default for exploration): row j of a batch, i.e.
  vector sub-env j of an env runner, is driven by member ``j mod K`` alone, so
  every member explores its own env copies (Sec. 3.2). The behaviour member's
  index is returned as the extra column ``MEMBER_INDEX_COLUMN``. With
  model_config ``num_ensemble_envs`` E > 0, row j goes to ``j mod (K + E)``
  where that is below K, and the other E rows of every K + E are driven by the
  Eq. 6 ensemble, index K (`behaviour_member`): the Gaussian around the average
  of the (executed) means with the members' geometric-mean std.
- ``"ensemble"`` (the default for inference): Eq. 6, the average of the
  members' actions. Exploring, that average of K independent Gaussian samples is
  itself the Gaussian ``N(mean_k mu_k, sum_k sigma_k^2 / K^2)``; deterministic,
  it is the average of the means.
- ``"median"`` / ``"elite"`` (Table 3): the single member whose latest evaluation
  return is the median / the best (buffers ``median_member`` / ``elite_member``,
  set by the algorithm after each evaluation and kept in checkpoints; before any
  evaluation they fall back to the average);
- ``"voting"`` (Table 3): at each state the member whose critic gives the highest
  v_i(s) acts;
- an int k: member k alone.
"""

import copy
from typing import Any, Dict, List, Optional, Union

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, ValueFunctionAPI
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from torch import nn

from rllib_depo import objectives
from rllib_depo.names import (
    AGGREGATIONS,
    DEFAULT_ACTIVATION,
    DEFAULT_HIDDENS,
    DVN_VALUES,
    ENSEMBLE_EVAL,
    LOG_STD,
    MEANS,
    MEMBER_INDEX_COLUMN,
)
from rllib_depo.spaces import check_spaces
from rllib_depo.torch.ensemble_mlp import EnsembleMLP


def action_bounds(action_space: gym.spaces.Box, normalize_actions: bool):
    """``(low, high)`` arrays of the actions an env executes, in the module's action space.

    RLlib's ``normalize_actions`` (its default) maps module actions in [-1, 1] onto a
    bounded box and clips there, so the module's executed range is [-1, 1]; otherwise
    the module acts in the env's own units and the box bounds apply (+-inf where the
    box is unbounded: nothing is clipped).
    """
    low = np.asarray(action_space.low, dtype=np.float64)
    high = np.asarray(action_space.high, dtype=np.float64)
    if normalize_actions and np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        return -np.ones_like(low), np.ones_like(high)
    return low, high


def behaviour_member(j, num_policies: int, num_ensemble_envs: int = 0):
    """Row (or sub-env) ``j`` -> the index of the policy that drives it in training.

    ``j mod (K + E)`` where that is below K (member ``j mod (K + E)``), else K: the
    Eq. 6 ensemble. With E = 0 this is member ``j mod K``. ``j``: an int or a tensor.
    """
    pos = j % (num_policies + num_ensemble_envs)
    return pos.clamp(max=num_policies) if torch.is_tensor(pos) else min(int(pos), num_policies)


class DEPOTorchRLModule(TorchRLModule, ValueFunctionAPI, InferenceOnlyAPI):
    """K heterogeneous Gaussian policies with their own critics and DVNs.

    model_config keys: ``num_policies`` (K), ``fcnet_hiddens`` and
    ``fcnet_activation`` (RLlib's keys; DEPO defaults to the paper's 256x256
    ReLU), ``initial_log_std`` (0.0), ``train_dvn`` (True: ``forward_train`` runs the
    DVNs; DEPOConfig sets it False where the loss does not use them).
    """

    @override(RLModule)
    def setup(self):
        check_spaces(self.observation_space, self.action_space)
        cfg = self.model_config or {}
        self.num_policies = int(cfg.get("num_policies", 5))
        if self.num_policies < 1:
            raise ValueError(f"num_policies={self.num_policies} must be >= 1.")
        hiddens = list(cfg.get("fcnet_hiddens", DEFAULT_HIDDENS))
        activation = cfg.get("fcnet_activation", DEFAULT_ACTIVATION)
        obs_dim = int(np.prod(self.observation_space.shape))
        act_dim = int(np.prod(self.action_space.shape))
        k = self.num_policies

        # Actor: Gaussian mean net + state-independent log-std per member.
        self.actor = EnsembleMLP(k, obs_dim, hiddens, act_dim, activation)
        self.log_std = nn.Parameter(
            torch.full((k, act_dim), float(cfg.get("initial_log_std", 0.0)))
        )
        # Critic k estimates v_{pi_k} (Eq. 2); kept on env runners for Voting.
        self.critic = EnsembleMLP(k, obs_dim, hiddens, 1, activation)
        # Learner only: Diversity Value Network (Sec. 3.5) and delayed-update
        # target actors (Eq. 21). Removed from inference-only modules.
        self.dvn = EnsembleMLP(k, obs_dim, hiddens, 1, activation)
        self.target_actor = copy.deepcopy(self.actor)
        for p in self.target_actor.parameters():
            p.requires_grad_(False)
        # Members chosen by evaluation return for the "elite"/"median" aggregations
        # (-1: not evaluated yet). Buffers: synced to env runners, checkpointed.
        self.register_buffer("elite_member", torch.tensor(-1, dtype=torch.long))
        self.register_buffer("median_member", torch.tensor(-1, dtype=torch.long))
        # Bounds of the actions the env executes, in the module's action space:
        # [-1, 1] under RLlib's normalize_actions (actions are unsquashed and clipped
        # to the env's box), else the box itself. With ``bounded_diversity`` Eq. 19
        # and Eq. 6 use means clipped to them. Not part of the state (derived).
        self.bounded_diversity = bool(cfg.get("bounded_diversity", False))
        low, high = action_bounds(self.action_space, bool(cfg.get("normalize_actions", True)))
        self.register_buffer(
            "action_low", torch.as_tensor(low, dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "action_high", torch.as_tensor(high, dtype=torch.float32), persistent=False
        )
        # Whether forward_train runs the DVNs (False where the loss has no use for
        # them: use_diversity or use_dvn off). They exist either way (same state).
        self.train_dvn = bool(cfg.get("train_dvn", True))
        # Env copies the Eq. 6 ensemble drives in training, per K member copies.
        self.num_ensemble_envs = int(cfg.get("num_ensemble_envs", 0))
        if self.num_ensemble_envs < 0:
            raise ValueError(f"num_ensemble_envs={self.num_ensemble_envs} must be >= 0.")
        self.aggregation = cfg.get("aggregation", "average")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation={self.aggregation!r} is not one of {AGGREGATIONS}.")
        # How this module acts; see the module docstring. Not part of the state.
        self.policy_mode: Optional[Union[str, int]] = None

    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> List[str]:
        return ["dvn", "target_actor"]

    # ---- acting -------------------------------------------------------------

    def set_policy_mode(self, mode: Optional[Union[str, int]]) -> None:
        """``None`` (members route by row when exploring, the configured aggregation
        in inference), an aggregation name (``"ensemble"`` = ``"average"``) or a
        member index."""
        is_member = isinstance(mode, (int, np.integer)) and not isinstance(mode, bool)
        if not (mode is None or mode == ENSEMBLE_EVAL or mode in AGGREGATIONS or is_member):
            raise ValueError(
                f"policy mode {mode!r} is not None, one of {(ENSEMBLE_EVAL,) + AGGREGATIONS} or a member index."
            )
        if is_member and not 0 <= int(mode) < self.num_policies:
            raise ValueError(
                f"policy mode {mode!r}: member index must lie in [0, {self.num_policies})."
            )
        self.policy_mode = int(mode) if is_member else mode

    def set_selected_members(self, elite: int, median: int) -> None:
        """Members the "elite" and "median" aggregations use (Table 3)."""
        for name, k in (("elite", elite), ("median", median)):
            if not 0 <= int(k) < self.num_policies:
                raise ValueError(f"{name} member {k} is not in [0, {self.num_policies}).")
        self.elite_member.fill_(int(elite))
        self.median_member.fill_(int(median))

    def actor_means(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        """``(B, D)`` observations to ``(K, B, A)`` action means of all members."""
        net = self.target_actor if target else self.actor
        return net(obs.float())

    def executed(self, means: torch.Tensor) -> torch.Tensor:
        """Means as the env would execute them: clipped to the action bounds with
        ``bounded_diversity`` (Eq. 19 and Eq. 6 then measure executed actions), else as is."""
        if not self.bounded_diversity:
            return means
        return torch.maximum(torch.minimum(means, self.action_high), self.action_low)

    def critic_values(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` or ``(K, B, D)`` to ``(K, B)`` values of all K critics."""
        return self.critic(obs.float()).squeeze(-1)

    def dvn_values(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` to ``(K, B)`` diversity values of all K DVNs."""
        return self.dvn(obs.float()).squeeze(-1)

    def _routing(self, b: int, device) -> torch.Tensor:
        """Row j -> `behaviour_member` (cached per batch size: called every env step)."""
        key = (b, str(device))
        cache = self.__dict__.setdefault("_routing_cache", {})
        if key not in cache:
            cache[key] = behaviour_member(
                torch.arange(b, device=device), self.num_policies, self.num_ensemble_envs
            )
        return cache[key]

    def _ensemble_behaviour(self, means: torch.Tensor):
        """``(K, B, A)`` means -> the training ensemble's ``(B, A)`` mean and log-std.

        The mean is Eq. 6's average of the executed means (what the ensemble acts
        deterministically); the std is the members' geometric mean (the mean of their
        log-stds), so the ensemble explores as much as a member does and the ratios
        pi_k / pi_ensemble on its rows are near 1 while members agree.
        """
        mean = objectives.ensemble_average(self.executed(means))
        return mean, self.log_std.mean(dim=0).expand_as(mean)

    def _act(self, obs: torch.Tensor, mode, explore: bool = False) -> Dict[str, torch.Tensor]:
        obs = obs.float()
        b = obs.shape[0]
        k = self.num_policies
        if mode is None and self.num_ensemble_envs > 0:
            member = self._routing(b, obs.device)
            rows = torch.arange(b, device=obs.device)
            means = self.actor(obs)
            own = member < k
            ens_mean, ens_log_std = self._ensemble_behaviour(means)
            member_rows = member.clamp(max=k - 1)
            mean = torch.where(own[:, None], means[member_rows, rows], ens_mean)
            log_std = torch.where(own[:, None], self.log_std[member_rows], ens_log_std)
        elif mode is None:
            member = self._routing(b, obs.device)
            if b % k == 0:
                # Rows j, j+K, j+2K, ... belong to member j: one slice per member.
                x = obs.reshape(b // k, k, -1).transpose(0, 1)
                mean = self.actor(x).transpose(0, 1).reshape(b, -1)
            else:
                mean = self.actor(obs)[member, torch.arange(b, device=obs.device)]
            log_std = self.log_std[member]
        elif mode in ("median", "elite"):
            chosen = int((self.elite_member if mode == "elite" else self.median_member).item())
            return self._act(obs, chosen if chosen >= 0 else ENSEMBLE_EVAL, explore)
        elif mode == "voting":
            # Table 3's Voting: the member with the highest v_i(s) acts at s.
            member = self.critic_values(obs).argmax(dim=0)
            rows = torch.arange(b, device=obs.device)
            mean = self.actor(obs)[member, rows]
            log_std = self.log_std[member]
        elif mode in (ENSEMBLE_EVAL, "average"):
            # Eq. 6: average of K independent Gaussian samples (of the means when
            # deterministic), itself Gaussian with variance sum_k sigma_k^2 / K^2.
            means = self.actor(obs)
            mean = objectives.ensemble_average(self.executed(means))
            var = torch.exp(2.0 * self.log_std).sum(dim=0) / (k * k)
            log_std = (0.5 * torch.log(var)).expand_as(mean)
            member = torch.full((b,), -1, dtype=torch.long, device=obs.device)
            if explore and self.bounded_diversity:
                # Eq. 6 over executed actions: each member's sample clipped, then
                # averaged (no longer Gaussian, so the action is returned directly).
                samples = means + torch.exp(self.log_std)[:, None, :] * torch.randn_like(means)
                return {
                    Columns.ACTIONS: objectives.ensemble_average(self.executed(samples)),
                    Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], dim=-1),
                    MEMBER_INDEX_COLUMN: member,
                }
        else:
            mean = self.actor(obs)[mode]
            log_std = self.log_std[mode].expand_as(mean)
            member = torch.full((b,), mode, dtype=torch.long, device=obs.device)
        return {
            Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], dim=-1),
            MEMBER_INDEX_COLUMN: member,
        }

    def _act_any(self, obs, mode, explore: bool = False) -> Dict[str, torch.Tensor]:
        """`_act` on a batch ``(B, D)`` or on one observation ``(D,)`` (outputs unbatched
        again), as RLlib's own modules accept."""
        obs = torch.as_tensor(obs)
        if obs.dim() == 1:
            return {k: v[0] for k, v in self._act(obs[None], mode, explore).items()}
        return self._act(obs, mode, explore)

    @override(TorchRLModule)
    def _forward_exploration(self, batch: Dict[str, Any], **kwargs) -> Dict[str, Any]:
        with torch.no_grad():
            return self._act_any(batch[Columns.OBS], self.policy_mode, explore=True)

    @override(TorchRLModule)
    def _forward_inference(self, batch: Dict[str, Any], **kwargs) -> Dict[str, Any]:
        with torch.no_grad():
            mode = self.aggregation if self.policy_mode is None else self.policy_mode
            return self._act_any(batch[Columns.OBS], mode)

    @override(RLModule)
    def _forward(self, batch: Dict[str, Any], **kwargs) -> Dict[str, Any]:
        return self._act_any(
            batch[Columns.OBS], self.aggregation if self.policy_mode is None else self.policy_mode
        )

    @override(RLModule)
    def _forward_train(self, batch: Dict[str, Any], **kwargs) -> Dict[str, Any]:
        """All K actors and (``train_dvn``) DVNs on every row of the (shared) batch."""
        obs = batch[Columns.OBS].float()
        out = {MEANS: self.actor(obs), LOG_STD: self.log_std}
        if self.train_dvn:
            out[DVN_VALUES] = self.dvn(obs).squeeze(-1)
        return out

    # ---- ValueFunctionAPI -----------------------------------------------------

    @override(ValueFunctionAPI)
    def compute_values(
        self, batch: Dict[str, Any], embeddings: Optional[Any] = None
    ) -> torch.Tensor:
        """Behaviour-critic values: row i valued by the critic of the member that
        collected it (``MEMBER_INDEX_COLUMN``); rows the ensemble collected (index K)
        and, without that column, every row get the mean of all critics."""
        values = self.critic_values(batch[Columns.OBS])
        member = batch.get(MEMBER_INDEX_COLUMN)
        if member is None:
            return values.mean(dim=0)
        member = torch.as_tensor(member, device=values.device).long()
        return objectives.behaviour_values(values, member)
