"""ABPolicy for Python: the runtime's spline math, a typed client for ``abp-server``, and trajectories.

- The spline math is the Rust ``abp-spline`` crate the server, the robot client and the simulator run
  (``abpolicy._native``): :class:`Basis`, :class:`ChunkFitter`, :class:`Spline`, :func:`ccr_refit` and the
  trajectory metrics, on numpy ``float64`` arrays (control points N x D, row = point, as on the wire).
- :class:`PolicyClient` speaks the ``abpolicy.v1`` gRPC contract (stubs in :mod:`abpolicy.v1`): ``spec()``,
  ``predict()`` and ``stream()`` for the one-in-flight pattern; refusals raise :class:`PolicyError`.
- :class:`Trajectory` places a chunk's control points on the robot's clock (DESIGN.md "Timing and CCR"):
  actions at any time, and CCR against what the arm really executed.

Every spline failure raises :class:`SplineError` (a ``ValueError``) with the Rust message.
"""

from ._native import (
    ACCELERATION_PERCENTILE,
    DEFAULT_DEGREE,
    DEFAULT_LAST_POINT_WEIGHT,
    DEFAULT_N_FREE,
    MAX_DEGREE,
    RANK_RTOL,
    Basis,
    CcrResult,
    ChunkFitter,
    Spline,
    SplineError,
    acceleration_p95,
    boundary_jump,
    ccr_refit,
    mean_abs_error,
    percentile,
    snr_db,
    velocity_sign_changes,
    velocity_zcr,
)
from .client import (
    CameraSpec,
    CcrDefaults,
    ExtraSpec,
    ObservationSpec,
    PolicyClient,
    PolicyError,
    PolicySpec,
    PolicyStream,
    Prediction,
    ServerTimings,
    SplineSpec,
    TlsConfig,
)
from .trajectory import ChunkTiming, Trajectory

__all__ = [
    "ACCELERATION_PERCENTILE",
    "DEFAULT_DEGREE",
    "DEFAULT_LAST_POINT_WEIGHT",
    "DEFAULT_N_FREE",
    "MAX_DEGREE",
    "RANK_RTOL",
    "Basis",
    "CameraSpec",
    "CcrDefaults",
    "CcrResult",
    "ChunkFitter",
    "ChunkTiming",
    "ExtraSpec",
    "ObservationSpec",
    "PolicyClient",
    "PolicyError",
    "PolicySpec",
    "PolicyStream",
    "Prediction",
    "ServerTimings",
    "Spline",
    "SplineError",
    "SplineSpec",
    "TlsConfig",
    "Trajectory",
    "acceleration_p95",
    "boundary_jump",
    "ccr_refit",
    "mean_abs_error",
    "percentile",
    "snr_db",
    "velocity_sign_changes",
    "velocity_zcr",
]
