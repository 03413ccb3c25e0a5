"""The chunk spline of training targets: ``abpolicy``'s basis and fit, i.e. the Rust ``abp-spline``.

Conventions (DESIGN.md, "Spline conventions"): degree p (3), N control points, chunk domain u in [0, T-1]
with T = P + H; breakpoints ``linspace(0, T-1, N-p+1)``, each end knot repeated so that it has
multiplicity p+1. Control points are an N x D matrix (row = control point, column = action dimension).

Training targets, the exported package and the robot runtime share one implementation: this module only
adapts :mod:`abpolicy` (built from ``python/``, installed into the venv by ``make wheel``) to the
``ChunkSpline``/``ChunkFitter`` names ``train/`` uses. The numpy reference it replaced lives in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import abpolicy
import numpy as np

#: Cubic, the degree DESIGN.md fixes for ABPolicy chunks.
DEFAULT_DEGREE = abpolicy.DEFAULT_DEGREE
#: Default number of control points per chunk.
DEFAULT_NUM_CONTROL_POINTS = 8


@dataclass(frozen=True)
class ChunkSpline:
    """The basis of one chunk: degree, control points and the chunk length T (domain [0, T-1])."""

    degree: int
    num_control_points: int
    chunk_len: int
    basis: abpolicy.Basis = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.chunk_len < self.num_control_points:
            raise ValueError(
                f"chunk_len ({self.chunk_len}) must be >= num_control_points ({self.num_control_points})"
                " for a least-squares fit"
            )
        basis = abpolicy.Basis.for_chunk(self.degree, self.num_control_points, self.chunk_len)
        object.__setattr__(self, "basis", basis)

    @property
    def knots(self) -> np.ndarray:
        """The clamped uniform knot vector (N + p + 1 values)."""
        return self.basis.knots

    @property
    def domain_end(self) -> float:
        """The last chunk index, T - 1."""
        return float(self.chunk_len - 1)

    def design_matrix(self, u: np.ndarray | None = None) -> np.ndarray:
        """Basis values at u (default: the integer samples 0..T-1), shape [len(u), N]; u is clamped."""
        if u is None:
            u = np.arange(self.chunk_len, dtype=np.float64)
        return self.basis.evaluate(np.asarray(u, dtype=np.float64).reshape(-1))

    def evaluate(self, control_points: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Spline values [..., len(u), D] for control points [..., N, D]."""
        return np.einsum("un,...nd->...ud", self.design_matrix(u), control_points)


class ChunkFitter:
    """Batched least-squares fit of sampled chunks [..., T, D] to control points [..., N, D].

    The solve is ``abpolicy.ChunkFitter`` (abp-spline's precomputed pseudo-inverse): the same solution as
    scipy's ``make_lsq_spline`` on u = 0..T-1, and the same numbers the runtime would fit.
    """

    def __init__(self, spline: ChunkSpline) -> None:
        self.spline = spline
        self._native = abpolicy.ChunkFitter(spline.basis, spline.chunk_len)

    def fit(self, chunks: np.ndarray) -> np.ndarray:
        """Control points [..., N, D] of the least-squares fit of chunks [..., T, D].

        Raises ``abpolicy.SplineError`` (a ValueError) for a wrong shape or a non-finite value.
        """
        return self._native.fit(chunks)
