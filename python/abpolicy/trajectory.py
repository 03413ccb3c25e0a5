"""A chunk on the robot's clock: control points + spline spec -> actions at any time, and CCR.

Timing model (DESIGN.md "Timing and CCR", the same as ``abp-client``'s ``trajectory.rs``): chunk index
``u = k`` is the action at ``t_obs + (k - P) / rate_hz``, where ``t_obs`` is the capture time of the
observation the chunk answers on the client's own clock (any monotonic clock, in seconds). At time ``t`` the
chunk is at ``u = P + (t - t_obs) * rate_hz``, a real number that is never rounded. Past the chunk's end a
trajectory holds its last action: it never extrapolates (:meth:`Trajectory.covers` says when it has run
out, so the caller can count starved ticks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import numpy.typing as npt

from ._native import (
    DEFAULT_LAST_POINT_WEIGHT,
    DEFAULT_N_FREE,
    Basis,
    CcrResult,
    Spline,
    ccr_refit,
)

#: Slack on ``u`` at the chunk's end (33 ns at 30 Hz), as in abp-client: a tick landing on the end by
#: rounding still counts as covered.
END_TOLERANCE_STEPS = 1e-6


@dataclass(frozen=True)
class ChunkTiming:
    """How a policy's chunks map onto time: the spline's degree and size, P, H and the control rate."""

    degree: int
    num_control_points: int
    history_steps: int
    horizon_steps: int
    control_rate_hz: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.control_rate_hz) and self.control_rate_hz > 0):
            raise ValueError(f"control_rate_hz must be finite and > 0, got {self.control_rate_hz}")
        if self.history_steps < 0 or self.horizon_steps < 1:
            raise ValueError(
                f"history_steps must be >= 0 and horizon_steps >= 1, got {self.history_steps}, {self.horizon_steps}"
            )

    @classmethod
    def from_spec(cls, spec: Any) -> "ChunkTiming":
        """The timing of a served policy: anything with ``spline.degree``, ``spline.num_control_points``,
        ``spline.history_steps``, ``spline.horizon_steps`` and ``control_rate_hz`` (the client's
        ``PolicySpec`` or the generated protobuf message)."""
        s = spec.spline
        return cls(
            int(s.degree),
            int(s.num_control_points),
            int(s.history_steps),
            int(s.horizon_steps),
            float(spec.control_rate_hz),
        )

    @property
    def chunk_len(self) -> int:
        """T = P + H, the number of actions a chunk spans."""
        return self.history_steps + self.horizon_steps

    @property
    def step_s(self) -> float:
        """Seconds between consecutive ``u``."""
        return 1.0 / self.control_rate_hz

    def basis(self) -> Basis:
        """The chunk's B-spline basis (domain ``[0, T - 1]``)."""
        return Basis.for_chunk(self.degree, self.num_control_points, self.chunk_len)


class Trajectory:
    """One chunk's spline placed on the client clock at the observation time ``t_obs`` (seconds)."""

    def __init__(
        self,
        control_points: npt.ArrayLike,
        timing: ChunkTiming,
        t_obs: float,
        *,
        ccr: CcrResult | None = None,
    ) -> None:
        """Wraps N x D control points (as ``predict`` returns them); raises ``SplineError`` for a wrong
        shape or a non-finite point, ``ValueError`` for a non-finite ``t_obs``."""
        if not np.isfinite(t_obs):
            raise ValueError(f"t_obs must be finite, got {t_obs}")
        self.timing = timing
        self.t_obs = float(t_obs)
        self.spline = Spline(timing.basis(), control_points)
        #: The CCR result that produced these control points (None if they are the prediction).
        self.ccr = ccr

    @property
    def control_points(self) -> np.ndarray:
        """The N x D control points (a copy)."""
        return self.spline.control_points

    @property
    def domain_end(self) -> float:
        """The last chunk position, T - 1."""
        return float(self.timing.chunk_len - 1)

    @property
    def t_end(self) -> float:
        """The client time of the chunk's last action."""
        return self.time_at(self.domain_end)

    def u_at(self, t: npt.ArrayLike) -> np.ndarray:
        """Chunk positions ``P + (t - t_obs) * rate`` of client times ``t`` (real-valued, unrounded)."""
        t = np.asarray(t, dtype=np.float64)
        return self.timing.history_steps + (t - self.t_obs) * self.timing.control_rate_hz

    def time_at(self, u: npt.ArrayLike) -> Any:
        """Client times of chunk positions ``u`` (the inverse of :meth:`u_at`)."""
        u = np.asarray(u, dtype=np.float64)
        t = self.t_obs + (u - self.timing.history_steps) * self.timing.step_s
        return float(t) if t.ndim == 0 else t

    def covers(self, t: npt.ArrayLike) -> Any:
        """Whether the chunk still has an action at time ``t`` (False once it has run out: starvation)."""
        covered = self.u_at(t) <= self.domain_end + END_TOLERANCE_STEPS
        return bool(covered) if np.ndim(covered) == 0 else covered

    def position(self, t: npt.ArrayLike) -> np.ndarray:
        """Actions at client times ``t``: shape ``t.shape + (D,)``; held at the chunk's ends, never extrapolated."""
        return self.spline(self.u_at(t))

    def velocity(self, t: npt.ArrayLike) -> np.ndarray:
        """Action velocities at ``t`` in units per second (zero where the position is held)."""
        return self._derivative(t, 1)

    def acceleration(self, t: npt.ArrayLike) -> np.ndarray:
        """Action accelerations at ``t`` in units per second² (zero where the position is held)."""
        return self._derivative(t, 2)

    def _derivative(self, t: npt.ArrayLike, order: int) -> np.ndarray:
        u = self.u_at(t)
        inside = (u >= 0.0) & (u <= self.domain_end)
        value = self.spline(u, order) * self.timing.control_rate_hz**order
        return np.where(inside[..., None], value, 0.0)

    def refit(
        self,
        times: npt.ArrayLike,
        executed: npt.ArrayLike,
        t_switch: float,
        *,
        n_free: int = DEFAULT_N_FREE,
        last_point_weight: float = DEFAULT_LAST_POINT_WEIGHT,
        refit_dims: Sequence[int] | None = None,
    ) -> "Trajectory":
        """CCR: the trajectory re-anchored to what the arm really executed before it takes over at
        ``t_switch``.

        ``executed[m]`` (M x D) is the action commanded at client time ``times[m]``; the samples whose chunk
        position lies in ``[0, u_sw)``, ``u_sw = u_at(t_switch)``, re-solve the first ``n_free`` control
        points of the ``refit_dims`` (all when None; pass the spec's ``refit_dims`` to keep e.g. a gripper
        as predicted). Raises ``SplineError`` when the window cannot determine the free points (too few
        samples) or a value is not finite; a caller then switches to the prediction unchanged, as
        abp-client does.
        """
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        executed = np.asarray(executed, dtype=np.float64)
        if executed.ndim != 2 or executed.shape[0] != times.shape[0]:
            raise ValueError(f"executed must be [len(times), D], got {executed.shape} for {times.shape[0]} times")
        u = self.u_at(times)
        u_switch = float(self.u_at(t_switch))
        window = (u >= 0.0) & (u < u_switch)
        result = ccr_refit(
            self.spline.basis,
            self.control_points,
            u[window],
            executed[window],
            n_free=n_free,
            last_point_weight=last_point_weight,
            refit_dims=None if refit_dims is None else list(refit_dims),
        )
        return Trajectory(result.control_points, self.timing, self.t_obs, ccr=result)

    def __repr__(self) -> str:
        return (
            f"Trajectory(t_obs={self.t_obs:.6f}, t_end={self.t_end:.6f}, dim={self.spline.dim},"
            f" refitted={self.ccr is not None})"
        )
