"""The hoisted and unrolled layouts (abp_train.layout): exact against the PyTorch sampler, the adaLN weights
read once per chunk, and clear refusals of graphs the split cannot take."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from abp_train.export import export_package, load_sessions
from abp_train.flow import sample_control_points
from abp_train.layout import (
    LAYOUT_TOLERANCE,
    LayoutError,
    check_layouts,
    hoisted_sample,
    main as layout_main,
    split_velocity,
    unroll,
    unrolled_sample,
    write_layouts,
)
from abp_train.model import ABPolicyModel, Condition, ModelConfig, randomize_weights
from abp_train.package import PolicySpec

from test_export import CFG, spec_for

STEPS = 5


@pytest.fixture(scope="module")
def packages(tmp_path_factory) -> tuple[ABPolicyModel, PolicySpec, Path, Path]:
    """A small camera + extras policy exported per-step, and its copy with both layouts."""
    torch.set_num_threads(1)
    cfg = ModelConfig(**CFG)
    model = ABPolicyModel(cfg)
    randomize_weights(model, seed=7, std=0.1)
    spec = spec_for(cfg)
    base = tmp_path_factory.mktemp("per-step")
    export_package(model, spec, base)
    fast = tmp_path_factory.mktemp("fast") / "pkg"
    write_layouts(base, fast, unrolled_steps=STEPS)
    return model.eval(), spec, base, fast


def _encode(enc, spec: PolicySpec, obs: list[np.ndarray]) -> dict[str, np.ndarray]:
    outs = enc.run(None, dict(zip(spec.encoder_input_names(), obs)))
    return dict(zip([o.name for o in enc.get_outputs()], outs))


def test_both_layouts_equal_the_pytorch_sampler(packages) -> None:
    model, spec, _, fast = packages
    import onnxruntime as ort

    sess = {n: ort.InferenceSession(str(fast / n), providers=["CPUExecutionProvider"])
            for n in ("encoder.onnx", "schedule.onnx", "step.onnx", "sample.onnx")}
    gen = torch.Generator().manual_seed(3)
    for b in (1, 4):
        state = torch.rand((b, spec.state_history, spec.state_dim), generator=gen) * 2 - 1
        images = torch.rand((b, 2, 3, 24, 32), generator=gen)
        block = torch.rand((b, 2, 2), generator=gen)
        goal = torch.rand((b, 3), generator=gen)
        z = torch.randn((b, spec.num_control_points, spec.action_dim), generator=gen)
        with torch.no_grad():
            cond = model.encode(state, images, {"block": block, "goal": goal})
            want = sample_control_points(model, cond, z, STEPS).numpy()
        condition = _encode(sess["encoder.onnx"], spec, [t.numpy() for t in (state, images, block, goal)])
        hoisted = hoisted_sample(sess["schedule.onnx"], sess["step.onnx"], condition, z.numpy(), STEPS)
        unrolled = unrolled_sample(sess["sample.onnx"], condition, z.numpy())
        # Measured 4.8e-7 (float rounding of the same operations); the export's own tolerance is 1e-4.
        assert np.abs(hoisted - want).max() <= 2e-6
        assert np.abs(unrolled - want).max() <= 2e-6
        # The unrolled graph runs the hoisted sampler's operations in the same order.
        assert np.abs(unrolled - hoisted).max() <= 1e-6


def test_check_layouts_reports_agreement_with_the_per_step_graph(packages) -> None:
    _, _, base, fast = packages
    report = check_layouts(base, fast)
    assert report.steps == STEPS and report.ok()
    assert report.hoisted_max_abs <= LAYOUT_TOLERANCE and report.unrolled_max_abs <= LAYOUT_TOLERANCE


def test_the_schedule_holds_every_adaln_weight_and_the_step_none(packages) -> None:
    _, _, _, fast = packages
    sched = onnx.load(str(fast / "schedule.onnx")).graph
    step = onnx.load(str(fast / "step.onnx")).graph
    depth = CFG["depth"]
    wanted = {f"model.dit.blocks.{i}.ada.weight" for i in range(depth)} | {"model.dit.final_ada.weight"}
    sched_inits = {i.name for i in sched.initializer}
    step_inits = {i.name for i in step.initializer}
    # The exporter may store a Linear weight transposed under a derived name: match by prefix.
    for name in wanted:
        stem = name.rsplit(".", 1)[0]
        assert any(s.startswith(stem) for s in sched_inits), name
        assert not any(s.startswith(stem) for s in step_inits), name
    assert [i.name for i in sched.input] == ["t", "cond"]
    # Nine modulation tensors per block and two for the final layer, one step's rows each.
    assert len(sched.output) == 9 * depth + 2
    step_inputs = [i.name for i in step.input]
    assert step_inputs[0] == "x" and "t" not in step_inputs and "cond" not in step_inputs
    assert sorted(n for n in step_inputs if n.startswith("cross_")) == sorted(
        f"cross_{kv}_{i}" for i in range(depth) for kv in "kv"
    )


def test_policy_json_records_the_layouts_and_readers_keep_working(packages) -> None:
    _, spec, base, fast = packages
    doc = json.loads((fast / "policy.json").read_text())
    assert doc["layouts"] == {"version": 2, "hoisted": True, "precision": "fp32", "unrolled_steps": STEPS}
    again = PolicySpec.read(fast)
    assert again.layouts.unrolled_steps == STEPS and again.to_json() == doc
    # Everything else is the per-step package's, and its graphs are still there for older servers.
    del doc["layouts"]
    assert doc == json.loads((base / "policy.json").read_text())
    assert (fast / "velocity.onnx").read_bytes() == (base / "velocity.onnx").read_bytes()
    assert "## Layouts (python -m abp_train.layout)" in (fast / "README.md").read_text()


def test_a_newer_layouts_version_is_refused_by_name(packages) -> None:
    _, _, _, fast = packages
    doc = json.loads((fast / "policy.json").read_text())
    doc["layouts"]["version"] = 3
    with pytest.raises(ValueError, match="layouts version 3 is not 2"):
        PolicySpec.from_json(doc)


def _tiny_velocity(extra_nodes: list | None = None) -> onnx.ModelProto:
    """v = x * (1 - t) [B, 2] with optional extra nodes."""
    nodes = [
        helper.make_node("Constant", [], ["one"], value=helper.make_tensor("c", TensorProto.FLOAT, [], [1.0])),
        helper.make_node("Sub", ["one", "t"], ["rem"]),
        helper.make_node("Unsqueeze", ["rem", "axes"], ["rem2"]),
        helper.make_node("Mul", ["x", "rem2"], ["v"]),
    ] + (extra_nodes or [])
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 2]),
         helper.make_tensor_value_info("t", TensorProto.FLOAT, ["batch"])],
        [helper.make_tensor_value_info("v", TensorProto.FLOAT, ["batch", 2])],
        initializer=[helper.make_tensor("axes", TensorProto.INT64, [1], [1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def test_a_tiny_graph_splits_where_expected_and_unrolls_to_the_closed_form() -> None:
    split = split_velocity(_tiny_velocity())
    assert split.handed == ["rem2"] and split.step_inputs == [] and split.schedule_conditions == []
    assert [n.op_type for n in split.step.graph.node] == ["Mul"]
    import onnxruntime as ort

    sample = unroll(split, _tiny_velocity(), 4)
    sess = ort.InferenceSession(sample.SerializeToString(), providers=["CPUExecutionProvider"])
    z = np.array([[1.0, -2.0], [0.5, 4.0]], dtype=np.float32)
    got = sess.run(["sample"], {"z": z})[0]
    # x_{i+1} = x_i (1 + (1 - i/4) / 4): the product over i = 0..3, computed here in float64.
    factor = np.prod([1.0 + (1.0 - i / 4) / 4 for i in range(4)])
    np.testing.assert_allclose(got, z * factor, rtol=1e-6)


def test_graphs_the_split_cannot_take_are_refused() -> None:
    # No `x` dependency at all.
    no_x = _tiny_velocity()
    no_x.graph.node[3].input[0] = "rem2"
    with pytest.raises(LayoutError, match="does not depend on `x`"):
        split_velocity(no_x)
    # Control flow.
    branch = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "b", [],
                               [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
    flow = _tiny_velocity([helper.make_node("If", ["cond_in"], ["w"], then_branch=branch, else_branch=branch)])
    with pytest.raises(LayoutError, match="has a subgraph"):
        split_velocity(flow)
    # A missing input.
    renamed = _tiny_velocity()
    renamed.graph.input[1].name = "time"
    with pytest.raises(LayoutError, match="no input `t`"):
        split_velocity(renamed)
    split = split_velocity(_tiny_velocity())
    for steps in (0, 65):
        with pytest.raises(LayoutError, match="unrolled steps must be in 1..=64"):
            unroll(split, _tiny_velocity(), steps)


def test_int8_rewrites_every_matrix_product_and_is_flagged_for_the_closed_loop_check(packages, tmp_path, capsys) -> None:
    _, _, base, _ = packages
    out = tmp_path / "int8"
    assert layout_main(["--package", str(base), "--out", str(out), "--unrolled-steps", str(STEPS),
                        "--precision", "int8"]) == 0
    printed = capsys.readouterr().out
    assert "int8 does not meet the fp32 tolerance" in printed and "scripts/check-precision.sh" in printed
    assert PolicySpec.read(out).layouts.precision == "int8"
    for name in ("step.onnx", "sample.onnx", "velocity.onnx"):
        ops = {n.op_type for n in onnx.load(str(out / name)).graph.node}
        assert "MatMulInteger" in ops and "DynamicQuantizeLinear" in ops, name
    # Int8 weights: the velocity graph's file shrinks (most of it is weights).
    assert (out / "velocity.onnx").stat().st_size < 0.6 * (base / "velocity.onnx").stat().st_size
    # Int8 from an int8 package would compound the error: refused.
    with pytest.raises(LayoutError, match="already int8"):
        write_layouts(out, tmp_path / "again", precision="int8")
    # The sessions run and the sample stays finite.
    enc, vel = load_sessions(out)
    assert enc is not None and vel is not None
    report = check_layouts(base, out)
    assert np.isfinite(report.hoisted_max_abs) and report.hoisted_max_abs > LAYOUT_TOLERANCE


def test_the_cli_adds_the_layouts_in_place(packages, tmp_path, capsys) -> None:
    _, _, base, _ = packages
    import shutil

    pkg = tmp_path / "pkg"
    shutil.copytree(base, pkg)
    assert layout_main(["--package", str(pkg)]) == 0
    assert "hoisted" in capsys.readouterr().out
    assert {p.name for p in pkg.glob("*.onnx")} == {"encoder.onnx", "velocity.onnx", "schedule.onnx", "step.onnx"}
    assert PolicySpec.read(pkg).layouts.unrolled_steps is None
