"""Trajectory: DESIGN.md's timing model (u = P + (t - t_obs) * rate), holds at the ends, CCR windows."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

import abpolicy
from abpolicy import ChunkTiming, SplineError, Trajectory
from reference import knots_for, reference_ccr

TIMING = ChunkTiming(degree=3, num_control_points=8, history_steps=8, horizon_steps=32, control_rate_hz=30.0)
KNOTS = knots_for(3, 8, 39.0)


@pytest.fixture
def points() -> np.ndarray:
    return np.random.default_rng(11).normal(size=(8, 7))


def test_chunk_index_k_is_the_action_at_t_obs_plus_k_minus_p_steps(points: np.ndarray) -> None:
    t_obs = 1234.5
    traj = Trajectory(points, TIMING, t_obs)
    k = np.arange(40)
    t = t_obs + (k - 8) / 30.0
    np.testing.assert_allclose(traj.u_at(t), k, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.position(t), BSpline(KNOTS, points, 3)(k), rtol=0, atol=1e-9)
    assert traj.time_at(8.0) == t_obs
    assert traj.t_end == pytest.approx(t_obs + 31 / 30.0, abs=1e-12)
    # Between ticks the real-valued u is used, not rounded.
    t_mid = t_obs + 0.5 / 30.0
    np.testing.assert_allclose(traj.position(t_mid), BSpline(KNOTS, points, 3)(8.5), rtol=0, atol=1e-9)


def test_holds_at_the_ends_and_reports_when_it_runs_out(points: np.ndarray) -> None:
    traj = Trajectory(points, TIMING, 10.0)
    np.testing.assert_array_equal(traj.position(traj.t_end + 5.0), points[-1])
    np.testing.assert_array_equal(traj.position(traj.time_at(-3.0)), points[0])
    assert traj.covers(traj.t_end) and not traj.covers(traj.t_end + 1e-3)
    np.testing.assert_array_equal(traj.velocity(traj.t_end + 1.0), 0.0)
    np.testing.assert_array_equal(traj.covers(np.array([10.0, 20.0])), [True, False])


def test_derivatives_are_per_second(points: np.ndarray) -> None:
    traj = Trajectory(points, TIMING, 0.0)
    t = np.linspace(-0.2, 0.9, 23)
    u = 8 + t * 30.0
    reference = BSpline(KNOTS, points, 3)
    np.testing.assert_allclose(traj.velocity(t), reference(u, nu=1) * 30.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.acceleration(t), reference(u, nu=2) * 900.0, rtol=0, atol=1e-7)


def test_refit_uses_exactly_the_executed_samples_in_zero_to_u_switch(points: np.ndarray) -> None:
    t_obs = 50.0
    traj = Trajectory(points, TIMING, t_obs)
    rng = np.random.default_rng(5)
    # Ticks from before the chunk's start (u < 0) to after the switch; only u in [0, u_sw) may count.
    times = t_obs + (np.arange(-12, 8) + 0.37) / 30.0
    executed = rng.normal(size=(times.size, 7))
    t_switch = t_obs + 3.0 / 30.0
    refit = traj.refit(times, executed, t_switch, refit_dims=[0, 1, 2, 3, 4, 5])
    u = 8 + (times - t_obs) * 30.0
    window = (u >= 0) & (u < 8 + 3.0)
    assert window.sum() == 11 and not window.all()
    expected = reference_ccr(KNOTS, 3, points, u[window], executed[window], 4, 0.05, [0, 1, 2, 3, 4, 5])
    np.testing.assert_allclose(refit.control_points, expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(refit.control_points[:, 6], points[:, 6])
    assert refit.ccr is not None and refit.t_obs == t_obs and traj.ccr is None


def test_refit_of_a_history_the_prediction_explains_changes_nothing(points: np.ndarray) -> None:
    traj = Trajectory(points, TIMING, 0.0)
    times = (np.arange(-8, 2)) / 30.0
    refit = traj.refit(times, traj.position(times), t_switch=2 / 30.0)
    np.testing.assert_allclose(refit.control_points, points, rtol=0, atol=1e-12)


def test_bad_inputs_raise(points: np.ndarray) -> None:
    with pytest.raises(SplineError):
        Trajectory(points[:7], TIMING, 0.0)
    with pytest.raises(ValueError, match="t_obs"):
        Trajectory(points, TIMING, float("nan"))
    with pytest.raises(ValueError, match="control_rate_hz"):
        ChunkTiming(3, 8, 8, 32, 0.0)
    traj = Trajectory(points, TIMING, 0.0)
    with pytest.raises(SplineError):  # one sample cannot determine four free points
        traj.refit([-0.2], np.zeros((1, 7)), t_switch=0.0)
    with pytest.raises(ValueError, match="executed"):
        traj.refit([0.0, 0.1], np.zeros((3, 7)), t_switch=0.2)
    assert isinstance(abpolicy.Trajectory(points, TIMING, 0.0).spline, abpolicy.Spline)
