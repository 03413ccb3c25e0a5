"""Timing of the Python reference for the criterion benchmark in spline.rs (same sizes).

Run from the repository root:  train/.venv/bin/python spline/benches/python_reference.py
- fit: scipy.interpolate.make_lsq_spline on a T = 40 x D = 7 chunk, N = 8 control points;
- CCR: a pure numpy/scipy refit like the paper's code: design matrix of the executed positions,
  then numpy.linalg.lstsq on the free points with the penalty row sqrt(w) e_last, per call.
Prints the median of timeit repeats in µs per call.
"""

import timeit

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

T, N, D, DEGREE, N_FREE, WEIGHT = 40, 8, 7, 3, 4, 0.05
REPEATS, NUMBER = 15, 200

x = np.arange(T, dtype=float)
knots = np.concatenate(
    [np.zeros(DEGREE), np.linspace(0, T - 1, N - DEGREE + 1), np.full(DEGREE, T - 1.0)]
)
chunk = np.sin(0.11 * x[:, None] + np.arange(D)[None, :])
predicted = make_lsq_spline(x, chunk, knots, k=DEGREE).c


def ccr(us, history):
    design = BSpline.design_matrix(us, knots, DEGREE).toarray()
    target = history - design[:, N_FREE:] @ predicted[N_FREE:]
    a = np.vstack([design[:, :N_FREE], np.sqrt(WEIGHT) * np.eye(N_FREE)[-1:]])
    b = np.vstack([target, np.sqrt(WEIGHT) * predicted[N_FREE - 1 : N_FREE]])
    free, *_ = np.linalg.lstsq(a, b, rcond=None)
    out = predicted.copy()
    out[:N_FREE] = free
    return out


def median_us(fn):
    runs = timeit.repeat(fn, repeat=REPEATS, number=NUMBER)
    return float(np.median(runs)) / NUMBER * 1e6


print(f"fit make_lsq_spline T={T} N={N} D={D}: {median_us(lambda: make_lsq_spline(x, chunk, knots, k=DEGREE)):.1f} us")
for count in (8, 12, 16, 20):
    u_sw = 8.0 + 2.6
    us = u_sw * np.arange(count) / count
    history = 0.05 * np.arange(count)[:, None] - 0.2 * np.arange(D)[None, :]
    print(f"ccr numpy lstsq M={count}: {median_us(lambda: ccr(us, history)):.1f} us")
