"""Return-based reward scaling (``return_scaling=True``): a learner connector piece.

Not in the DEPO paper. The MuJoCo practice of PPO implementations (OpenAI
baselines' ``VecNormalize``, Stable-Baselines3's ``VecNormalize(norm_reward=True)``,
CleanRL's ``gymnasium.wrappers.NormalizeReward``; studied by Engstrom et al. 2020,
"Implementation Matters in Deep RL", Sec. 3): every reward is divided by the running
standard deviation of the discounted return and clipped,

    R_t = r_t + gamma R_{t-1}   (R = 0 at an episode's start)
    r'_t = clip(r_t / sqrt(Var[R] + 1e-8), -10, 10)

so that critics regress returns of order one whatever the env's reward scale. Only
what the learner trains on changes: env runners, their episode returns and every
evaluation see the env's own rewards.

The piece runs in the learner connector right before the advantages (DEPO's
`DEPOAdvantages`, RLlib's ``GeneralAdvantageEstimation`` for PPO), once per
training iteration, on the batch's episode chunks. Where the implementations above
update the statistics after every env step, this piece updates them with the whole
batch's R_t first (Chan et al.'s parallel mean/variance merge), then scales the batch:
one scale per iteration. R carries over from an episode's chunk in one iteration to
its next chunk in the next (state kept per episode), as the env-side wrappers carry
it. The statistics and the carried returns are learner state, checkpointed
(`ReturnScalingLearnerMixin`): a restored run scales as an uninterrupted one would.
"""

from typing import Any, Dict, List, Optional

import numpy as np
import torch
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import Learner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import StateDict

from rllib_depo.names import RETURN_SCALE, RETURN_SCALING_STATE_KEY

# The reward bound after scaling (SB3's VecNormalize clip_reward, CleanRL's clip).
REWARD_CLIP = 10.0
EPSILON = 1e-8
# Prior count of the running statistics (gymnasium's and SB3's RunningMeanStd).
PRIOR_COUNT = 1e-4


def discounted_returns(rewards: np.ndarray, gamma: float, start: float = 0.0) -> np.ndarray:
    """R_t = r_t + gamma R_{t-1} over one episode chunk, R_{-1} = ``start``."""
    out = np.empty(len(rewards), dtype=np.float64)
    carried = float(start)
    for t, r in enumerate(rewards):
        carried = float(r) + gamma * carried
        out[t] = carried
    return out


def merge_moments(count: float, mean: float, var: float, values: np.ndarray):
    """``(count, mean, var)`` after adding ``values`` (Chan et al. 1979's merge of two
    populations' means and variances, as gymnasium's RunningMeanStd does)."""
    n = values.size
    if n == 0:
        return count, mean, var
    batch_mean, batch_var = float(values.mean()), float(values.var())
    total = count + n
    delta = batch_mean - mean
    m2 = var * count + batch_var * n + delta * delta * count * n / total
    return total, mean + delta * n / total, m2 / total


def _base_id(episode_id: str) -> str:
    """The episode's own id: RLlib's ``AddOneTsToEpisodesAndTruncate`` appends "_<i>"
    (its position in this batch) to every chunk's id."""
    return episode_id.rsplit("_", 1)[0] if "_" in episode_id else episode_id


class ReturnScaling(ConnectorV2):
    """Divides ``rewards`` by the running std of the discounted return (module docstring)."""

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        gamma: float,
        clip: float = REWARD_CLIP,
    ):
        super().__init__(input_observation_space, input_action_space)
        self.gamma = float(gamma)
        self.clip = float(clip)
        self.count, self.mean, self.var = PRIOR_COUNT, 0.0, 1.0
        # Episode id -> R at the end of its latest chunk, for episodes not yet done.
        self.returns: Dict[str, float] = {}

    @property
    def scale(self) -> float:
        """The divisor of this iteration's rewards, sqrt(Var[R] + 1e-8)."""
        return float(np.sqrt(self.var + EPSILON))

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch: Dict[str, Any], episodes: List[Any], **kwargs) -> Any:
        if DEFAULT_MODULE_ID not in batch:
            return batch
        columns = batch[DEFAULT_MODULE_ID]
        chunks = list(self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False))
        columns[Columns.REWARDS] = self.scale_rewards(
            columns[Columns.REWARDS],
            columns[Columns.LOSS_MASK],
            [(_base_id(e.id_), len(e), bool(e.is_terminated)) for e in chunks],
        )
        return batch

    def scale_rewards(self, rewards, loss_mask, chunks) -> Any:
        """Updates the statistics with this batch's discounted returns and returns the
        scaled rewards (same type, dtype and device as ``rewards``).

        ``chunks``: ``(episode id, rows, terminated)`` per episode chunk in batch
        order; each chunk's last row is the bootstrap row RLlib adds (loss mask
        False, reward 0), which enters neither R nor the statistics.
        """
        r = np.asarray(
            rewards.detach().cpu().numpy() if torch.is_tensor(rewards) else rewards,
            dtype=np.float64,
        ).reshape(-1)
        mask = np.asarray(
            loss_mask.detach().cpu().numpy() if torch.is_tensor(loss_mask) else loss_mask,
            dtype=bool,
        ).reshape(-1)
        if not np.isfinite(r).all():
            # Left as they are: the advantages piece stops with its own error (DEPO's
            # names the member), and the statistics are not poisoned.
            return rewards
        if sum(n for _, n, _ in chunks) != r.size:
            raise ValueError(
                f"return_scaling: the batch has {r.size} reward rows but its episode chunks "
                f"{sum(n for _, n, _ in chunks)}; it expects RLlib's default learner pipeline "
                "(one row per timestep, one bootstrap row per chunk, no zero-padding)."
            )
        values, carried, start = [], {}, 0
        for episode_id, n, terminated in chunks:
            rows = slice(start, start + n)
            real = mask[rows]
            returns = discounted_returns(
                r[rows][real], self.gamma, self.returns.get(episode_id, 0.0)
            )
            values.append(returns)
            if not terminated and returns.size:
                carried[episode_id] = float(returns[-1])
            start += n
        # Episodes that ended (or were cut by a time limit and never continue) drop out.
        self.returns = carried
        self.count, self.mean, self.var = merge_moments(
            self.count, self.mean, self.var, np.concatenate(values) if values else np.zeros(0)
        )
        scaled = np.clip(r / self.scale, -self.clip, self.clip)
        if torch.is_tensor(rewards):
            return torch.as_tensor(scaled, dtype=rewards.dtype, device=rewards.device).reshape(
                rewards.shape
            )
        return scaled.astype(np.asarray(rewards).dtype).reshape(np.shape(rewards))

    @override(ConnectorV2)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> StateDict:
        return {
            "count": self.count,
            "mean": self.mean,
            "var": self.var,
            "returns": dict(self.returns),
        }

    @override(ConnectorV2)
    def set_state(self, state: StateDict) -> None:
        self.count = float(state["count"])
        self.mean = float(state["mean"])
        self.var = float(state["var"])
        self.returns = {str(k): float(v) for k, v in state["returns"].items()}


class ReturnScalingLearnerMixin:
    """A learner that can put `ReturnScaling` before its advantages piece; the piece's
    statistics are checkpointed with the learner, and the current scale is logged as
    ``return_scale``. For DEPO's learner (where ``return_scaling`` is on) and for PPO's
    (`rllib_depo.baselines.ReturnScalingPPOTorchLearner`, always)."""

    def _insert_return_scaling(self, before) -> None:
        if self._learner_connector is not None:
            self._learner_connector.insert_before(before, ReturnScaling(gamma=self.config.gamma))

    def _return_scaling_piece(self) -> Optional[ReturnScaling]:
        if self._learner_connector is None:
            return None
        for piece in self._learner_connector.connectors:
            if isinstance(piece, ReturnScaling):
                return piece
        return None

    @override(Learner)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> StateDict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        piece = self._return_scaling_piece()
        if piece is not None:
            state[RETURN_SCALING_STATE_KEY] = piece.get_state()
        return state

    @override(Learner)
    def set_state(self, state: StateDict) -> None:
        super().set_state(state)
        piece = self._return_scaling_piece()
        if piece is not None and RETURN_SCALING_STATE_KEY in state:
            piece.set_state(state[RETURN_SCALING_STATE_KEY])

    @override(Learner)
    def after_gradient_based_update(self, *, timesteps: Dict[str, Any]) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        piece = self._return_scaling_piece()
        if piece is not None:
            self.metrics.log_value((DEFAULT_MODULE_ID, RETURN_SCALE), piece.scale, window=1)
