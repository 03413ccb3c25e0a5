"""The official policy imported and served by the real abp-server, against the official sampling path.

``small_policy`` is a random-weight checkpoint of the checkout's ``CAGE`` (the stand-in in CI; a real
checkout by hand). ``python -m abp_train.import_official`` writes a flow package; abp-server, given raw
joint states, two RGB frames and a seed, must answer the control points that ``official_side.py sample``
computes with the checkout's own classes and the official inference path (its normalizer over the scaled
action statistics, torchvision's crop and resize, ``preprocess_obs``, the ``linspace`` Euler loop from
the same noise, its denormalizer): the server's noise for the seed is ``abp_train.noise.server_noise``,
pinned bit for bit against the Rust generator by tests/test_noise.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from abp_train.package import PolicySpec
from abpolicy.client import PolicyClient
from .conftest import CAMERA_H, CAMERA_W, CAMERAS, checkout, run_import, run_side

#: |served control points - the official loop's|, action units (ranges of about 1 to 2.4 units).
#: Measured: 4.8e-7 on the stand-in, 9.5e-7 on the official classes (small config) and 2.9e-6 on the
#: official classes at the paper's size (float32 on both sides; they differ in the order of operations
#: of the image resize and the kernels, and in the rounding of the step sizes, nothing else).
POINTS_TOLERANCE = 1e-5
CASES = 3
CALL_TIMEOUT_S = 60.0


@pytest.fixture(scope="module")
def package(small_policy, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "official-small"
    result = run_import(*small_policy.import_args(out))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "imported the official policy" in result.stdout
    assert result.stdout.startswith("backbone: facebook/dinov2-base built from ") and "no pretrained weights" in result.stdout
    return out


def test_the_package_declares_the_official_layout(package, small_policy) -> None:
    spec = PolicySpec.read(package)
    cfg = yaml.safe_load(small_policy.config.read_text())
    stats = json.loads(small_policy.stats.read_text())["action"]
    want = (cfg["b_spline_k"], cfg["b_spline_ctrl_n"], cfg["action_history_horizon"], cfg["action_horizon"])
    assert (spec.degree, spec.num_control_points, spec.history_steps, spec.horizon_steps) == want
    assert (spec.state_history, spec.state_dim, spec.sampler_steps) == (cfg["qpos_obs_horizon"], 7, cfg["denoise_infer_steps"])
    assert spec.cameras == [{"name": c, "width": CAMERA_W, "height": CAMERA_H} for c in CAMERAS.split(",")]
    lo = np.asarray(stats["min"]) * cfg["stats_scale_factor"]
    hi = np.asarray(stats["max"]) * cfg["stats_scale_factor"]
    np.testing.assert_allclose(spec.action_min, lo, rtol=1e-7)
    np.testing.assert_allclose(spec.action_max, hi, rtol=1e-7)
    # The official normalizer takes the action range for the joint state too.
    np.testing.assert_array_equal(spec.state_min, spec.action_min)
    np.testing.assert_array_equal(spec.state_max, spec.action_max)
    assert spec.refit_dims == list(range(7)) and (spec.ccr_n_free, spec.ccr_last_point_weight) == (4, 0.05)
    assert sorted(p.name for p in package.iterdir()) == ["README.md", "encoder.onnx", "policy.json", "velocity.onnx"]


def _observations(spec: PolicySpec, seed: int) -> tuple[np.ndarray, dict]:
    rng = np.random.default_rng(seed)
    lo, hi = spec.state_min, spec.state_max
    state = (lo + (hi - lo) * rng.uniform(0.1, 0.9, (spec.state_history, spec.state_dim))).astype(np.float32)
    images = {c["name"]: rng.integers(0, 256, (c["height"], c["width"], 3), dtype=np.uint8) for c in spec.cameras}
    return state, images


def test_served_control_points_equal_the_official_loop(package, small_policy, abp_server, tmp_path) -> None:
    spec = PolicySpec.read(package)
    cases = [(_observations(spec, 40 + i), 11 + i) for i in range(CASES)]
    requests = [
        {"state": s.tolist(), "images": {k: v.tolist() for k, v in imgs.items()}, "seed": seed} for (s, imgs), seed in cases
    ]
    (tmp_path / "requests.json").write_text(json.dumps({"requests": requests}))
    run_side("sample", *small_policy.side_args(), "--stats", small_policy.stats, "--checkpoint", small_policy.checkpoint,
             "--requests", tmp_path / "requests.json", "--out", tmp_path / "theirs.json")
    theirs = np.asarray(json.loads((tmp_path / "theirs.json").read_text())["control_points"])
    assert theirs.shape == (CASES, spec.num_control_points, spec.action_dim)
    server = abp_server(package)
    served = []
    with PolicyClient(server.url, timeout=CALL_TIMEOUT_S) as client:
        for (state, images), seed in cases:
            served.append(client.predict(state, images=images, seed=seed).control_points)
    served = np.asarray(served, dtype=np.float64)
    worst = float(np.max(np.abs(served - theirs)))
    print(f"checkout {checkout()}: |served control points - official loop| {worst:.2e} (action units)")
    assert worst <= POINTS_TOLERANCE
    # The answer depends on the observation and the seed: the comparison is not of constants.
    assert np.max(np.abs(theirs[0] - theirs[1])) > 1e-2
