"""Export a trained policy to a model package and check ONNX against PyTorch.

``python -m abp_train.export --checkpoint OUT/checkpoints/best.pt --out models/NAME`` writes
``encoder.onnx``, ``velocity.onnx`` and ``policy.json`` (DESIGN.md "Model package") with the dynamo
exporter (``torch.onnx.export(..., dynamo=True)``) and a dynamic batch dimension on every input and output,
then runs the parity check: encoder outputs and velocity output of ONNX Runtime equal PyTorch's to 1e-4,
and the Euler sampler run on the ONNX sessions gives the same denormalized control points as the PyTorch
sampler from the same noise.

The encoder's outputs are ``cond`` [B, hidden] and ``cross_k_i`` / ``cross_v_i`` [B, heads, M, head_dim]
for each DiT block i: the cross-attention keys and values of the condition tokens, computed once per
request instead of once per denoising step.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .flow import euler_sample
from .layout import per_step_sample, sessions
from .onnx_export import EXAMPLE_BATCH, batch_dim, export_onnx
from .model import ABPolicyModel, Condition, condition_names
from .package import (
    ENCODER_ONNX,
    T_INPUT,
    V_OUTPUT,
    VELOCITY_ONNX,
    X_INPUT,
    PolicySpec,
)

log = logging.getLogger("abp_train.export")

#: Tolerance of the ONNX-vs-PyTorch parity check (absolute, in normalized units / action units).
PARITY_TOLERANCE = 1e-4


class EncoderGraph(nn.Module):
    """The exported encoder: positional inputs in :meth:`PolicySpec.encoder_input_names` order."""

    def __init__(self, model: ABPolicyModel) -> None:
        super().__init__()
        self.model = model
        self.has_images = bool(model.cfg.cameras)
        self.extra_names = list(model.cfg.extras)

    def forward(self, state: torch.Tensor, *rest: torch.Tensor) -> tuple[torch.Tensor, ...]:
        images = rest[0] if self.has_images else None
        extra_values = rest[1:] if self.has_images else rest
        extras = dict(zip(self.extra_names, extra_values))
        return tuple(self.model.encode(state, images, extras).flat())


class VelocityGraph(nn.Module):
    """The exported velocity model: ``x``, ``t``, then the encoder outputs in :func:`condition_names` order."""

    def __init__(self, model: ABPolicyModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, t: torch.Tensor, *condition: torch.Tensor) -> torch.Tensor:
        return self.model.velocity(x, t, Condition.from_flat(list(condition)))


def example_observation(spec: PolicySpec, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
    """Random encoder inputs of the package's shapes: state in [-1, 1], images in [0, 1], extras in the
    range the encoder was normalized for (uniform in [-1, 1] after normalization)."""
    inputs = [torch.rand((batch, spec.state_history, spec.state_dim), generator=generator) * 2 - 1]
    if spec.cameras:
        cam = spec.cameras[0]
        shape = (batch, len(spec.cameras), 3, cam["height"], cam["width"])
        inputs.append(torch.rand(shape, generator=generator))
    for extra in spec.extras:
        inputs.append(torch.rand((batch, *extra["shape"]), generator=generator) * 2 - 1)
    return inputs


def _raw_extras(model: ABPolicyModel, inputs: list[torch.Tensor], spec: PolicySpec) -> list[torch.Tensor]:
    """Map extras given in normalized units back to the raw units the encoder expects."""
    first = 2 if spec.cameras else 1
    out = list(inputs[:first])
    for extra, value in zip(spec.extras, inputs[first:]):
        low = getattr(model.encoder, f"extra_low_{extra['name']}")
        high = getattr(model.encoder, f"extra_high_{extra['name']}")
        flat = value.reshape(value.shape[0], -1)
        out.append(((flat + 1) * 0.5 * (high - low) + low).reshape(value.shape))
    return out


def _export(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str]) -> None:
    """Dynamo export with a symbolic batch dimension on every input; weights stored inside the file."""
    batch = batch_dim()
    # The forward signatures are (first, [second,] *rest): a non-empty varargs group is one nested entry.
    n_fixed = 2 if isinstance(module, VelocityGraph) else 1
    dynamic = tuple({0: batch} for _ in range(n_fixed))
    if len(args) > n_fixed:
        dynamic += (tuple({0: batch} for _ in args[n_fixed:]),)
    export_onnx(module, args, path, input_names, output_names, dynamic)


def check_spec_matches_model(model: ABPolicyModel, spec: PolicySpec) -> None:
    """Refuse a policy.json that describes another network than the one exported (ValueError names it)."""
    cfg = model.cfg
    pairs = {
        "action_dim": (spec.action_dim, cfg.action_dim),
        "num_control_points": (spec.num_control_points, cfg.num_control_points),
        "state_dim": (spec.state_dim, cfg.state_dim),
        "state_history": (spec.state_history, cfg.state_history),
        "extras": ([(e["name"], list(e["shape"])) for e in spec.extras], [(k, v) for k, v in cfg.extras.items()]),
        "cameras": (
            [(c["name"], c["width"], c["height"]) for c in spec.cameras],
            [(c.name, c.width, c.height) for c in cfg.cameras],
        ),
    }
    for key, (in_spec, in_model) in pairs.items():
        if in_spec != in_model:
            raise ValueError(f"policy.json {key} is {in_spec} but the model has {in_model}")


def export_package(model: ABPolicyModel, spec: PolicySpec, out_dir: Path) -> Path:
    """Write encoder.onnx, velocity.onnx and policy.json for a model into out_dir (created if needed)."""
    check_spec_matches_model(model, spec)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    gen = torch.Generator().manual_seed(0)
    enc = EncoderGraph(model).eval()
    vel = VelocityGraph(model).eval()
    obs = _raw_extras(model, example_observation(spec, EXAMPLE_BATCH, gen), spec)
    names = condition_names(model.cfg.depth)
    with torch.no_grad():
        condition = enc(*obs)
    started = time.perf_counter()
    _export(enc, tuple(obs), out_dir / ENCODER_ONNX, spec.encoder_input_names(), names)
    x = torch.randn((EXAMPLE_BATCH, spec.num_control_points, spec.action_dim), generator=gen)
    t = torch.rand((EXAMPLE_BATCH,), generator=gen)
    _export(vel, (x, t, *condition), out_dir / VELOCITY_ONNX, [X_INPUT, T_INPUT, *names], [V_OUTPUT])
    spec.write(out_dir)
    log.info("exported %s in %.1f s", out_dir, time.perf_counter() - started)
    return out_dir


@dataclass
class ParityReport:
    """Largest absolute differences between ONNX Runtime and PyTorch over the checked batch sizes
    (encoder outputs, one velocity evaluation, and the K-step sampled control points in normalized units)."""

    batch_sizes: list[int]
    encoder_max_abs: float
    velocity_max_abs: float
    sampled_max_abs: float

    def ok(self, tol: float = PARITY_TOLERANCE) -> bool:
        """Whether every difference is within tol."""
        return max(self.encoder_max_abs, self.velocity_max_abs, self.sampled_max_abs) <= tol


def load_sessions(package_dir: Path, threads: int = 1):
    """ONNX Runtime CPU sessions (encoder, velocity) of a package."""
    found = sessions(Path(package_dir), [ENCODER_ONNX, VELOCITY_ONNX], threads)
    return found[ENCODER_ONNX], found[VELOCITY_ONNX]


def onnx_sample_normalized(enc, vel, spec: PolicySpec, inputs: list[np.ndarray], z: np.ndarray, steps: int) -> np.ndarray:
    """The server's sampler on ONNX Runtime sessions: encoder once, K Euler steps (normalized units)."""
    outs = enc.run(None, dict(zip(spec.encoder_input_names(), inputs)))
    condition = {o.name: v for o, v in zip(enc.get_outputs(), outs)}
    return per_step_sample(vel, condition, z, steps)


def onnx_sample(enc, vel, spec: PolicySpec, inputs: list[np.ndarray], z: np.ndarray, steps: int) -> np.ndarray:
    """:func:`onnx_sample_normalized`, denormalized to action units as the server answers."""
    return spec.denormalize_action(onnx_sample_normalized(enc, vel, spec, inputs, z, steps).astype(np.float64))


def check_parity(
    model: ABPolicyModel,
    spec: PolicySpec,
    package_dir: Path,
    batch_sizes: tuple[int, ...] = (1, 3, 8),
    seed: int = 0,
) -> ParityReport:
    """Compare the package's ONNX graphs with the PyTorch model on random observations and noise."""
    enc_sess, vel_sess = load_sessions(package_dir)
    model = model.eval().cpu()
    gen = torch.Generator().manual_seed(seed)
    enc_err = vel_err = smp_err = 0.0
    steps = spec.sampler_steps
    for b in batch_sizes:
        inputs = _raw_extras(model, example_observation(spec, b, gen), spec)
        feeds = dict(zip(spec.encoder_input_names(), [i.numpy() for i in inputs]))
        onnx_cond = enc_sess.run(None, feeds)
        with torch.no_grad():
            condition = EncoderGraph(model)(*inputs)
        enc_err = max(enc_err, *(float(np.abs(o - r.numpy()).max()) for o, r in zip(onnx_cond, condition)))
        x = torch.randn((b, spec.num_control_points, spec.action_dim), generator=gen)
        t = torch.rand((b,), generator=gen)
        names = [o.name for o in enc_sess.get_outputs()]
        v_onnx = vel_sess.run([V_OUTPUT], {X_INPUT: x.numpy(), T_INPUT: t.numpy(), **dict(zip(names, onnx_cond))})[0]
        with torch.no_grad():
            v_ref = VelocityGraph(model)(x, t, *condition)
        vel_err = max(vel_err, float(np.abs(v_onnx - v_ref.numpy()).max()))
        z = torch.randn((b, spec.num_control_points, spec.action_dim), generator=gen)
        with torch.no_grad():
            cond = Condition.from_flat(list(condition))
            ref = euler_sample(lambda xx, tt: model.velocity(xx, tt, cond), z, steps)
        onnx_points = onnx_sample_normalized(enc_sess, vel_sess, spec, [i.numpy() for i in inputs], z.numpy(), steps)
        smp_err = max(smp_err, float(np.abs(onnx_points - ref.numpy()).max()))
    return ParityReport(list(batch_sizes), enc_err, vel_err, smp_err)


def main(argv: list[str] | None = None) -> int:
    """CLI: export a checkpoint to a package and check parity."""
    from .train import load_checkpoint

    parser = argparse.ArgumentParser(prog="python -m abp_train.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint written by abp_train.train")
    parser.add_argument("--out", type=Path, required=True, help="package directory to write")
    parser.add_argument("--name", help="policy name (default: the checkpoint's)")
    parser.add_argument("--version", help="policy version (default: the checkpoint's)")
    parser.add_argument("--steps", type=int, help="default denoising steps in policy.json")
    parser.add_argument("--no-check", action="store_true", help="skip the ONNX Runtime parity check")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("abp_train").setLevel(logging.INFO)
    model, spec, _ = load_checkpoint(args.checkpoint)
    if args.name:
        spec.name = args.name
    if args.version:
        spec.version = args.version
    if args.steps:
        spec.sampler_steps = args.steps
    export_package(model, spec, args.out)
    if not args.no_check:
        report = check_parity(model, spec, args.out)
        print(
            f"parity (batch {report.batch_sizes}): encoder {report.encoder_max_abs:.2e},"
            f" velocity {report.velocity_max_abs:.2e}, sampled control points {report.sampled_max_abs:.2e}"
            f" (tolerance {PARITY_TOLERANCE:.0e})"
        )
        if not report.ok():
            print("error: ONNX and PyTorch disagree beyond the tolerance", file=sys.stderr)
            return 1
    sizes = {p.name: p.stat().st_size for p in Path(args.out).iterdir()}
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sorted(sizes.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
