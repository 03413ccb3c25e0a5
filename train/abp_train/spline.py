"""Clamped uniform B-splines over a chunk, identical to `abp-spline` and to scipy's `make_lsq_spline`.

Conventions (DESIGN.md, "Spline conventions"): degree p (3), N control points, chunk domain u in [0, T-1]
with T = P + H; breakpoints ``linspace(0, T-1, N-p+1)``, each end knot repeated so that it has
multiplicity p+1. Control points are an N x D matrix (row = control point, column = action dimension).

The basis is evaluated here with the Cox-de Boor recursion in numpy so that training, export and tests do
not depend on scipy internals; the tests check it against scipy's ``BSpline`` and ``make_lsq_spline``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Cubic, the degree DESIGN.md fixes for ABPolicy chunks.
DEFAULT_DEGREE = 3
#: Default number of control points per chunk.
DEFAULT_NUM_CONTROL_POINTS = 8


def clamped_uniform_knots(degree: int, num_control_points: int, domain_end: float) -> np.ndarray:
    """The clamped uniform knot vector on [0, domain_end] (length N + p + 1).

    Raises ValueError when N <= p (no interior span) or the domain is empty.
    """
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    if num_control_points <= degree:
        raise ValueError(
            f"num_control_points ({num_control_points}) must exceed the degree ({degree})"
        )
    if not domain_end > 0.0:
        raise ValueError(f"domain_end must be > 0, got {domain_end}")
    breakpoints = np.linspace(0.0, float(domain_end), num_control_points - degree + 1)
    return np.concatenate(
        [np.zeros(degree), breakpoints, np.full(degree, float(domain_end))]
    )


def basis_matrix(knots: np.ndarray, degree: int, u: np.ndarray) -> np.ndarray:
    """Values of all N basis functions at each u (shape [len(u), N]), u clamped to the domain.

    Cox-de Boor recursion; at the right end of the domain the last basis function is 1, as in scipy.
    """
    knots = np.asarray(knots, dtype=np.float64)
    u = np.clip(np.asarray(u, dtype=np.float64).reshape(-1), knots[degree], knots[-degree - 1])
    n_ctrl = len(knots) - degree - 1
    # Span index s with knots[s] <= u < knots[s+1], restricted to [p, N-1] so u = end uses the last span.
    span = np.searchsorted(knots, u, side="right") - 1
    span = np.clip(span, degree, n_ctrl - 1)
    # Degree-0 values on the p+1 local functions, then raise the degree (de Boor's triangular scheme).
    local = np.zeros((len(u), degree + 1))
    local[:, 0] = 1.0
    left = np.zeros((len(u), degree + 1))
    right = np.zeros((len(u), degree + 1))
    for j in range(1, degree + 1):
        left[:, j] = u - knots[span + 1 - j]
        right[:, j] = knots[span + j] - u
        saved = np.zeros(len(u))
        for r in range(j):
            denom = right[:, r + 1] + left[:, j - r]
            temp = np.where(denom > 0.0, local[:, r] / np.where(denom > 0.0, denom, 1.0), 0.0)
            local[:, r] = saved + right[:, r + 1] * temp
            saved = left[:, j - r] * temp
        local[:, j] = saved
    out = np.zeros((len(u), n_ctrl))
    rows = np.arange(len(u))
    for r in range(degree + 1):
        out[rows, span - degree + r] = local[:, r]
    return out


@dataclass(frozen=True)
class ChunkSpline:
    """The basis of one chunk: degree, control points and the chunk length T (domain [0, T-1])."""

    degree: int
    num_control_points: int
    chunk_len: int
    knots: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.chunk_len < self.num_control_points:
            raise ValueError(
                f"chunk_len ({self.chunk_len}) must be >= num_control_points ({self.num_control_points})"
                " for a least-squares fit"
            )
        knots = clamped_uniform_knots(self.degree, self.num_control_points, self.chunk_len - 1)
        object.__setattr__(self, "knots", knots)

    @property
    def domain_end(self) -> float:
        """The last chunk index, T - 1."""
        return float(self.chunk_len - 1)

    def design_matrix(self, u: np.ndarray | None = None) -> np.ndarray:
        """Basis values at u (default: the integer samples 0..T-1), shape [len(u), N]."""
        if u is None:
            u = np.arange(self.chunk_len, dtype=np.float64)
        return basis_matrix(self.knots, self.degree, u)

    def evaluate(self, control_points: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Spline values [..., len(u), D] for control points [..., N, D]."""
        return np.einsum("un,...nd->...ud", self.design_matrix(u), control_points)


class ChunkFitter:
    """Batched least-squares fit of sampled chunks [..., T, D] to control points [..., N, D].

    The pseudo-inverse of the T x N design matrix on u = 0..T-1 is computed once; each fit is then one
    matrix product, the same solution scipy's ``make_lsq_spline`` gives (full column rank for T >= N).
    """

    def __init__(self, spline: ChunkSpline) -> None:
        self.spline = spline
        self.design = spline.design_matrix()
        self.pinv = np.linalg.pinv(self.design)

    def fit(self, chunks: np.ndarray) -> np.ndarray:
        """Control points [..., N, D] of the least-squares fit of chunks [..., T, D]."""
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim < 2 or chunks.shape[-2] != self.spline.chunk_len:
            raise ValueError(
                f"chunks must have shape [..., {self.spline.chunk_len}, D], got {chunks.shape}"
            )
        return np.einsum("nt,...td->...nd", self.pinv, chunks)
