#!/usr/bin/env python3
"""Generate the oracle model package (models/oracle) of DESIGN.md "The oracle model".

The oracle lets the server be tested exactly: its encoder outputs `target` [B, N, D] with
target_i = s + (g - s) * i / (N - 1), where s is the newest normalized state and g = goal / 2 (the goal
reaches the encoder as sent; normalization to [-1, 1] with min -2, max 2 is x / 2). Its velocity model is
v = (target - x) / (1 - t), so Euler on t_i = i / K lands on `target` whatever the noise, and the served
control points are c_i = s_raw + (g_raw - s_raw) * i / (N - 1).

Only the `onnx` package is needed (no PyTorch). The output is byte-for-byte deterministic, so
`make test` regenerates it into a temporary directory and compares it with the committed package.

Usage: make_oracle.py [--out DIR]   (default: models/oracle next to train/)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ACTION_DIM = 7  # D
NUM_CONTROL_POINTS = 8  # N
HISTORY_STEPS = 8  # P
HORIZON_STEPS = 32  # H
STATE_DIM = 7
STATE_HISTORY = 8
CONTROL_RATE_HZ = 30.0
NORM_MIN = -2.0
NORM_MAX = 2.0
DEFAULT_STEPS = 10
OPSET = 17
IR_VERSION = 8  # onnx IR for opset 17; fixed so the bytes do not depend on the onnx package version
BATCH = "batch"

REPO = Path(__file__).resolve().parents[2]


def _model(graph: onnx.GraphProto, doc: str, producer: str = "abp_train.make_oracle") -> onnx.ModelProto:
    """Wraps `graph` at the fixed opset and IR version (so the bytes are reproducible) and checks it."""
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name=producer,
        producer_version="1",
        doc_string=doc,
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def ramp_encoder(
    name: str,
    goal_inputs: list[onnx.ValueInfoProto],
    goal_inits: list[TensorProto],
    goal_nodes: list[onnx.NodeProto],
    doc: str,
    producer: str = "abp_train.make_oracle",
) -> onnx.ModelProto:
    """The oracle encoder around a goal read: state [B, 8, 7] and `goal_inputs` -> target [B, 8, 7].

    `goal_nodes` (with `goal_inits`) must compute `g` [B, 7], the normalized goal, from `goal_inputs`;
    this adds target_i = s + (g - s) * i / (N - 1) with s the newest normalized state. Shared by the
    state oracle (goal from an extra) and the camera oracle (goal from an image), so both serve the
    same closed form.
    """
    weights = (np.arange(NUM_CONTROL_POINTS, dtype=np.float32) / np.float32(NUM_CONTROL_POINTS - 1)).reshape(
        1, NUM_CONTROL_POINTS, 1
    )
    inits = [
        numpy_helper.from_array(np.array(STATE_HISTORY - 1, dtype=np.int64), "newest_index"),
        *goal_inits,
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
        numpy_helper.from_array(weights, "fractions"),
    ]
    nodes = [
        helper.make_node("Gather", ["state", "newest_index"], ["s"], axis=1),  # [B, 7]
        *goal_nodes,  # normalized goal g, [B, 7]
        helper.make_node("Sub", ["g", "s"], ["delta"]),
        helper.make_node("Unsqueeze", ["s", "axis1"], ["s3"]),  # [B, 1, 7]
        helper.make_node("Unsqueeze", ["delta", "axis1"], ["delta3"]),
        helper.make_node("Mul", ["delta3", "fractions"], ["ramp"]),  # [B, 8, 7]
        helper.make_node("Add", ["s3", "ramp"], ["target"]),
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("state", TensorProto.FLOAT, [BATCH, STATE_HISTORY, STATE_DIM]), *goal_inputs],
        [helper.make_tensor_value_info("target", TensorProto.FLOAT, [BATCH, NUM_CONTROL_POINTS, ACTION_DIM])],
        initializer=inits,
    )
    return _model(graph, doc, producer)


def encoder() -> onnx.ModelProto:
    """state [B, 8, 7], goal [B, 7] -> target [B, 8, 7]; the goal extra arrives raw, g = goal / 2."""
    return ramp_encoder(
        "oracle_encoder",
        [helper.make_tensor_value_info("goal", TensorProto.FLOAT, [BATCH, ACTION_DIM])],
        [numpy_helper.from_array(np.array(0.5, dtype=np.float32), "half")],
        [helper.make_node("Mul", ["goal", "half"], ["g"])],
        "Oracle encoder: target_i = s + (goal / 2 - s) * i / (N - 1), s = newest state.",
    )


def velocity() -> onnx.ModelProto:
    """x [B, 8, 7], t [B], target [B, 8, 7] -> v = (target - x) / (1 - t)."""
    inits = [
        numpy_helper.from_array(np.array([-1, 1, 1], dtype=np.int64), "t_shape"),
        numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one"),
    ]
    nodes = [
        helper.make_node("Reshape", ["t", "t_shape"], ["t3"]),  # [B, 1, 1]
        helper.make_node("Sub", ["one", "t3"], ["remaining"]),
        helper.make_node("Sub", ["target", "x"], ["gap"]),
        helper.make_node("Div", ["gap", "remaining"], ["v"]),
    ]
    graph = helper.make_graph(
        nodes,
        "oracle_velocity",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [BATCH, NUM_CONTROL_POINTS, ACTION_DIM]),
            helper.make_tensor_value_info("t", TensorProto.FLOAT, [BATCH]),
            helper.make_tensor_value_info("target", TensorProto.FLOAT, [BATCH, NUM_CONTROL_POINTS, ACTION_DIM]),
        ],
        [helper.make_tensor_value_info("v", TensorProto.FLOAT, [BATCH, NUM_CONTROL_POINTS, ACTION_DIM])],
        initializer=inits,
    )
    return _model(graph, "Oracle velocity: v = (target - x) / (1 - t).")


def policy() -> dict:
    """policy.json of DESIGN.md "Model package"."""
    return {
        "name": "oracle",
        "version": "1.0.0",
        "action_dim": ACTION_DIM,
        "action_names": [f"joint_{i}" for i in range(1, ACTION_DIM)] + ["gripper"],
        "spline": {
            "degree": 3,
            "num_control_points": NUM_CONTROL_POINTS,
            "history_steps": HISTORY_STEPS,
            "horizon_steps": HORIZON_STEPS,
        },
        "control_rate_hz": CONTROL_RATE_HZ,
        "observation": {
            "state_dim": STATE_DIM,
            "state_history": STATE_HISTORY,
            "cameras": [],
            # The goal is in action units: its range is the action range.
            "extras": [
                {"name": "goal", "shape": [ACTION_DIM], "min": [NORM_MIN] * ACTION_DIM, "max": [NORM_MAX] * ACTION_DIM}
            ],
        },
        "normalization": {
            "type": "minmax",
            "action_min": [NORM_MIN] * ACTION_DIM,
            "action_max": [NORM_MAX] * ACTION_DIM,
            "state_min": [NORM_MIN] * STATE_DIM,
            "state_max": [NORM_MAX] * STATE_DIM,
        },
        "sampler": {"steps": DEFAULT_STEPS},
        "refit_dims": list(range(ACTION_DIM - 1)),
        "ccr": {"n_free": 4, "last_point_weight": 0.05},
    }


README = """# oracle model package

Generated by `train/scripts/make_oracle.py` (do not edit by hand; `make test` checks it is up to date).

An exact test model (DESIGN.md, "The oracle model"): D = 7, N = 8, P = 8, H = 32, 30 Hz, state 8 x 7, one
extra `goal` [7], min-max normalization over [-2, 2]. Whatever the noise and the step count, the served
control points are c_i = s + (goal - s) * i / 7, where s is the newest state row of the request.
"""


def write_files(out: Path, spec: dict, enc: onnx.ModelProto, vel: onnx.ModelProto, readme: str) -> None:
    """Writes one package directory; the same inputs give the same bytes."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.json").write_text(json.dumps(spec, indent=2) + "\n")
    (out / "encoder.onnx").write_bytes(enc.SerializeToString(deterministic=True))
    (out / "velocity.onnx").write_bytes(vel.SerializeToString(deterministic=True))
    (out / "README.md").write_text(readme)


def write_package(out: Path) -> None:
    """Writes the oracle package to `out`."""
    write_files(out, policy(), encoder(), velocity(), README)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "models" / "oracle", help="package directory to write")
    args = parser.parse_args()
    write_package(args.out)
    print(f"oracle package written to {args.out}")


if __name__ == "__main__":
    main()
