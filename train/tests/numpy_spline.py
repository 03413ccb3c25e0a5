"""The numpy Cox-de Boor basis train/ used before it fitted through abpolicy: kept as a reference only.

The tests check that abpolicy (the Rust abp-spline) gives the targets this implementation gave, so moving
training onto the shared implementation did not move a single training target.
"""

from __future__ import annotations

import numpy as np


def clamped_uniform_knots(degree: int, num_control_points: int, domain_end: float) -> np.ndarray:
    """The clamped uniform knot vector on [0, domain_end] (length N + p + 1)."""
    breakpoints = np.linspace(0.0, float(domain_end), num_control_points - degree + 1)
    return np.concatenate([np.zeros(degree), breakpoints, np.full(degree, float(domain_end))])


def basis_matrix(knots: np.ndarray, degree: int, u: np.ndarray) -> np.ndarray:
    """Values of all N basis functions at each u (shape [len(u), N]), u clamped to the domain."""
    knots = np.asarray(knots, dtype=np.float64)
    u = np.clip(np.asarray(u, dtype=np.float64).reshape(-1), knots[degree], knots[-degree - 1])
    n_ctrl = len(knots) - degree - 1
    span = np.clip(np.searchsorted(knots, u, side="right") - 1, degree, n_ctrl - 1)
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


def fit(knots: np.ndarray, degree: int, chunks: np.ndarray) -> np.ndarray:
    """Control points [..., N, D] of chunks [..., T, D] through the pseudo-inverse of the design matrix."""
    design = basis_matrix(knots, degree, np.arange(chunks.shape[-2], dtype=np.float64))
    return np.einsum("nt,...td->...nd", np.linalg.pinv(design), chunks)
