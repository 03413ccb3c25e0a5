"""The committed turntable packages (models/turntable, models/turntable-vision, and the packages of
``make paper``: turntable-p0, turntable-raw, push, push-raw, stack, stack-raw; and the MuJoCo world's
mujoco-lift-vision and mujoco-lift-vision-raw) against their PyTorch sampler's recorded answers.

``parity_expected.json`` holds what ``python -m abp_train.sample --checkpoint CKPT`` gave
for ``parity_requests.json`` when the package was exported (the checkpoint itself is not committed); the
package's ONNX graphs in ONNX Runtime, with the same server noise per seed, must agree to the export
tolerance. The Rust twin (tests/tests/turntable_parity.rs) checks the same numbers through abp-server.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from abp_train.export import PARITY_TOLERANCE
from abp_train.noise import server_noise
from abp_train.package import PolicySpec
from abp_train.sample import load_requests, reference_with_package

from conftest import REPO

PACKAGES = ["turntable", "turntable-vision", "turntable-p0", "turntable-raw", "push", "push-raw", "stack",
            "stack-raw", "mujoco-lift-vision", "mujoco-lift-vision-raw"]


@pytest.mark.parametrize("name", PACKAGES)
def test_package_matches_recorded_pytorch_samples(name: str):
    package = REPO / "models" / name
    requests = load_requests(package / "parity_requests.json")
    expected = json.loads((package / "parity_expected.json").read_text())["results"]
    assert len(requests) == len(expected) >= 4
    spec = PolicySpec.read(package)
    span = np.asarray(spec.action_max) - np.asarray(spec.action_min)
    got = reference_with_package(package, requests)
    for req, want, have in zip(requests, expected, got):
        assert have["seed"] == want["seed"] == req["seed"]
        # The recorded noise is the server's for that seed (the fixture was not made with other noise).
        np.testing.assert_array_equal(np.asarray(want["noise"], dtype=np.float32),
                                      server_noise(req["seed"], spec.num_control_points, spec.action_dim))
        diff = np.abs(np.asarray(have["control_points"]) - np.asarray(want["control_points"])) / span
        assert diff.max() <= PARITY_TOLERANCE, f"{req['source']}: {diff.max():.2e} normalized"
