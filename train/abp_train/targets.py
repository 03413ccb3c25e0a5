"""BiAP training targets and observation windows, with edge padding at episode ends.

For every step t of an episode the target chunk is the actions at steps [t-P, t+H) (T = P + H samples;
chunk index u = k is the action at step t + k - P, so u = P is the current step), where indices before
the first step repeat the first action and indices past the last step repeat the last action. The chunk
is fitted to N control points with the ``abp-spline`` knots (:mod:`abp_train.spline`).

The observation at step t is the state history [t-S+1, t] (oldest first, the first state repeated
before the episode start: never zeros), the extras at step t and the camera frames at step t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spline import ChunkFitter, ChunkSpline

#: Default number of history steps in a chunk (P).
DEFAULT_HISTORY_STEPS = 8
#: Default number of future steps in a chunk (H).
DEFAULT_HORIZON_STEPS = 32
#: Default number of states in the observation history.
DEFAULT_STATE_HISTORY = 8
#: Narrowest min-max range kept per dimension; narrower ranges (constant dimensions) are widened
#: symmetrically to this so that normalization never divides by zero (units of the dimension).
MIN_NORMALIZATION_RANGE = 1e-3


def chunk_indices(t: np.ndarray | int, history_steps: int, horizon_steps: int, episode_len: int) -> np.ndarray:
    """Step indices [..., P + H] of the chunks at steps t, clipped to [0, episode_len - 1] (edge padding)."""
    t = np.asarray(t, dtype=np.int64)
    offsets = np.arange(-history_steps, horizon_steps, dtype=np.int64)
    return np.clip(t[..., None] + offsets, 0, episode_len - 1)


def history_indices(t: np.ndarray | int, state_history: int) -> np.ndarray:
    """Step indices [..., S] of the state history at steps t (oldest first), clipped at 0."""
    t = np.asarray(t, dtype=np.int64)
    offsets = np.arange(-state_history + 1, 1, dtype=np.int64)
    return np.clip(t[..., None] + offsets, 0, None)


def action_chunks(actions: np.ndarray, history_steps: int, horizon_steps: int) -> np.ndarray:
    """All chunks [T_ep, P + H, D] of one episode's actions [T_ep, D], edge-padded."""
    steps = np.arange(len(actions))
    return actions[chunk_indices(steps, history_steps, horizon_steps, len(actions))]


def biap_targets(actions: np.ndarray, fitter: ChunkFitter, history_steps: int, horizon_steps: int) -> np.ndarray:
    """Control points [T_ep, N, D] fitted to every step's chunk of one episode."""
    if history_steps + horizon_steps != fitter.spline.chunk_len:
        raise ValueError(
            f"P + H = {history_steps + horizon_steps} does not match the fitter's chunk length"
            f" {fitter.spline.chunk_len}"
        )
    return fitter.fit(action_chunks(actions, history_steps, horizon_steps))


@dataclass(frozen=True)
class MinMax:
    """Per-dimension min-max normalization to [-1, 1] (DESIGN.md "Model package" ``normalization``)."""

    low: np.ndarray
    high: np.ndarray

    @staticmethod
    def from_data(data: np.ndarray, min_range: float = MIN_NORMALIZATION_RANGE) -> "MinMax":
        """Stats over the rows of data [rows, dim]; ranges narrower than min_range are widened around their middle."""
        data = np.asarray(data, dtype=np.float64)
        low, high = data.min(axis=0), data.max(axis=0)
        mid = 0.5 * (low + high)
        narrow = (high - low) < min_range
        low = np.where(narrow, mid - 0.5 * min_range, low)
        high = np.where(narrow, mid + 0.5 * min_range, high)
        return MinMax(low, high)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Map [low, high] to [-1, 1] along the last axis."""
        return 2.0 * (np.asarray(x) - self.low) / (self.high - self.low) - 1.0

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        """Map [-1, 1] back to [low, high] along the last axis."""
        return (np.asarray(y) + 1.0) * 0.5 * (self.high - self.low) + self.low


def make_spline(num_control_points: int, history_steps: int, horizon_steps: int, degree: int = 3) -> ChunkSpline:
    """The chunk spline for P history and H future steps."""
    return ChunkSpline(degree, num_control_points, history_steps + horizon_steps)
