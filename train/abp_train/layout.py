"""Faster package layouts, made from a package's own ``velocity.onnx`` (docs/model-package.md, "Layouts").

``python -m abp_train.layout --package models/NAME [--out DIR] [--unrolled-steps K] [--precision int8]``

The velocity graph of a flow policy does much work that does not depend on the sample ``x``: for the
paper's DiT, the adaLN modulation ``ada(silu(time_mlp(t) + cond))`` of every block (about a third of the
velocity weights) is recomputed at each of the K Euler steps although it depends only on the flow time and
the condition. This module rewrites the graph, whatever exporter wrote it, into:

- **hoisted** (``schedule.onnx`` + ``step.onnx``): every node that does not depend on ``x`` moves into the
  schedule graph, which the server runs once per batch on ``B x K`` rows (row ``i * B + b`` is request ``b``
  at step time ``t_i``), so its weights are read once instead of K times; ``step.onnx`` takes ``x`` and the
  schedule's outputs (one step's ``B`` rows each) and runs only the x-dependent part.
- **unrolled** (``sample.onnx``): the schedule and K copies of the step, joined by the Euler update
  ``x += (1 / K) v``, in one graph from the noise ``z`` to the sample ``x``: one session run per batch, and on
  a GPU the sample never leaves the device between steps. It serves requests with exactly K steps; others
  use the hoisted or per-step graphs.

The split is exact (the same nodes on the same values), so the fp32 layouts agree with the per-step graph
to float rounding; :func:`check_layouts` measures it. ``--precision int8`` then quantizes the weights of the
matrix products of every graph to int8 (ONNX Runtime dynamic quantization, for CPU serving) and ``fp16``
converts the graphs to half precision with float32 inputs and outputs (for GPU serving); a reduced-precision
package does not meet the fp32 parity tolerance by construction and is only accepted after the closed-loop
check (``scripts/check-precision.sh``).

The rewritten package keeps ``encoder.onnx`` and ``velocity.onnx``, so an older server still serves it, and
records what it adds in ``policy.json`` ``layouts``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .package import (
    ENCODER_ONNX,
    POLICY_JSON,
    SAMPLE_ONNX,
    SAMPLE_OUTPUT,
    SCHEDULE_ONNX,
    STEP_ONNX,
    T_INPUT,
    V_OUTPUT,
    VELOCITY_ONNX,
    X_INPUT,
    Z_INPUT,
    Layouts,
    PolicySpec,
)

log = logging.getLogger("abp_train.layout")

#: Batch sizes at which the split graph's tensors are observed to tell batch-major ones apart.
PROBE_BATCHES = (2, 3)
#: Name of the symbolic batch axis in the rewritten graphs.
BATCH_DIM = "batch"
#: Largest K an unrolled graph is built for (each step copies the step graph's nodes).
MAX_UNROLLED_STEPS = 64
#: Suffix of the schedule's node names inside the unrolled graph.
SCHEDULE_SUFFIX = "@schedule"
#: Oldest ONNX opset the unrolled graph is built for (``Shape`` with ``start``/``end``).
MIN_UNROLL_OPSET = 15
#: Tolerance of the fp32 layouts against the per-step graph (absolute, normalized units).
LAYOUT_TOLERANCE = 1e-5
#: Precisions a package can be rewritten to.
PRECISIONS = ("fp32", "int8", "fp16")


class LayoutError(ValueError):
    """A velocity graph this module cannot rewrite, with the reason."""


@dataclass
class Split:
    """The velocity graph cut in two: the schedule (no ``x``) and the step (needs ``x``)."""

    schedule: onnx.ModelProto
    step: onnx.ModelProto
    #: Tensors the schedule hands to the step, in schedule output order.
    handed: list[str]
    #: Graph inputs of the schedule other than ``t`` (encoder outputs, repeated K times per batch).
    schedule_conditions: list[str]
    #: Graph inputs of the step other than ``x`` and the handed tensors (encoder outputs; ``t`` if some
    #: x-independent work could not be handed over).
    step_inputs: list[str]


def _check_plain(graph: onnx.GraphProto) -> None:
    for node in graph.node:
        for attr in node.attribute:
            if attr.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS):
                raise LayoutError(f"node {node.name or node.op_type} ({node.op_type}) has a subgraph: control flow is not split")


def _ancestors(wanted: list[str], producers: dict[str, onnx.NodeProto]) -> set[int]:
    """ids of the nodes (among ``producers``) that ``wanted`` tensors are computed from."""
    seen: set[int] = set()
    stack = [n for n in wanted if n in producers]
    while stack:
        node = producers[stack.pop()]
        if id(node) in seen:
            continue
        seen.add(id(node))
        stack.extend(i for i in node.input if i in producers)
    return seen


def _observe(model: onnx.ModelProto, tensors: list[str], batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Evaluates ``model`` on random inputs of ``batch`` rows (onnx's reference evaluator: no runtime
    needed) and returns the values of ``tensors``."""
    from onnx.reference import ReferenceEvaluator

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    inferred = onnx.shape_inference.infer_shapes(probe)
    types = {vi.name: vi.type.tensor_type.elem_type for vi in inferred.graph.value_info}
    outputs = {o.name for o in probe.graph.output}
    for name in tensors:
        if name not in outputs:
            probe.graph.output.append(helper.make_tensor_value_info(name, types.get(name, TensorProto.FLOAT), None))
    feeds = {}
    for inp in probe.graph.input:
        shape = [d.dim_value if d.HasField("dim_value") else batch for d in inp.type.tensor_type.shape.dim]
        if inp.name == T_INPUT:
            feeds[inp.name] = rng.uniform(0.0, 1.0, shape).astype(np.float32)
        else:
            feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)
    values = ReferenceEvaluator(probe).run(tensors, feeds)
    return dict(zip(tensors, values))


def _used_initializers(graph: onnx.GraphProto, nodes: list[onnx.NodeProto]) -> list[onnx.TensorProto]:
    used = {i for n in nodes for i in n.input}
    return [init for init in graph.initializer if init.name in used]


def _value_info(name: str, shape: tuple[int, ...] | list) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [BATCH_DIM, *shape])


def _graph_input(graph: onnx.GraphProto, name: str) -> onnx.ValueInfoProto:
    for inp in graph.input:
        if inp.name == name:
            return inp
    raise LayoutError(f"velocity graph has no input `{name}`")


def _model(graph: onnx.GraphProto, like: onnx.ModelProto) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=list(like.opset_import), producer_name="abp_train.layout")
    model.ir_version = like.ir_version
    onnx.checker.check_model(model)
    return model


def split_velocity(velocity: onnx.ModelProto, seed: int = 0) -> Split:
    """Cuts a per-step velocity graph (inputs ``x``, ``t``, conditions; output ``v``) into schedule + step.

    Every node that depends on ``t`` but not on ``x`` goes into the schedule; the tensors it hands to
    x-dependent nodes become schedule outputs and step inputs when they are float tensors with a leading
    batch axis (observed by running the graph at two batch sizes). Everything else stays in the step: work
    on the condition alone (e.g. a transpose of the cross-attention keys) would cost K copies of the
    condition in the schedule and is cheaper where it was, and a tensor without a batch axis (a shape, a
    constant) is recomputed from its own ancestors.
    """
    graph = velocity.graph
    _check_plain(graph)
    input_names = [i.name for i in graph.input]
    for need in (X_INPUT, T_INPUT):
        if need not in input_names:
            raise LayoutError(f"velocity graph has no input `{need}` (inputs: {input_names})")
    if [o.name for o in graph.output] != [V_OUTPUT]:
        raise LayoutError(f"velocity graph must have the one output `{V_OUTPUT}`")
    depends_on_x = {X_INPUT}
    x_nodes: list[onnx.NodeProto] = []
    other: list[onnx.NodeProto] = []
    for node in graph.node:
        if any(i in depends_on_x for i in node.input if i):
            x_nodes.append(node)
            depends_on_x.update(node.output)
        else:
            other.append(node)
    if V_OUTPUT not in depends_on_x:
        raise LayoutError(f"`{V_OUTPUT}` does not depend on `{X_INPUT}`: nothing to step")
    producers = {o: n for n in other for o in n.output}
    depends_on_t = {T_INPUT}
    for node in other:
        if any(i in depends_on_t for i in node.input if i):
            depends_on_t.update(node.output)
    frontier: list[str] = []
    for node in x_nodes:
        for i in node.input:
            if i in producers and i not in frontier:
                frontier.append(i)

    rng = np.random.default_rng(seed)
    probes = [_observe(velocity, frontier, b, rng) for b in PROBE_BATCHES]
    handed, recomputed, shapes = [], [], {}
    for name in frontier:
        values = [p[name] for p in probes]
        batch_major = name in depends_on_t and all(
            v.dtype == np.float32 and v.ndim >= 1 and v.shape[0] == b for v, b in zip(values, PROBE_BATCHES)
        ) and values[0].shape[1:] == values[1].shape[1:]
        if batch_major:
            handed.append(name)
            shapes[name] = values[0].shape[1:]
        else:
            recomputed.append(name)
    if not handed:
        raise LayoutError("no x-independent batch-major work to hoist: the per-step graph is already minimal")

    sched_ids = _ancestors(handed, producers)
    sched_nodes = [n for n in other if id(n) in sched_ids]
    sched_used = {i for n in sched_nodes for i in n.input}
    sched_inputs = [i for i in graph.input if i.name in sched_used]
    if X_INPUT in sched_used:
        raise LayoutError("internal: the schedule reads x")
    schedule_graph = helper.make_graph(
        sched_nodes,
        "schedule",
        [_graph_input(graph, i.name) for i in sched_inputs],
        [_value_info(n, shapes[n]) for n in handed],
        initializer=_used_initializers(graph, sched_nodes),
    )

    recompute_ids = _ancestors(recomputed, producers)
    step_nodes = [n for n in graph.node if id(n) in recompute_ids or n in x_nodes]
    step_used = {i for n in step_nodes for i in n.input}
    kept_inputs = [i for i in graph.input if i.name in step_used and i.name != X_INPUT]
    step_graph = helper.make_graph(
        step_nodes,
        "step",
        [_graph_input(graph, X_INPUT), *[_value_info(n, shapes[n]) for n in handed], *kept_inputs],
        list(graph.output),
        initializer=_used_initializers(graph, step_nodes),
    )
    return Split(
        schedule=_model(schedule_graph, velocity),
        step=_model(step_graph, velocity),
        handed=handed,
        schedule_conditions=[i.name for i in sched_inputs if i.name != T_INPUT],
        step_inputs=[i.name for i in kept_inputs],
    )


class _Namer:
    """Fresh tensor and node names for the copies of the unrolled graph."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.count = 0

    def add(self, op: str, inputs: list[str], out: str, **attrs) -> str:
        self.count += 1
        self.nodes.append(helper.make_node(op, inputs, [out], name=f"unroll/{op}_{self.count}", **attrs))
        return out

    def const(self, name: str, value: np.ndarray) -> str:
        return self.add("Constant", [], name, value=numpy_helper.from_array(value, name))

    def copy(self, nodes: list[onnx.NodeProto], rename: dict[str, str], suffix: str, keep: set[str]) -> None:
        """Appends ``nodes`` with every tensor not in ``keep`` (initializers, graph inputs) renamed."""
        for node in nodes:
            new = onnx.NodeProto()
            new.CopyFrom(node)
            new.name = f"{node.name or node.op_type}{suffix}"
            for field in (new.input, new.output):
                for k, name in enumerate(field):
                    if not name or name in keep:
                        continue
                    if name not in rename:
                        rename[name] = f"{name}{suffix}"
                    field[k] = rename[name]
            self.nodes.append(new)


def unroll(split: Split, velocity: onnx.ModelProto, steps: int) -> onnx.ModelProto:
    """``sample.onnx``: noise ``z`` [B, N, D] and the encoder outputs in, the K-step Euler sample ``x`` out.

    The schedule runs once on the K step times for all rows (step-major, as the server runs it), its
    outputs are split into K slices of B rows, and each step is a copy of the step graph followed by
    ``x += (1 / K) v`` in float32, the server's order of operations.
    """
    if not 1 <= steps <= MAX_UNROLLED_STEPS:
        raise LayoutError(f"unrolled steps must be in 1..={MAX_UNROLLED_STEPS}, got {steps}")
    opset = next((o.version for o in velocity.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < MIN_UNROLL_OPSET:
        raise LayoutError(f"unrolling needs opset {MIN_UNROLL_OPSET} or later (Shape start/end), the graph has {opset}")
    sched, step = split.schedule.graph, split.step.graph
    x_info = _graph_input(step, X_INPUT)
    x_shape = [d.dim_value for d in x_info.type.tensor_type.shape.dim][1:]
    if any(d <= 0 for d in x_shape):
        raise LayoutError(f"`{X_INPUT}` needs fixed non-batch dimensions, got {x_shape}")
    inits = {i.name: i for i in list(sched.initializer) + list(step.initializer)}
    conditions = sorted(set(split.schedule_conditions) | {n for n in split.step_inputs if n != T_INPUT})
    keep = set(inits) | set(conditions)
    b = _Namer()
    b.add("Shape", [Z_INPUT], "unroll/batch", start=0, end=1)
    k_vec = b.const("unroll/k", np.array([steps], dtype=np.int64))
    times = (np.arange(steps, dtype=np.float32) / np.float32(steps)).reshape(steps, 1)
    t_grid = b.add("Expand", [b.const("unroll/times", times), b.add("Concat", [k_vec, "unroll/batch"], "unroll/kb", axis=0)], "unroll/t_grid")
    t_all = b.add("Reshape", [t_grid, b.const("unroll/flat", np.array([-1], dtype=np.int64))], "unroll/t_all")
    rename = {T_INPUT: t_all}
    for name in split.schedule_conditions:
        rank = len(_graph_input(velocity.graph, name).type.tensor_type.shape.dim)
        reps = np.array([steps] + [1] * (rank - 1), dtype=np.int64)
        rename[name] = b.add("Tile", [name, b.const(f"unroll/reps/{name}", reps)], f"unroll/tiled/{name}")
    sched_keep = set(inits)
    b.copy(list(sched.node), rename, SCHEDULE_SUFFIX, sched_keep)
    # K slices of B rows each (the `split` input form, opset 13 on).
    lengths = b.add("Expand", ["unroll/batch", k_vec], "unroll/lengths")
    per_step = {}
    for name in split.handed:
        outs = [f"{name}@slice{i}" for i in range(steps)]
        b.nodes.append(helper.make_node("Split", [rename[name], lengths], outs, name=f"unroll/split/{name}", axis=0))
        per_step[name] = outs
    dt = b.const("unroll/dt", np.array(np.float32(1.0) / np.float32(steps), dtype=np.float32))
    x = Z_INPUT
    for i in range(steps):
        rename_i = {X_INPUT: x}
        for name in split.handed:
            rename_i[name] = per_step[name][i]
        if T_INPUT in split.step_inputs:
            t_i = np.array([np.float32(i) / np.float32(steps)], dtype=np.float32)
            rename_i[T_INPUT] = b.add("Expand", [b.const(f"unroll/t{i}", t_i), "unroll/batch"], f"unroll/t@{i}")
        b.copy(list(step.node), rename_i, f"@{i}", keep)
        v = rename_i[V_OUTPUT]
        x = b.add("Add", [x, b.add("Mul", [dt, v], f"unroll/dv@{i}")], f"unroll/x@{i + 1}")
    b.add("Identity", [x], SAMPLE_OUTPUT)
    inputs = [helper.make_tensor_value_info(Z_INPUT, TensorProto.FLOAT, [BATCH_DIM, *x_shape])]
    inputs += [_graph_input(velocity.graph, n) for n in conditions]
    graph = helper.make_graph(
        b.nodes,
        "sample",
        inputs,
        [helper.make_tensor_value_info(SAMPLE_OUTPUT, TensorProto.FLOAT, [BATCH_DIM, *x_shape])],
        initializer=list(inits.values()),
    )
    return _model(graph, velocity)


def _quantize_int8(src: Path, dst: Path) -> None:
    """Dynamic int8 quantization of the weights of the linear layers (MatMul); activations, and the
    convolutions of a camera backbone, stay float."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(src))
    # The exporter's shape hints can disagree with the quantizer's own inference; they are only hints.
    del model.graph.value_info[:]
    # The schedule's part of the unrolled graph runs once per chunk: int8 there saves no weight traffic
    # worth its error (the modulation scales every block).
    keep_float = [n.name for n in model.graph.node if n.name.endswith(SCHEDULE_SUFFIX)]
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        onnx.save(model, str(pre))
        quantize_dynamic(
            str(pre),
            str(dst),
            weight_type=QuantType.QInt8,
            # Per output channel, and 7-bit weights: on x86 without VNNI the u8 x s8 products of full 8-bit
            # weights saturate (measured on the demo policy: 0.17 max error against 0.010 with these).
            per_channel=True,
            reduce_range=True,
            op_types_to_quantize=["MatMul"],
            nodes_to_exclude=keep_float,
        )


def _convert_fp16(src: Path, dst: Path) -> None:
    """Half-precision weights and arithmetic; the graph's inputs and outputs stay float32 (the contract)."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True, disable_shape_infer=False)
    onnx.save(model, str(dst))


def reduce_precision(path: Path, precision: str) -> None:
    """Rewrites the graph at ``path`` in place to ``precision`` (``fp32`` leaves it as it is)."""
    if precision == "fp32":
        return
    if precision not in PRECISIONS:
        raise LayoutError(f"precision {precision!r} is not one of {PRECISIONS}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / path.name
        (_quantize_int8 if precision == "int8" else _convert_fp16)(path, out)
        shutil.move(str(out), str(path))


def write_layouts(
    package: Path,
    out: Path | None = None,
    unrolled_steps: int | None = None,
    precision: str = "fp32",
) -> Path:
    """Adds ``schedule.onnx`` + ``step.onnx`` (and ``sample.onnx`` with ``unrolled_steps``) to a package.

    ``out`` (default: the package itself) receives a copy of the package with the new graphs and
    ``policy.json`` ``layouts``; with a reduced ``precision`` every graph of the copy is converted.
    """
    package = Path(package)
    out = Path(out) if out is not None else package
    spec = PolicySpec.read(package)
    if spec.layouts is not None and spec.layouts.precision != "fp32":
        raise LayoutError(f"{package} is already {spec.layouts.precision}: start from the fp32 package")
    velocity = onnx.load(str(package / VELOCITY_ONNX))
    split = split_velocity(velocity)
    steps = unrolled_steps
    sample = unroll(split, velocity, steps) if steps else None
    if out != package:
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(package, out)
    onnx.save(split.schedule, str(out / SCHEDULE_ONNX))
    onnx.save(split.step, str(out / STEP_ONNX))
    (out / SAMPLE_ONNX).unlink(missing_ok=True)
    if sample is not None:
        onnx.save(sample, str(out / SAMPLE_ONNX))
    graphs = [ENCODER_ONNX, VELOCITY_ONNX, SCHEDULE_ONNX, STEP_ONNX] + ([SAMPLE_ONNX] if sample is not None else [])
    for name in graphs:
        # int8: the schedule runs once per chunk (see _quantize_int8); fp16 converts everything.
        if not (precision == "int8" and name == SCHEDULE_ONNX):
            reduce_precision(out / name, precision)
    spec.layouts = Layouts(hoisted=True, unrolled_steps=steps, precision=precision)
    spec.write(out)
    _note_in_readme(out / "README.md", spec.layouts, package)
    log.info(
        "%s: schedule hands %d tensors to the step (%d schedule conditions, step inputs %s)",
        out,
        len(split.handed),
        len(split.schedule_conditions),
        split.step_inputs,
    )
    return out


#: Heading of the README section :func:`write_layouts` writes (replaced when it is run again).
README_SECTION = "## Layouts (python -m abp_train.layout)"


def _note_in_readme(readme: Path, layouts: Layouts, source: Path) -> None:
    """Appends (or replaces) a short section saying which graphs were added, from what."""
    text = readme.read_text() if readme.exists() else ""
    text = text.split(README_SECTION)[0].rstrip("\n")
    unrolled = f"; `sample.onnx` runs {layouts.unrolled_steps} Euler steps in one graph" if layouts.unrolled_steps else ""
    section = (
        f"{README_SECTION}\n\n"
        f"`schedule.onnx` + `step.onnx` (hoisted){unrolled}; every graph in {layouts.precision}. Made from"
        f" `{source.name}/velocity.onnx` by graph surgery (docs/model-package.md, \"Layouts\"); `velocity.onnx`"
        f" stays for servers that read only the per-step layout.\n"
    )
    readme.write_text((text + "\n\n" if text else "") + section)


@dataclass
class LayoutParity:
    """Largest absolute differences of each layout's K-step sample from the per-step graphs' (normalized)."""

    hoisted_max_abs: float
    unrolled_max_abs: float | None
    steps: int

    def ok(self, tol: float = LAYOUT_TOLERANCE) -> bool:
        """Whether every layout is within ``tol``."""
        return max(self.hoisted_max_abs, self.unrolled_max_abs or 0.0) <= tol


def sessions(package: Path, names: list[str], threads: int = 1) -> dict:
    """ONNX Runtime CPU sessions of the named graphs of a package, by file name."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return {n: ort.InferenceSession(str(package / n), opts, providers=["CPUExecutionProvider"]) for n in names}


def hoisted_sample(schedule, step, condition: dict[str, np.ndarray], z: np.ndarray, steps: int) -> np.ndarray:
    """The server's hoisted sampler on ONNX Runtime sessions: schedule once on B x K rows, K step runs."""
    b = z.shape[0]
    feeds = {T_INPUT: np.repeat(np.arange(steps, dtype=np.float32) / np.float32(steps), b)}
    for inp in schedule.get_inputs():
        if inp.name != T_INPUT:
            value = condition[inp.name]
            feeds[inp.name] = np.tile(value, (steps,) + (1,) * (value.ndim - 1))
    handed = dict(zip([o.name for o in schedule.get_outputs()], schedule.run(None, feeds)))
    x = z.astype(np.float32)
    dt = np.float32(1.0) / np.float32(steps)
    step_inputs = [i.name for i in step.get_inputs()]
    for i in range(steps):
        feeds = {X_INPUT: x}
        for name in step_inputs:
            if name in handed:
                feeds[name] = handed[name][i * b : (i + 1) * b]
            elif name == T_INPUT:
                feeds[name] = np.full((b,), np.float32(i) / np.float32(steps), dtype=np.float32)
            elif name != X_INPUT:
                feeds[name] = condition[name]
        v = step.run([V_OUTPUT], feeds)[0]
        x = x + dt * v
    return x


def unrolled_sample(sample, condition: dict[str, np.ndarray], z: np.ndarray) -> np.ndarray:
    """``sample.onnx`` run once."""
    feeds = {Z_INPUT: z.astype(np.float32)}
    for inp in sample.get_inputs():
        if inp.name != Z_INPUT:
            feeds[inp.name] = condition[inp.name]
    return sample.run([SAMPLE_OUTPUT], feeds)[0]


def example_inputs(spec: PolicySpec, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Random encoder inputs of the package's shapes: state in [-1, 1], images in [0, 1], extras uniform
    in their recorded range (else [-1, 1])."""
    inputs = [rng.uniform(-1.0, 1.0, (batch, spec.state_history, spec.state_dim)).astype(np.float32)]
    if spec.cameras:
        cam = spec.cameras[0]
        inputs.append(rng.uniform(0.0, 1.0, (batch, len(spec.cameras), 3, cam["height"], cam["width"])).astype(np.float32))
    for extra in spec.extras:
        shape = (batch, *extra["shape"])
        if "min" in extra:
            low = np.asarray(extra["min"], dtype=np.float32).reshape(extra["shape"])
            high = np.asarray(extra["max"], dtype=np.float32).reshape(extra["shape"])
            inputs.append((low + (high - low) * rng.uniform(0.0, 1.0, shape)).astype(np.float32))
        else:
            inputs.append(rng.uniform(-1.0, 1.0, shape).astype(np.float32))
    return inputs


def per_step_sample(velocity, condition: dict[str, np.ndarray], z: np.ndarray, steps: int) -> np.ndarray:
    """The per-step sampler: ``velocity.onnx`` K times, ``x += (1 / K) v``."""
    x = z.astype(np.float32)
    b = x.shape[0]
    dt = np.float32(1.0) / np.float32(steps)
    for i in range(steps):
        t = np.full((b,), np.float32(i) / np.float32(steps), dtype=np.float32)
        v = velocity.run([V_OUTPUT], {X_INPUT: x, T_INPUT: t, **condition})[0]
        x = x + dt * v
    return x


def check_layouts(reference: Path, candidate: Path | None = None, batch_sizes=(1, 3, 8), seed: int = 0) -> LayoutParity:
    """Compares the hoisted (and unrolled) sampler of ``candidate`` (default: ``reference``) with the
    per-step sampler of ``reference`` on random observations and noise."""
    reference = Path(reference)
    candidate = Path(candidate) if candidate is not None else reference
    spec = PolicySpec.read(candidate)
    if spec.layouts is None:
        raise LayoutError(f"{candidate}/policy.json has no layouts")
    ref = sessions(reference, [ENCODER_ONNX, VELOCITY_ONNX])
    names = [ENCODER_ONNX, SCHEDULE_ONNX, STEP_ONNX] + ([SAMPLE_ONNX] if spec.layouts.unrolled_steps else [])
    cand = sessions(candidate, names)
    steps = spec.layouts.unrolled_steps or spec.sampler_steps
    rng = np.random.default_rng(seed)

    def encode(enc, obs):
        outs = enc.run(None, dict(zip(spec.encoder_input_names(), obs)))
        return dict(zip([o.name for o in enc.get_outputs()], outs))

    hoisted_err, unrolled_err = 0.0, 0.0 if spec.layouts.unrolled_steps else None
    for b in batch_sizes:
        obs = example_inputs(spec, b, rng)
        z = rng.standard_normal((b, spec.num_control_points, spec.action_dim)).astype(np.float32)
        want = per_step_sample(ref[VELOCITY_ONNX], encode(ref[ENCODER_ONNX], obs), z, steps)
        condition = encode(cand[ENCODER_ONNX], obs)
        got = hoisted_sample(cand[SCHEDULE_ONNX], cand[STEP_ONNX], condition, z, steps)
        hoisted_err = max(hoisted_err, float(np.abs(got - want).max()))
        if unrolled_err is not None:
            got = unrolled_sample(cand[SAMPLE_ONNX], condition, z)
            unrolled_err = max(unrolled_err, float(np.abs(got - want).max()))
    return LayoutParity(hoisted_err, unrolled_err, steps)


def main(argv: list[str] | None = None) -> int:
    """CLI: add the hoisted (and unrolled) layouts to a package and check them against its per-step graph."""
    parser = argparse.ArgumentParser(prog="python -m abp_train.layout", description=__doc__.split("\n\n")[0])
    parser.add_argument("--package", type=Path, required=True, help="an fp32 package with velocity.onnx")
    parser.add_argument("--out", type=Path, help="write a copy here (default: add the graphs in place)")
    parser.add_argument("--unrolled-steps", type=int, help="also write sample.onnx for this K (default: none)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32", help="convert every graph (default fp32)")
    parser.add_argument("--no-check", action="store_true", help="skip the ONNX Runtime check against velocity.onnx")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("abp_train").setLevel(logging.INFO)
    reference = args.package
    try:
        out = write_layouts(args.package, args.out, args.unrolled_steps, args.precision)
        if args.no_check:
            print(f"{out}: {args.precision} layouts written (not checked)")
            return 0
        report = check_layouts(reference, out)
    except LayoutError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    unrolled = "" if report.unrolled_max_abs is None else f", unrolled {report.unrolled_max_abs:.2e}"
    print(f"{out}: {args.precision}, K = {report.steps}: hoisted {report.hoisted_max_abs:.2e}{unrolled} from the per-step sample")
    if args.precision == "fp32" and not report.ok():
        print(f"error: a layout differs from the per-step graph by more than {LAYOUT_TOLERANCE:.0e}", file=sys.stderr)
        return 1
    if args.precision != "fp32":
        print(
            f"{args.precision} does not meet the fp32 tolerance {LAYOUT_TOLERANCE:.0e} by construction: accept it only"
            f" after scripts/check-precision.sh {reference} {out} passes"
        )
    sizes = {p.name: p.stat().st_size for p in sorted(Path(out).glob("*.onnx"))}
    print("graphs: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
