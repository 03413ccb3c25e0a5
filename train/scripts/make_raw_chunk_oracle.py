#!/usr/bin/env python3
"""Generate the raw-chunk oracle package (models/raw-chunk-oracle) and its test fixtures.

A raw-chunk package (docs/model-package.md, "Raw-chunk packages") holds one graph, `chunk.onnx`, that
maps an observation (and a noise tensor) to a raw action chunk; abp-server fits each chunk to the spec's
B-spline. This one is an exact test model: D = 2, N = 8, P = 1, H = 31 (domain u in [0, 31]), 30 Hz,
state 1 x 2, extras `coef` [4, 2], `wave` [2] and `noise_gain` [1], min-max normalization over [-4, 4].
The chunk holds 30 actions starting at t_obs (u = 1..30); action j, dimension d, in action units:

    a_j[d] = s[d] + sum_k coef[k, d] x_j^k + wave[d] sin(3 pi x_j) + noise_gain * noise[j, d],
    x_j = u_j / 31, u_j = 1 + j,

s being the state. With wave = 0 and noise_gain = 0 the chunk is a cubic in u, which the cubic B-spline
represents exactly: the fit residual is 0 and the control points have a closed form (blossoming). With
wave != 0 it is not, and the golden fixture holds scipy's `make_lsq_spline` fit and residual.

Also written, into server/tests/fixtures/raw_chunk/: `golden.json` (observations with scipy's control
points and residuals) and hostile chunk graphs with the same inputs: `nan.onnx` (always NaN),
`sqrt.onnx` (NaN for a negative coef[0]), `short.onnx` (29 rows, declared free), `wide.onnx` (3 columns,
declared), `zigzag.onnx` (alternating +-2, far from any cubic spline).

Only onnx, numpy and scipy are needed. The output is deterministic.

Usage: make_raw_chunk_oracle.py [--out DIR] [--fixtures DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from scipy.interpolate import make_lsq_spline

ACTION_DIM = 2
NUM_CONTROL_POINTS = 8
HISTORY_STEPS = 1
HORIZON_STEPS = 31
CHUNK_STEPS = 30
START_STEPS = 0
STATE_DIM = 2
CONTROL_RATE_HZ = 30.0
NORM = 4.0  # actions and states in [-4, 4]
OPSET = 17
IR_VERSION = 8
BATCH = "batch"
DOMAIN_END = HISTORY_STEPS + HORIZON_STEPS - 1  # 31
FIRST_U = HISTORY_STEPS + START_STEPS  # 1
WAVE_RAD = 3.0 * np.pi  # sin(3 pi x) over x in (0, 1]

REPO = Path(__file__).resolve().parents[2]


def u_steps() -> np.ndarray:
    """Spline positions of the chunk's actions."""
    return FIRST_U + np.arange(CHUNK_STEPS, dtype=np.float64)


def knots() -> np.ndarray:
    """The clamped uniform knot vector of DESIGN.md on [0, DOMAIN_END]."""
    inner = np.linspace(0.0, DOMAIN_END, NUM_CONTROL_POINTS - 3 + 1)
    return np.concatenate([[0.0] * 3, inner, [float(DOMAIN_END)] * 3])


def closed_form(state: np.ndarray, coef: np.ndarray, wave: np.ndarray, gain: float, noise: np.ndarray) -> np.ndarray:
    """The chunk [30, 2] in action units (float64)."""
    x = u_steps() / DOMAIN_END
    powers = np.stack([x**k for k in range(4)], axis=1)  # [30, 4]
    return state[None, :] + powers @ coef + np.sin(WAVE_RAD * x)[:, None] * wave[None, :] + gain * noise


def _inputs() -> list[onnx.ValueInfoProto]:
    return [
        helper.make_tensor_value_info("state", TensorProto.FLOAT, [BATCH, 1, STATE_DIM]),
        helper.make_tensor_value_info("coef", TensorProto.FLOAT, [BATCH, 4, ACTION_DIM]),
        helper.make_tensor_value_info("wave", TensorProto.FLOAT, [BATCH, ACTION_DIM]),
        helper.make_tensor_value_info("noise_gain", TensorProto.FLOAT, [BATCH, 1]),
        helper.make_tensor_value_info("noise", TensorProto.FLOAT, [BATCH, CHUNK_STEPS, ACTION_DIM]),
    ]


def _model(nodes, inits, output_dims, name: str, doc: str) -> onnx.ModelProto:
    graph = helper.make_graph(
        nodes,
        name,
        _inputs(),
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, output_dims)],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="abp_train.make_raw_chunk_oracle",
        producer_version="1",
        doc_string=doc,
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def chunk_graph() -> onnx.ModelProto:
    """The oracle: normalized actions = s_norm + (poly + wave sin + gain noise) / 4."""
    x = (u_steps() / DOMAIN_END).astype(np.float32)
    powers = np.stack([x**k for k in range(4)], axis=1).astype(np.float32)  # [30, 4]
    sines = np.sin(WAVE_RAD * u_steps() / DOMAIN_END).astype(np.float32).reshape(1, CHUNK_STEPS, 1)
    inits = [
        numpy_helper.from_array(powers, "powers"),
        numpy_helper.from_array(sines, "sines"),
        numpy_helper.from_array(np.array(1.0 / NORM, dtype=np.float32), "inv_norm"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
        numpy_helper.from_array(np.array([-1, 1, 1], dtype=np.int64), "gain_shape"),
    ]
    nodes = [
        helper.make_node("MatMul", ["powers", "coef"], ["poly"]),  # [B, 30, 2]
        helper.make_node("Unsqueeze", ["wave", "axis1"], ["wave3"]),  # [B, 1, 2]
        helper.make_node("Mul", ["wave3", "sines"], ["wavy"]),  # [B, 30, 2]
        helper.make_node("Reshape", ["noise_gain", "gain_shape"], ["gain3"]),  # [B, 1, 1]
        helper.make_node("Mul", ["gain3", "noise"], ["noisy"]),
        helper.make_node("Add", ["poly", "wavy"], ["shape_sum"]),
        helper.make_node("Add", ["shape_sum", "noisy"], ["offset"]),
        helper.make_node("Mul", ["offset", "inv_norm"], ["offset_norm"]),
        helper.make_node("Add", ["state", "offset_norm"], ["actions"]),  # state [B, 1, 2] broadcasts
    ]
    return _model(
        nodes,
        inits,
        [BATCH, CHUNK_STEPS, ACTION_DIM],
        "raw_chunk_oracle",
        "Raw-chunk oracle: a_j = s + sum_k coef[k] x_j^k + wave sin(3 pi x_j) + gain noise_j, normalized by 1/4.",
    )


def _constant_graph(value: np.ndarray, output_dims, name: str, doc: str) -> onnx.ModelProto:
    """A graph with the oracle's inputs whose output is `value` [rows, cols] for every request
    (broadcast over the batch through `state`)."""
    inits = [
        numpy_helper.from_array(value.astype(np.float32)[None], "pattern"),
        numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"),
        numpy_helper.from_array(np.array([2], dtype=np.int64), "axis2"),
    ]
    nodes = [
        # [B, 1, 1] zeros from the state, so the output has the request's batch axis.
        helper.make_node("ReduceSum", ["state", "axis2"], ["s_sum"], keepdims=1),
        helper.make_node("Mul", ["s_sum", "zero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "pattern"], ["actions"]),
    ]
    return _model(nodes, inits, output_dims, name, doc)


def sqrt_graph() -> onnx.ModelProto:
    """actions = sqrt(coef[:, 0, :]) on every row: NaN for a negative coef[0]."""
    inits = [
        numpy_helper.from_array(np.ones((1, CHUNK_STEPS, 1), dtype=np.float32), "ones"),
        numpy_helper.from_array(np.array([0], dtype=np.int64), "first"),
    ]
    nodes = [
        helper.make_node("Gather", ["coef", "first"], ["c0"], axis=1),  # [B, 1, 2]
        helper.make_node("Sqrt", ["c0"], ["root"]),
        helper.make_node("Mul", ["root", "ones"], ["actions"]),
    ]
    return _model(nodes, inits, [BATCH, CHUNK_STEPS, ACTION_DIM], "raw_chunk_sqrt", "sqrt(coef[0]) on every row.")


def hostile_graphs() -> dict[str, onnx.ModelProto]:
    """Chunk graphs abp-server must refuse (the file name says how they are wrong)."""
    zigzag = np.where(np.arange(CHUNK_STEPS)[:, None] % 2 == 0, 0.5, -0.5) * np.ones((1, ACTION_DIM))
    return {
        "nan.onnx": _constant_graph(
            np.full((CHUNK_STEPS, ACTION_DIM), np.nan), [BATCH, CHUNK_STEPS, ACTION_DIM], "raw_chunk_nan", "NaN."
        ),
        "sqrt.onnx": sqrt_graph(),
        "short.onnx": _constant_graph(
            np.zeros((CHUNK_STEPS - 1, ACTION_DIM)), [BATCH, "rows", "cols"], "raw_chunk_short", "29 rows."
        ),
        "wide.onnx": _constant_graph(
            np.zeros((CHUNK_STEPS, ACTION_DIM + 1)), [BATCH, CHUNK_STEPS, ACTION_DIM + 1], "raw_chunk_wide", "3 cols."
        ),
        "zigzag.onnx": _constant_graph(zigzag, [BATCH, CHUNK_STEPS, ACTION_DIM], "raw_chunk_zigzag", "+-2."),
    }


def policy() -> dict:
    """policy.json of a raw-chunk package."""
    return {
        "name": "raw-chunk-oracle",
        "version": "1.0.0",
        "kind": "raw_chunk",
        "action_dim": ACTION_DIM,
        "action_names": ["joint_1", "joint_2"],
        "spline": {
            "degree": 3,
            "num_control_points": NUM_CONTROL_POINTS,
            "history_steps": HISTORY_STEPS,
            "horizon_steps": HORIZON_STEPS,
        },
        "control_rate_hz": CONTROL_RATE_HZ,
        "raw_chunk": {
            "chunk_steps": CHUNK_STEPS,
            "rate_hz": CONTROL_RATE_HZ,
            "start_steps": START_STEPS,
            "noise": [CHUNK_STEPS, ACTION_DIM],
            "fit": {"max_rms": 1e-4, "max_abs": 1e-3},
        },
        "observation": {
            "state_dim": STATE_DIM,
            "state_history": 1,
            "cameras": [],
            "extras": [
                {"name": "coef", "shape": [4, ACTION_DIM]},
                {"name": "wave", "shape": [ACTION_DIM]},
                {"name": "noise_gain", "shape": [1]},
            ],
        },
        "normalization": {
            "type": "minmax",
            "action_min": [-NORM] * ACTION_DIM,
            "action_max": [NORM] * ACTION_DIM,
            "state_min": [-NORM] * STATE_DIM,
            "state_max": [NORM] * STATE_DIM,
        },
        "sampler": {"steps": 1},
        "refit_dims": [0, 1],
        "ccr": {"n_free": 4, "last_point_weight": 0.05},
    }


def golden() -> dict:
    """Observations with scipy's least-squares fit of their chunk (noise_gain 0)."""
    rng = np.random.default_rng(30)
    cases = []
    for i in range(6):
        state = rng.uniform(-1.0, 1.0, STATE_DIM)
        coef = rng.uniform(-0.6, 0.6, (4, ACTION_DIM))
        wave = np.zeros(ACTION_DIM) if i < 3 else rng.uniform(0.2, 0.8, ACTION_DIM)
        # Round to float32 first: the server receives float32.
        state, coef, wave = (v.astype(np.float32).astype(np.float64) for v in (state, coef, wave))
        chunk = closed_form(state, coef, wave, 0.0, np.zeros((CHUNK_STEPS, ACTION_DIM)))
        spline = make_lsq_spline(u_steps(), chunk, knots(), k=3)
        residual = spline(u_steps()) - chunk
        cases.append(
            {
                "state": state.tolist(),
                "coef": coef.ravel().tolist(),
                "wave": wave.tolist(),
                "control_points": spline.c.ravel().tolist(),
                "residual_rms": float(np.sqrt(np.mean(residual**2))),
                "residual_max": float(np.max(np.abs(residual))),
            }
        )
    return {
        "doc": "make_raw_chunk_oracle.py: scipy make_lsq_spline(u = 1..30, chunk, knots, k = 3) of the raw-chunk oracle",
        "knots": knots().tolist(),
        "cases": cases,
    }


README = """# raw-chunk-oracle model package

Generated by `train/scripts/make_raw_chunk_oracle.py` (do not edit by hand).

An exact test model of the raw-chunk kind (docs/model-package.md, "Raw-chunk packages"): D = 2, N = 8,
P = 1, H = 31, 30 Hz, state 1 x 2, extras `coef` [4, 2], `wave` [2], `noise_gain` [1], min-max
normalization over [-4, 4]. `chunk.onnx` returns 30 actions from t_obs (u = 1..30):
a_j = s + sum_k coef[k] x_j^k + wave sin(3 pi x_j) + noise_gain noise_j with x_j = (1 + j) / 31. With
wave = 0 and noise_gain = 0 the chunk is a cubic in u: abp-server's fit reproduces it exactly.
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "models" / "raw-chunk-oracle")
    parser.add_argument("--fixtures", type=Path, default=REPO / "server" / "tests" / "fixtures" / "raw_chunk")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "policy.json").write_text(json.dumps(policy(), indent=2) + "\n")
    (args.out / "chunk.onnx").write_bytes(chunk_graph().SerializeToString(deterministic=True))
    (args.out / "README.md").write_text(README)
    args.fixtures.mkdir(parents=True, exist_ok=True)
    (args.fixtures / "golden.json").write_text(json.dumps(golden(), indent=1) + "\n")
    for name, model in hostile_graphs().items():
        (args.fixtures / name).write_bytes(model.SerializeToString(deterministic=True))
    print(f"raw-chunk oracle written to {args.out}, fixtures to {args.fixtures}")


if __name__ == "__main__":
    main()
