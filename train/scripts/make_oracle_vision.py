#!/usr/bin/env python3
"""Generate the camera oracle package (models/oracle-vision) of DESIGN.md "The camera oracle".

The camera oracle tests the image path exactly, as models/oracle tests the state path: the same spline,
state and normalization (D = 7, N = 8, P = 8, H = 32, 30 Hz, state 8 x 7, min -2, max 2), no extra, and
one camera `goal` of 112 x 16 RGB that carries the goal. Goal dimension d (0..6) is a grey stripe over
columns [16d, 16d + 16) with level v_d in 0..255, goal_d = -2 + 4 v_d / 255.

The encoder reads the stripe as the server feeds it (`images` [B, 1, 3, 16, 112], pixels / 255 in
[0, 1]): m_d is the mean of all three channels over rows 0..15 and columns [16d + 4, 16d + 12), the
stripe's centre, away from the 8-pixel JPEG block edges where a stripe's neighbour leaks in. The
normalized goal is g_d = 2 m_d - 1 (= goal_d / 2), and from there the graph is the state oracle's
(make_oracle.ramp_encoder, make_oracle.velocity), so the served control points are
c_i = s_raw + (goal - s_raw) * i / 7 with s_raw the newest state row.

Only the `onnx` package is needed (no PyTorch). The output is byte-for-byte deterministic, so
`make test` regenerates it into a temporary directory and compares it with the committed package.

Usage: make_oracle_vision.py [--out DIR]   (default: models/oracle-vision next to train/)

`--cameras K --width W --height H [--names A,B]` writes a variant for benchmarks and tests (never committed): K cameras of W x H
(at least 112 x 16), the goal read from the top-left 112 x 16 of the first, so that a bench can send
the paper's two 224 x 224 cameras through the real image path and still check the served points.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

import make_oracle as oracle
from make_oracle import ACTION_DIM, BATCH, REPO

CAMERA = "goal"
IMAGE_WIDTH = 112
IMAGE_HEIGHT = 16
CHANNELS = 3
STRIPE_WIDTH = IMAGE_WIDTH // ACTION_DIM  # 16 columns per goal dimension
STRIPE_CENTRE = (4, 12)  # columns [16d + 4, 16d + 12) are read
PRODUCER = "abp_train.make_oracle_vision"

assert STRIPE_WIDTH * ACTION_DIM == IMAGE_WIDTH


def encoder(cameras: int = 1, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT) -> onnx.ModelProto:
    """state [B, 8, 7], images [B, K, 3, H, W] -> target [B, 8, 7], goal read from the stripes of the
    first camera's top-left 112 x 16."""
    assert cameras >= 1 and width >= IMAGE_WIDTH and height >= IMAGE_HEIGHT
    lo, hi = STRIPE_CENTRE
    variant = (cameras, width, height) != (1, IMAGE_WIDTH, IMAGE_HEIGHT)
    crop_inits = [
        numpy_helper.from_array(np.array([0, 0, 0], dtype=np.int64), "crop_start"),
        numpy_helper.from_array(np.array([1, IMAGE_HEIGHT, IMAGE_WIDTH], dtype=np.int64), "crop_end"),
        numpy_helper.from_array(np.array([1, 3, 4], dtype=np.int64), "crop_axes"),
    ]
    crop = [helper.make_node("Slice", ["images", "crop_start", "crop_end", "crop_axes"], ["goal_image"])]
    source = "goal_image" if variant else "images"
    inits = (crop_inits if variant else []) + [
        # [B, 1, 3, H, W] -> [B, 3, H, 7, 16]: the width axis split into (stripe d, column in stripe).
        numpy_helper.from_array(
            np.array([-1, CHANNELS, IMAGE_HEIGHT, ACTION_DIM, STRIPE_WIDTH], dtype=np.int64), "stripe_shape"
        ),
        numpy_helper.from_array(np.array([lo], dtype=np.int64), "centre_start"),
        numpy_helper.from_array(np.array([hi], dtype=np.int64), "centre_end"),
        numpy_helper.from_array(np.array([4], dtype=np.int64), "column_axis"),
        numpy_helper.from_array(np.array(2.0, dtype=np.float32), "two"),
        numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one_level"),
    ]
    nodes = [
        helper.make_node("Reshape", [source, "stripe_shape"], ["stripes"]),
        helper.make_node("Slice", ["stripes", "centre_start", "centre_end", "column_axis"], ["centres"]),
        # m_d in [0, 1], [B, 7]: the mean over the 8 centre columns, then the 16 rows, then the 3
        # channels. The same mean as one ReduceMean over axes (1, 2, 4), but that one sums the 384
        # values in a row and drifts by up to 5e-6; staged, m_d is within 1 float32 ulp of v_d / 255.
        helper.make_node("ReduceMean", ["centres"], ["column_mean"], axes=[4], keepdims=0),
        helper.make_node("ReduceMean", ["column_mean"], ["row_mean"], axes=[2], keepdims=0),
        helper.make_node("ReduceMean", ["row_mean"], ["level"], axes=[1], keepdims=0),
        helper.make_node("Mul", ["level", "two"], ["level2"]),
        helper.make_node("Sub", ["level2", "one_level"], ["g"]),  # g = 2 m - 1 = goal / 2
    ]
    if variant:
        nodes = crop + nodes
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [BATCH, cameras, CHANNELS, height, width])
    return oracle.ramp_encoder(
        "oracle_vision_encoder",
        [images],
        inits,
        nodes,
        "Camera oracle encoder: g_d = 2 * mean(images[:, 0, :, :, 16d+4:16d+12]) - 1, "
        "target_i = s + (g - s) * i / (N - 1), s = newest state.",
        PRODUCER,
    )


def policy(
    cameras: int = 1, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT, names: list[str] | None = None
) -> dict:
    """policy.json of DESIGN.md "Model package": the oracle's, with the camera(s) in place of the extra."""
    spec = oracle.policy()
    spec["name"] = "oracle-vision"
    names = names or [CAMERA] + [f"cam{k}" for k in range(1, cameras)]
    assert len(names) == cameras, f"{len(names)} names for {cameras} cameras"
    spec["observation"]["cameras"] = [{"name": n, "width": width, "height": height} for n in names]
    spec["observation"]["extras"] = []
    return spec


README = """# oracle-vision model package

Generated by `train/scripts/make_oracle_vision.py` (do not edit by hand; `make test` checks it is up to date).

An exact test model of the image path (DESIGN.md, "The camera oracle"): as `models/oracle` (D = 7, N = 8,
P = 8, H = 32, 30 Hz, state 8 x 7, min-max normalization over [-2, 2]) but with no extra and one camera
`goal`, 112 x 16 RGB. Goal dimension d = 0..6 is drawn as a grey stripe over columns [16d, 16d + 16) with
level v_d in 0..255, goal_d = -2 + 4 v_d / 255; the encoder reads it as the mean of the three channels over
rows 0..15 and columns [16d + 4, 16d + 12). Whatever the noise and the step count, the served control
points are c_i = s + (goal - s) * i / 7, where s is the newest state row of the request (exact for RGB8;
within the JPEG codec's error for JPEG).
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=REPO / "models" / "oracle-vision", help="package directory to write"
    )
    parser.add_argument("--cameras", type=int, default=1, help="cameras (a benchmark variant when not 1)")
    parser.add_argument("--width", type=int, default=IMAGE_WIDTH, help="camera width, >= 112")
    parser.add_argument("--height", type=int, default=IMAGE_HEIGHT, help="camera height, >= 16")
    parser.add_argument("--names", help="comma-separated camera names (default goal, cam1, ...)")
    args = parser.parse_args()
    shape = (args.cameras, args.width, args.height)
    names = args.names.split(",") if args.names else None
    oracle.write_files(args.out, policy(*shape, names=names), encoder(*shape), oracle.velocity(), README)
    print(f"oracle-vision package written to {args.out}")


if __name__ == "__main__":
    main()
