"""The trajectory metrics against their numpy definitions (abp-spline's metrics module docs)."""

from __future__ import annotations

import numpy as np
import pytest

import abpolicy


@pytest.fixture
def signal() -> np.ndarray:
    t = np.arange(300) / 30.0
    return np.sin(t) + 0.01 * np.random.default_rng(0).normal(size=t.size)


def test_velocity_zcr(signal: np.ndarray) -> None:
    v = np.diff(signal)
    changes = int(np.sum(v[:-1] * v[1:] < 0))
    assert abpolicy.velocity_sign_changes(signal) == (changes, len(signal) - 2)
    assert abpolicy.velocity_zcr(signal) == changes / (len(signal) - 2)


def test_acceleration_p95_and_percentile(signal: np.ndarray) -> None:
    acc = np.abs(np.diff(signal, 2)) * 30.0**2
    assert abpolicy.acceleration_p95(signal, 30.0) == pytest.approx(np.percentile(acc, 95), rel=1e-12)
    assert abpolicy.percentile(signal, 37.5) == pytest.approx(np.percentile(signal, 37.5), rel=1e-12)


def test_errors_and_boundary_jump(signal: np.ndarray) -> None:
    x_hat = signal + 0.1 * np.cos(np.arange(signal.size))
    assert abpolicy.mean_abs_error(signal, x_hat) == pytest.approx(np.mean(np.abs(signal - x_hat)), rel=1e-12)
    snr = 10 * np.log10(np.sum(signal**2) / np.sum((signal - x_hat) ** 2))
    assert abpolicy.snr_db(signal, x_hat) == pytest.approx(snr, rel=1e-12)
    assert abpolicy.snr_db(signal, signal) == np.inf
    s = 120
    assert abpolicy.boundary_jump(signal, s) == pytest.approx(abs(signal[s + 1] - 2 * signal[s] + signal[s - 1]), rel=1e-12)
