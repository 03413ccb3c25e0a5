"""Calls per second from Python: abpolicy (the Rust abp-spline) against scipy and numpy.

Each row times one operation on the DESIGN.md chunk (p = 3, N = 8, T = 40, D = 14 joints of two arms):
the fit of one chunk and of a training batch, CCR of one chunk against a 12-sample history, and the
evaluation of a chunk at its 40 steps. The references are what a Python user would write without the
package: scipy's ``make_lsq_spline`` / ``BSpline`` and numpy (pseudo-inverse product; CCR as the stacked
least-squares problem of the paper's objective, with scipy's design matrix). Medians over ``--repeats``
rounds of ``--seconds`` each; the table goes to stdout (``--json FILE`` for the numbers).

    python python/bench/bench_spline.py [--seconds 0.2] [--repeats 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import timeit
from typing import Callable

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

import abpolicy

DEGREE, N, T, D, HISTORY, BATCH = 3, 8, 40, 14, 12, 256


def knots() -> np.ndarray:
    """DESIGN.md's knot vector, built independently of the package."""
    return np.r_[[0.0] * DEGREE, np.linspace(0.0, T - 1.0, N - DEGREE + 1), [T - 1.0] * DEGREE]


def numpy_ccr(k, predicted, u, executed, n_free=4, weight=0.05):
    """The paper's CCR objective as numpy least squares (what train/'s tests use as the reference)."""
    design = BSpline.design_matrix(u, k, DEGREE).toarray()
    free, fixed = design[:, :n_free], design[:, n_free:]
    e = np.zeros(n_free)
    e[-1] = np.sqrt(weight)
    rhs = executed - fixed @ predicted[n_free:]
    rhs = np.vstack([rhs, np.sqrt(weight) * predicted[n_free - 1]])
    out = predicted.copy()
    out[:n_free] = np.linalg.lstsq(np.vstack([free, e]), rhs, rcond=None)[0]
    return out


def rate(fn: Callable[[], object], seconds: float, repeats: int) -> float:
    """Median calls per second of fn over `repeats` rounds of about `seconds` each."""
    number = max(1, int(seconds / max(timeit.timeit(fn, number=3) / 3, 1e-9)))
    return statistics.median(number / t for t in timeit.repeat(fn, number=number, repeat=repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    k = knots()
    steps = np.arange(T, dtype=np.float64)
    chunk = np.cumsum(rng.normal(size=(T, D)), axis=0)
    batch = np.cumsum(rng.normal(size=(BATCH, T, D)), axis=1)
    fitter = abpolicy.ChunkFitter.for_chunk(DEGREE, N, T)
    pinv = np.linalg.pinv(BSpline.design_matrix(steps, k, DEGREE).toarray())
    predicted = fitter.fit(chunk)
    u = np.sort(rng.uniform(0.0, 11.5, HISTORY))
    executed = rng.normal(size=(HISTORY, D))
    basis = fitter.basis
    spline = abpolicy.Spline(basis, predicted)
    reference = BSpline(k, predicted, DEGREE)
    # The same answers first: a benchmark of different results would mean nothing.
    np.testing.assert_allclose(fitter.fit(chunk), make_lsq_spline(steps, chunk, k, DEGREE).c, atol=1e-8)
    np.testing.assert_allclose(abpolicy.ccr_refit(basis, predicted, u, executed).control_points,
                               numpy_ccr(k, predicted, u, executed), atol=1e-8)
    np.testing.assert_allclose(spline(steps), reference(steps), atol=1e-9)
    rows = [
        ("fit one chunk", lambda: fitter.fit(chunk), "scipy make_lsq_spline",
         lambda: make_lsq_spline(steps, chunk, k, DEGREE).c),
        ("fit one chunk", lambda: fitter.fit(chunk), "numpy pinv product", lambda: pinv @ chunk),
        (f"fit a batch of {BATCH}", lambda: fitter.fit(batch), "numpy pinv einsum",
         lambda: np.einsum("nt,btd->bnd", pinv, batch)),
        ("CCR, 12 samples", lambda: abpolicy.ccr_refit(basis, predicted, u, executed), "numpy lstsq + scipy design",
         lambda: numpy_ccr(k, predicted, u, executed)),
        ("evaluate 40 steps", lambda: spline(steps), "scipy BSpline", lambda: reference(steps)),
    ]
    results = []
    print(f"| operation (p={DEGREE}, N={N}, T={T}, D={D}) | abpolicy calls/s | reference | reference calls/s | ratio |")
    print("|---|---:|---|---:|---:|")
    for name, ours, ref_name, ref in rows:
        a, b = rate(ours, args.seconds, args.repeats), rate(ref, args.seconds, args.repeats)
        results.append({"operation": name, "abpolicy": a, "reference": ref_name, "reference_rate": b, "ratio": a / b})
        print(f"| {name} | {a:,.0f} | {ref_name} | {b:,.0f} | {a / b:.1f}x |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
