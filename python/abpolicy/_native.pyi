"""Type stubs of ``abpolicy._native``, the Rust ``abp-spline`` crate compiled with PyO3.

Arrays are numpy ``float64`` (other dtypes are converted once); control points are N x D, row = point.
Every failure raises :class:`SplineError` with the Rust message.
"""

from typing import Sequence, Union

import numpy as np
import numpy.typing as npt

_Floats = npt.ArrayLike
_F64 = npt.NDArray[np.float64]

#: The degree DESIGN.md uses (cubic).
DEFAULT_DEGREE: int
#: The highest supported degree.
MAX_DEGREE: int
#: DESIGN.md default: the first four control points are re-solved by CCR.
DEFAULT_N_FREE: int
#: DESIGN.md default penalty on moving the last free control point.
DEFAULT_LAST_POINT_WEIGHT: float
#: Relative Cholesky pivot at or below which a refit counts as rank deficient.
RANK_RTOL: float
#: The percentile :func:`acceleration_p95` reports.
ACCELERATION_PERCENTILE: float

class SplineError(ValueError):
    """A spline construction, fit, evaluation, refit or metric that cannot be computed; the message says why."""

class Basis:
    """A clamped uniform B-spline basis: ``linspace(0, domain_end, N - p + 1)`` breakpoints, end knots of
    multiplicity p + 1 (scipy's ``make_lsq_spline`` knot vector); ``u`` outside the domain is clamped."""

    def __init__(self, degree: int, num_control_points: int, domain_end: float) -> None: ...
    @staticmethod
    def for_chunk(degree: int, num_control_points: int, chunk_len: int) -> Basis:
        """The basis of a chunk of ``chunk_len`` steps: domain ``[0, chunk_len - 1]``."""
    @property
    def degree(self) -> int:
        """The polynomial degree p."""
    @property
    def num_control_points(self) -> int:
        """The number of basis functions N."""
    @property
    def domain_end(self) -> float:
        """The end of the domain ``[0, domain_end]``."""
    @property
    def knots(self) -> _F64:
        """The knot vector, N + p + 1 values."""
    def evaluate(self, u: _Floats, order: int = 0) -> _F64:
        """The ``order``-th derivative of every basis function at each ``u``: shape ``u.shape + (N,)``."""
    def __eq__(self, other: object) -> bool: ...

class ChunkFitter:
    """Least-squares fit of chunks sampled at ``u = 0..chunk_len-1`` (scipy's ``make_lsq_spline``)."""

    def __init__(self, basis: Basis, chunk_len: int) -> None: ...
    @staticmethod
    def for_chunk(degree: int, num_control_points: int, chunk_len: int) -> ChunkFitter:
        """The fitter of ``Basis.for_chunk(degree, num_control_points, chunk_len)``."""
    @property
    def basis(self) -> Basis:
        """The basis fitted to."""
    @property
    def chunk_len(self) -> int:
        """The number of actions T in a chunk."""
    @property
    def pseudo_inverse(self) -> _F64:
        """The N x T matrix that maps a chunk to its control points."""
    def fit(self, chunks: _Floats) -> _F64:
        """Control points ``[..., N, D]`` of chunks ``[..., T, D]``."""

class Spline:
    """N x D control points on a basis; derivatives are per step (times ``rate_hz ** order`` for seconds)."""

    def __init__(self, basis: Basis, control_points: _Floats) -> None: ...
    @property
    def basis(self) -> Basis:
        """The basis of the curve."""
    @property
    def control_points(self) -> _F64:
        """The N x D control points (a copy)."""
    @property
    def dim(self) -> int:
        """The number of action dimensions D."""
    def evaluate(self, u: _Floats, order: int = 0) -> _F64:
        """The ``order``-th derivative at each ``u`` (clamped into the domain): shape ``u.shape + (D,)``."""
    def __call__(self, u: _Floats, order: int = 0) -> _F64:
        """``evaluate(u, order)``."""

class CcrResult:
    """The refitted control points and the residuals of the refitted curve on the executed history."""

    @property
    def control_points(self) -> _F64:
        """N x D: refitted rows ``0..n_free`` in the refit dimensions, predicted values elsewhere."""
    @property
    def rms_residual(self) -> float:
        """RMS of ``curve(u_m) - x_m`` over every sample and refit dimension."""
    @property
    def max_abs_residual(self) -> float:
        """Largest ``|curve(u_m) - x_m|`` over every sample and refit dimension."""

def ccr_refit(
    basis: Basis,
    predicted: _Floats,
    executed_u: _Floats,
    executed: _Floats,
    *,
    n_free: int = 4,
    last_point_weight: float = 0.05,
    refit_dims: Union[Sequence[int], None] = None,
) -> CcrResult:
    """Re-solves the first ``n_free`` points of ``predicted`` (N x D) in ``refit_dims`` (all when None) to the
    executed samples (M x D at ``executed_u``), penalising moves of the last free point by ``last_point_weight``."""

def velocity_zcr(samples: _Floats) -> float:
    """The fraction of adjacent step-velocity pairs that change sign strictly."""

def velocity_sign_changes(samples: _Floats) -> tuple[int, int]:
    """``(sign changes, velocity pairs)`` behind :func:`velocity_zcr`."""

def acceleration_p95(samples: _Floats, rate_hz: float) -> float:
    """The 95th percentile of |second difference| x rate_hz² (units per s²)."""

def percentile(values: _Floats, q: float) -> float:
    """The ``q``-th percentile (0..=100), numpy's default linear interpolation."""

def mean_abs_error(x: _Floats, x_hat: _Floats) -> float:
    """The mean absolute error of a reconstruction."""

def snr_db(x: _Floats, x_hat: _Floats) -> float:
    """``10 log10(Σx² / Σ(x - x̂)²)``, +inf when exact."""

def boundary_jump(samples: _Floats, switch_index: int) -> float:
    """``|x[s+1] - 2 x[s] + x[s-1]|`` at the switch sample ``s``."""
