"""Independent numpy/scipy references the tests compare the native module with."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import BSpline


def reference_ccr(knots, degree, predicted, u, executed, n_free, weight, refit_dims):
    """argmin_c ||B_free c - (x - B_fixed c_pred,fixed)||^2 + w (c_last_free - c_pred,last_free)^2.

    Solved as the stacked least-squares problem [B_free; sqrt(w) e^T] c = [x - B_fixed c_fixed; sqrt(w) c_pred]
    with numpy's SVD-based lstsq, the design matrix from scipy.
    """
    design = BSpline.design_matrix(u, knots, degree).toarray()
    free, fixed = design[:, :n_free], design[:, n_free:]
    out = predicted.copy()
    e = np.zeros(n_free)
    e[-1] = np.sqrt(weight)
    a = np.vstack([free, e])
    for d in refit_dims:
        b = np.r_[executed[:, d] - fixed @ predicted[n_free:, d], np.sqrt(weight) * predicted[n_free - 1, d]]
        out[:n_free, d] = np.linalg.lstsq(a, b, rcond=None)[0]
    return out


def knots_for(degree: int, n: int, domain_end: float) -> np.ndarray:
    """DESIGN.md's clamped uniform knot vector, built independently of the code under test."""
    return np.r_[[0.0] * degree, np.linspace(0.0, domain_end, n - degree + 1), [domain_end] * degree]
