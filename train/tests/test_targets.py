"""BiAP windowing at episode edges, target fits, and min-max normalization."""

from __future__ import annotations

import numpy as np
import pytest

from abp_train.spline import ChunkFitter, ChunkSpline
from abp_train.targets import (
    MIN_NORMALIZATION_RANGE,
    MinMax,
    action_chunks,
    biap_targets,
    chunk_indices,
    history_indices,
)

P, H = 8, 32


def test_chunk_indices_pad_with_first_step_at_episode_start() -> None:
    idx = chunk_indices(0, P, H, 100)
    np.testing.assert_array_equal(idx[:P], np.zeros(P))  # the past before step 0 repeats step 0
    np.testing.assert_array_equal(idx[P:], np.arange(H))  # u = P is the current step
    idx3 = chunk_indices(3, P, H, 100)
    np.testing.assert_array_equal(idx3[:P], [0, 0, 0, 0, 0, 0, 1, 2])
    np.testing.assert_array_equal(idx3, np.clip(np.arange(3 - P, 3 + H), 0, None))


def test_chunk_indices_pad_with_last_step_at_episode_end() -> None:
    steps = 50
    idx = chunk_indices(steps - 1, P, H, steps)
    np.testing.assert_array_equal(idx[:P], np.arange(steps - 1 - P, steps - 1))
    np.testing.assert_array_equal(idx[P:], np.full(H, steps - 1))
    idx = chunk_indices(40, P, H, steps)  # 10 real future steps, then 22 repeats of the last one
    np.testing.assert_array_equal(idx[P:], np.r_[np.arange(40, 50), np.full(22, 49)])


def test_chunk_indices_inside_the_episode_are_contiguous() -> None:
    idx = chunk_indices(np.array([8, 20]), P, H, 100)
    np.testing.assert_array_equal(idx, [np.arange(0, 40), np.arange(12, 52)])


def test_short_episode_pads_both_sides() -> None:
    idx = chunk_indices(2, P, H, 5)
    np.testing.assert_array_equal(idx, [0] * 6 + [0, 1, 2, 3] + [4] * 30)


def test_history_indices_repeat_the_first_state() -> None:
    np.testing.assert_array_equal(history_indices(0, 4), [0, 0, 0, 0])
    np.testing.assert_array_equal(history_indices(2, 4), [0, 0, 1, 2])
    np.testing.assert_array_equal(history_indices(np.array([5, 9]), 4), [[2, 3, 4, 5], [6, 7, 8, 9]])


def test_action_chunks_take_padded_actions() -> None:
    actions = np.arange(10, dtype=float)[:, None] * np.array([1.0, -2.0])
    chunks = action_chunks(actions, 3, 4)
    assert chunks.shape == (10, 7, 2)
    np.testing.assert_array_equal(chunks[0, :, 0], [0, 0, 0, 0, 1, 2, 3])
    np.testing.assert_array_equal(chunks[9, :, 1], [-12, -14, -16, -18, -18, -18, -18])


def test_targets_are_the_fit_of_the_padded_chunk() -> None:
    rng = np.random.default_rng(3)
    actions = np.cumsum(rng.normal(size=(60, 4)), axis=0)
    fitter = ChunkFitter(ChunkSpline(3, 8, P + H))
    targets = biap_targets(actions, fitter, P, H)
    assert targets.shape == (60, 8, 4)
    for t in (0, 5, 30, 59):
        chunk = actions[np.clip(np.arange(t - P, t + H), 0, 59)]
        np.testing.assert_allclose(targets[t], fitter.fit(chunk), rtol=0, atol=1e-12)


def test_linear_motion_is_reproduced_exactly_away_from_the_edges() -> None:
    # A cubic B-spline reproduces straight lines: the control points sit on the line at the Greville
    # abscissae (mean of p consecutive interior knots), so the target is known in closed form.
    spline = ChunkSpline(3, 8, P + H)
    t = np.arange(100, dtype=float)
    actions = np.stack([0.5 + 0.02 * t, -1.0 - 0.01 * t], axis=1)
    targets = biap_targets(actions, ChunkFitter(spline), P, H)
    greville = np.array([spline.knots[i + 1 : i + 4].mean() for i in range(8)])
    step = 30
    expected = np.stack([0.5 + 0.02 * (step - P + greville), -1.0 - 0.01 * (step - P + greville)], 1)
    np.testing.assert_allclose(targets[step], expected, rtol=0, atol=1e-12)


def test_mismatched_chunk_length_is_refused() -> None:
    with pytest.raises(ValueError, match="P \\+ H"):
        biap_targets(np.zeros((10, 2)), ChunkFitter(ChunkSpline(3, 8, 40)), 8, 30)


def test_minmax_maps_to_unit_range_and_back() -> None:
    data = np.array([[0.0, -3.0, 5.0], [2.0, 1.0, 5.0], [1.0, 0.0, 5.0]])
    mm = MinMax.from_data(data)
    np.testing.assert_array_equal(mm.low[:2], [0.0, -3.0])
    np.testing.assert_array_equal(mm.high[:2], [2.0, 1.0])
    # The constant column is widened around its value so that normalization never divides by zero.
    np.testing.assert_allclose([mm.low[2], mm.high[2]], [5.0 - MIN_NORMALIZATION_RANGE / 2, 5.0 + MIN_NORMALIZATION_RANGE / 2])
    normed = mm.normalize(data)
    np.testing.assert_allclose(normed[:, :2], [[-1, -1], [1, 1], [0, 0.5]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(normed[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(mm.denormalize(normed), data, rtol=0, atol=1e-12)


def test_normalizing_actions_commutes_with_the_fit() -> None:
    # Targets are fitted in normalized units; the server denormalizes control points with the same
    # affine map, which is exact because the basis is a partition of unity.
    rng = np.random.default_rng(4)
    actions = rng.normal(size=(40, 3)) * [1.0, 10.0, 0.1] + [0.0, 5.0, -2.0]
    mm = MinMax.from_data(actions)
    fitter = ChunkFitter(ChunkSpline(3, 8, 40))
    np.testing.assert_allclose(mm.denormalize(fitter.fit(mm.normalize(actions))), fitter.fit(actions), rtol=0, atol=1e-10)
