"""Learner connector piece: DEPO's advantages on the shared batch (docs/design.md §1, steps 2-5).

Runs once per training iteration, before the SGD epochs, on the batch of all
members' episodes (the shared batch, Sec. 3.2), after
``AddOneTsToEpisodesAndTruncate`` has added one bootstrap row to every chunk:

- task advantages ``A_{pi_i}`` (Eq. 10): GAE(gamma, lambda) of every trajectory
  with the critic of the member i that collected it, value targets
  ``A + v_i(s)``; standardised over the shared batch;
- diversity rewards ``r_d^(k)(s)`` (Eq. 19) of every member k on every row,
  against the delayed-update targets (Eq. 21), or the current members when the
  delayed update is off; with ``bounded_diversity`` on means clipped to the
  executed action bounds;
- with ``kl_reference="own"`` or ``kl_adaptation="own_step"``, every member's
  action distribution on every row before this iteration's update (pi_k_old of
  the KL trust region, or of the step KL that adapts the coefficient);
- diversity advantages: GAE over ``r_d^(k)`` with member k's DVN values
  (Sec. 3.5), or the discounted diversity return without DVN; standardised per
  member.

Ablations (Sec. 4.4) change only what they name: without data sharing each
member's advantages are standardised over its own rows; value replay replaces
``A_{pi_i}`` by ``A_{pi_k}`` from member k's own critic on every row (an
``(N, K)`` advantage column); bootstrap masks draw each member's random subset
of rows (Osband et al. 2016).
"""

from typing import Any, Dict, List, Optional

import numpy as np
import torch
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.annotations import override

from rllib_depo import objectives
from rllib_depo.names import (
    BOOTSTRAP_MASK,
    DIV_ADVANTAGES,
    DIV_REWARDS,
    DIV_VALUE_TARGETS,
    MEMBER_INDEX_COLUMN,
    MEMBER_SPREAD_COLUMN,
    OLD_LOG_STD,
    OLD_MEANS,
    OUT_OF_BOUNDS_COLUMN,
)


def _kinds(x: torch.Tensor) -> str:
    """Which non-finite values ``x`` holds: "inf", "-inf", "NaN", joined by "/"."""
    found = [
        name
        for name, hit in (
            ("inf", x == float("inf")),
            ("-inf", x == float("-inf")),
            ("NaN", torch.isnan(x)),
        )
        if bool(hit.any())
    ]
    return "/".join(found)


def check_finite_inputs(
    obs: torch.Tensor,
    rewards: torch.Tensor,
    member: torch.Tensor,
    episodes=None,
    num_policies: Optional[int] = None,
) -> None:
    """Raises a ValueError naming the member and the quantity if a reward or observation is inf/NaN.

    One inf or NaN reward makes the GAE of its whole trajectory non-finite, and
    through advantage standardisation over the shared batch every member's
    update; the learner would then skip every update. DEPO stops instead,
    before the update, so the weights are never touched. With ``episodes`` the
    message also gives the first bad timestep and its episode.
    """
    for name, values in (("rewards", rewards), ("observations", obs)):
        if bool(torch.isfinite(values).all()):
            continue
        bad_rows = ~torch.isfinite(values.reshape(values.shape[0], -1)).all(dim=1)
        parts = []
        for k in torch.unique(member[bad_rows]).tolist():
            rows = bad_rows & (member == k)
            who = "the Eq. 6 ensemble" if k == num_policies else f"member {k}"
            parts.append(
                f"{who}'s {name} contain {_kinds(values[rows])} at {int(rows.sum())} of its "
                f"{int((member == k).sum())} rows"
            )
        where = _first_bad_step(name, episodes)
        raise ValueError(
            f"DEPO stopped before the update: {'; '.join(parts)} in this iteration's batch{where}. "
            f"A non-finite {name[:-1]} makes the advantages of every member NaN (they share the "
            "batch), so no update was made and the weights are unchanged. Fix the env (e.g. bound "
            "the reward with gymnasium.wrappers.ClipReward / TransformReward, or end the episode "
            "before the simulation diverges)."
        )


def _first_bad_step(name: str, episodes) -> str:
    """`` (first at timestep t of episode <id>)`` for the first non-finite value, or "".

    t counts the episode's actions from 0: reward t follows action t; observation t precedes it.
    """
    for ep in episodes or []:
        try:
            values = ep.get_rewards() if name == "rewards" else ep.get_observations()
            values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        except Exception:  # Not a plain single-agent episode: no location.
            return ""
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            return f" (first at timestep {int(ep.t_started + bad[0])} of episode {ep.id_})"
    return ""


class DEPOAdvantages(ConnectorV2):
    """Adds ``advantages``, ``value_targets`` and the ``(N, K)`` diversity columns."""

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        gamma: float,
        lambda_: float,
        use_diversity: bool = True,
        use_dvn: bool = True,
        use_delayed_update: bool = True,
        normalize_advantages: bool = True,
        use_data_sharing: bool = True,
        use_value_replay: bool = False,
        bootstrap_mask_prob: float = 0.0,
        old_distribution: bool = False,
    ):
        super().__init__(input_observation_space, input_action_space)
        self.gamma = gamma
        self.lambda_ = lambda_
        self.use_diversity = use_diversity
        self.use_dvn = use_dvn
        self.use_delayed_update = use_delayed_update
        self.normalize_advantages = normalize_advantages
        self.use_data_sharing = use_data_sharing
        self.use_value_replay = use_value_replay
        self.bootstrap_mask_prob = bootstrap_mask_prob
        # pi_k_old on every row: for kl_reference="own" or kl_adaptation="own_step".
        self.old_distribution = old_distribution

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module,
        batch: Dict[str, Any],
        episodes: List[Any],
        explore: Optional[bool] = None,
        shared_data: Optional[dict] = None,
        **kwargs,
    ) -> Any:
        if DEFAULT_MODULE_ID not in batch:
            return batch
        module = rl_module[DEFAULT_MODULE_ID]
        module = module.unwrapped() if hasattr(module, "unwrapped") else module
        columns = batch[DEFAULT_MODULE_ID]
        device = next(module.parameters()).device
        with torch.no_grad():
            columns.update(self.compute(module, columns, device, episodes=episodes))
        return batch

    def compute(
        self, module, columns: Dict[str, Any], device, episodes=None
    ) -> Dict[str, torch.Tensor]:
        """The new columns for one module's batch (tensors on ``device``).

        Raises a ValueError before any advantage is computed when a reward or an
        observation is inf or NaN (see `check_finite_inputs`).
        """

        def col(name, dtype=torch.float32):
            return torch.as_tensor(columns[name], device=device).to(dtype)

        obs = col(Columns.OBS)
        rewards = col(Columns.REWARDS)
        terminateds = col(Columns.TERMINATEDS)
        truncateds = col(Columns.TRUNCATEDS)
        member = col(MEMBER_INDEX_COLUMN, torch.long)
        check_finite_inputs(obs, rewards, member, episodes, module.num_policies)
        if Columns.LOSS_MASK in columns:
            mask = col(Columns.LOSS_MASK, torch.bool)
        else:
            mask = torch.ones_like(rewards, dtype=torch.bool)
        rows = torch.arange(obs.shape[0], device=device)
        k = module.num_policies
        # (N, K): rows whose statistics member k's advantages are standardised over.
        own = member[:, None] == torch.arange(k, device=device)[None, :]
        stats_mask = (
            (mask[:, None] & own) if not self.use_data_sharing else mask[:, None].expand(-1, k)
        )

        # Task advantages with the behaviour critic (Eq. 10's A_{pi_i}); on the rows
        # the Eq. 6 ensemble collected (num_ensemble_envs), the mean of all critics.
        critic_values = module.critic_values(obs)  # (K, N)
        behaviour_values = objectives.behaviour_values(critic_values, member)
        adv = objectives.gae(
            rewards, behaviour_values, terminateds, truncateds, self.gamma, self.lambda_
        )
        out = {Postprocessing.VALUE_TARGETS: adv + behaviour_values}
        if self.use_value_replay:
            # Value replay: A_{pi_k} from member k's own critic on every row, (N, K).
            adv = objectives.gae(
                rewards[:, None],
                critic_values.transpose(0, 1),
                terminateds,
                truncateds,
                self.gamma,
                self.lambda_,
            )
        if self.normalize_advantages:
            if adv.dim() == 1 and self.use_data_sharing:
                adv = objectives.masked_standardize(adv, mask)
            else:
                per_member = adv[:, None].expand(-1, k) if adv.dim() == 1 else adv
                standardized = objectives.masked_standardize(per_member, stats_mask)
                # Without sharing, each row is standardised with its collector's stats.
                adv = standardized if adv.dim() == 2 else standardized[rows, member]
        out[Postprocessing.ADVANTAGES] = adv
        if self.bootstrap_mask_prob > 0.0:
            out[BOOTSTRAP_MASK] = (
                torch.rand(obs.shape[0], k, device=device) < self.bootstrap_mask_prob
            )
        means = module.actor_means(obs)  # (K, N, A)
        out[MEMBER_SPREAD_COLUMN] = objectives.diversity_reward(means, means).transpose(0, 1)
        outside = (means < module.action_low) | (means > module.action_high)
        out[OUT_OF_BOUNDS_COLUMN] = outside.float().mean(dim=-1).transpose(0, 1)
        if self.old_distribution:
            # pi_k_old on every row, fixed for this iteration's epochs.
            out[OLD_MEANS] = means.transpose(0, 1).contiguous()
            out[OLD_LOG_STD] = (
                module.log_std.detach()[None].expand(obs.shape[0], -1, -1).contiguous()
            )
        if not self.use_diversity:
            return out

        # Diversity reward of every member on every row (Eq. 19, targets Eq. 21),
        # on executed (clipped) means with bounded_diversity.
        targets = module.actor_means(obs, target=True) if self.use_delayed_update else means
        div_rewards = objectives.diversity_reward(
            module.executed(means), module.executed(targets)
        ).transpose(0, 1)
        if self.use_dvn:
            div_values = module.dvn_values(obs).transpose(0, 1)  # (N, K)
            div_adv = objectives.gae(
                div_rewards, div_values, terminateds, truncateds, self.gamma, self.lambda_
            )
            out[DIV_VALUE_TARGETS] = div_adv + div_values
        else:
            # Without DVN: the discounted diversity return is the advantage.
            zeros = torch.zeros_like(div_rewards)
            div_adv = objectives.gae(div_rewards, zeros, terminateds, truncateds, self.gamma, 1.0)
            out[DIV_VALUE_TARGETS] = div_adv
        out[DIV_REWARDS] = div_rewards
        out[DIV_ADVANTAGES] = (
            objectives.masked_standardize(div_adv, stats_mask)
            if self.normalize_advantages
            else div_adv
        )
        return out
