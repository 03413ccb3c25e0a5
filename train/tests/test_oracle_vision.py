"""The committed camera oracle (models/oracle-vision) in ONNX Runtime against its closed form.

DESIGN.md "The camera oracle": a goal image whose stripe d has grey level v_d gives control points
c_i = s + (goal - s) * i / 7 with goal_d = -2 + 4 v_d / 255 and s the newest raw state row, whatever the
noise and the step count. The expected values below come from that formula in float64, not from the
graphs; the graphs are run the way abp-server runs them (state / 2 in, images as bytes / 255 in
[B, cams, 3, H, W], Euler on t_i = i / K, control points * 2 out). `make check-oracle` checks that the
committed package is what train/scripts/make_oracle_vision.py generates.
"""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest

from conftest import REPO

PACKAGE = REPO / "models" / "oracle-vision"
D, N, HISTORY = 7, 8, 8
WIDTH, HEIGHT, STRIPE = 112, 16, 16
#: Normalization range of states and actions: x_norm = x / 2.
SCALE = np.float32(2.0)
#: Largest |served - closed form| over the draws below, in action units. Measured 6.1e-7 (float32
#: rounding of the Euler steps near |x| = 2, where one ulp is 2.4e-7, and of v / 255); 1e-6 leaves
#: under a factor of two.
TOLERANCE = 1e-6


def _session(name: str) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(PACKAGE / name), opts, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def graphs() -> tuple[ort.InferenceSession, ort.InferenceSession]:
    return _session("encoder.onnx"), _session("velocity.onnx")


def goal_image(levels: np.ndarray) -> np.ndarray:
    """[B, 7] grey levels -> [B, 16, 112, 3] RGB8 bytes, stripe d over columns [16d, 16d + 16)."""
    row = np.repeat(levels.astype(np.uint8), STRIPE, axis=1)  # [B, 112]
    return np.ascontiguousarray(np.broadcast_to(row[:, None, :, None], (len(levels), HEIGHT, WIDTH, 3)))


def as_fed(rgb: np.ndarray) -> np.ndarray:
    """RGB8 HWC bytes -> `images` [B, 1, 3, H, W] in [0, 1], as abp-server feeds them."""
    return (rgb.transpose(0, 3, 1, 2)[:, None].astype(np.float32) / np.float32(255.0)).astype(np.float32)


def serve(graphs, state: np.ndarray, rgb: np.ndarray, noise: np.ndarray, steps: int) -> np.ndarray:
    """The server's sampler on the package: normalize, encode once, K Euler steps, denormalize."""
    encoder, velocity = graphs
    conditions = dict(zip(
        [o.name for o in encoder.get_outputs()],
        encoder.run(None, {"state": state / SCALE, "images": as_fed(rgb)}),
    ))
    x = noise.copy()
    for i in range(steps):
        t = np.full(len(x), i / steps, dtype=np.float32)
        (v,) = velocity.run(None, {"x": x, "t": t, **conditions})
        x = x + np.float32(1.0 / steps) * v
    return x * SCALE


def closed_form(state: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """c_i = s + (goal - s) * i / 7 in float64, goal_d = -2 + 4 v_d / 255, s the newest state row."""
    goal = -2.0 + 4.0 * levels.astype(np.float64) / 255.0
    s = state[:, -1, :].astype(np.float64)
    frac = (np.arange(N) / (N - 1))[None, :, None]
    return s[:, None, :] + (goal - s)[:, None, :] * frac


def test_policy_declares_one_goal_camera_and_no_extra():
    spec = json.loads((PACKAGE / "policy.json").read_text())
    oracle = json.loads((REPO / "models" / "oracle" / "policy.json").read_text())
    assert spec["observation"]["cameras"] == [{"name": "goal", "width": WIDTH, "height": HEIGHT}]
    assert spec["observation"]["extras"] == []
    # Everything but the name and the observation's goal carrier is the state oracle's.
    for key in ("action_dim", "spline", "control_rate_hz", "normalization", "sampler", "refit_dims", "ccr"):
        assert spec[key] == oracle[key], key
    assert spec["observation"]["state_dim"] == D and spec["observation"]["state_history"] == HISTORY


def test_serves_the_closed_form_for_random_goals_states_noise_and_steps(graphs):
    rng = np.random.default_rng(12)
    worst = 0.0
    for _ in range(100):
        batch = int(rng.integers(1, 5))
        levels = rng.integers(0, 256, size=(batch, D))
        state = rng.uniform(-2.0, 2.0, size=(batch, HISTORY, D)).astype(np.float32)
        noise = rng.standard_normal((batch, N, D)).astype(np.float32)
        steps = int(rng.integers(1, 31))
        err = np.abs(serve(graphs, state, goal_image(levels), noise, steps) - closed_form(state, levels))
        worst = max(worst, float(err.max()))
    assert worst <= TOLERANCE, f"worst error {worst:.2e}"


def test_extreme_levels_reach_the_ends_of_the_action_range(graphs):
    levels = np.array([[0, 255, 0, 255, 128, 127, 1]])
    state = np.zeros((1, HISTORY, D), dtype=np.float32)
    served = serve(graphs, state, goal_image(levels), np.zeros((1, N, D), np.float32), 10)
    np.testing.assert_allclose(served[0, -1], closed_form(state, levels)[0, -1], rtol=0, atol=TOLERANCE)
    assert served[0, -1, 0] == pytest.approx(-2.0, abs=TOLERANCE)
    assert served[0, -1, 1] == pytest.approx(2.0, abs=TOLERANCE)


def test_reads_only_the_stripe_centres(graphs):
    """Columns [16d, 16d + 4) and [16d + 12, 16d + 16), where JPEG blocks meet, do not change the goal."""
    encoder, _ = graphs
    rng = np.random.default_rng(7)
    levels = rng.integers(0, 256, size=(3, D))
    state = rng.uniform(-2.0, 2.0, size=(3, HISTORY, D)).astype(np.float32)
    clean = goal_image(levels)
    dirty = clean.copy()
    for d in range(D):
        for cols in (slice(STRIPE * d, STRIPE * d + 4), slice(STRIPE * d + 12, STRIPE * (d + 1))):
            dirty[:, :, cols] = rng.integers(0, 256, size=dirty[:, :, cols].shape, dtype=np.uint8)
    run = lambda rgb: encoder.run(None, {"state": state / SCALE, "images": as_fed(rgb)})[0]  # noqa: E731
    np.testing.assert_array_equal(run(dirty), run(clean))
