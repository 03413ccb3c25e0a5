"""Import a LeRobot policy as a raw-chunk model package.

``python -m abp_train.import_lerobot --checkpoint DIR --out models/NAME`` reads a LeRobot 0.4.4
``pretrained_model`` directory (config, weights, normalization statistics; :mod:`abp_train.lerobot_checkpoint`)
with the pip ``lerobot`` package, exports its chunk graph (:mod:`abp_train.lerobot_chunk`) with the dynamo
exporter, checks the ONNX graph against the PyTorch module in ONNX Runtime (``PARITY_TOLERANCE`` in
normalized action units) and the spline fit of abp-server's load-time probe against ``raw_chunk.fit``, and
only then writes ``chunk.onnx``, ``policy.json`` and a README into ``--out``. A refused checkpoint prints one
line and writes nothing.

- ACT: the whole ``chunk_size`` chunk from the observation's tick (``start_steps`` 0), one forward pass.
- Diffusion Policy: the DDIM loop in one graph, initial noise ``noise`` [B, horizon, D] (``raw_chunk.noise``:
  abp-server draws it per request, seeded); the chunk is what LeRobot's ``predict_action_chunk`` returns,
  ``n_action_steps`` actions from the observation's tick. A DDPM checkpoint draws fresh noise inside every
  step and is refused unless ``--scheduler ddim`` samples it with LeRobot's DDIM scheduler (eta 0) instead.

The package's spline is P = 0, H = H' (the chunk's length), N = ``--control-points``, cubic; its
normalization ranges are the statistics' min / max (mean +- 3 std where a feature has no min / max).
``--degree 1 --control-points H'`` makes the spline a polyline through every raw action (its knots fall on
the action steps, so each control point is the action itself): the package executes LeRobot's chunk as
it is, the baseline of executing raw (a cubic with N = H' interpolates too, but its control points swing
far outside the action range on an uneven chunk, and the client refuses those).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from .import_cli import run_import
from .onnx_export import EXAMPLE_BATCH, export_onnx
from .lerobot_checkpoint import (
    ACTION_KEY,
    IMAGE_KEY_PREFIX,
    STATE_KEY,
    SUPPORTED_LEROBOT_VERSION,
    ImportRefused,
    LerobotCheckpoint,
    load_checkpoint,
)
from .package import ACTIONS_OUTPUT, CHUNK_ONNX, IMAGES_INPUT, NOISE_INPUT, STATE_INPUT, PolicySpec, RawChunk

#: Tolerance of the ONNX-vs-PyTorch parity check, in normalized action units ([-1, 1] over the range).
PARITY_TOLERANCE = 1e-4
#: Batch sizes of the parity check (the exported batch axis is symbolic).
PARITY_BATCHES = (1, 3)
#: Seed of abp-server's load-time probe noise (server/src/engine.rs PROBE_SEED) and its grey level.
PROBE_SEED = 0
PROBE_GREY = 0.5
#: Spline degree of a package (``--degree``): cubic, or 1 (a polyline, with N = H' the raw chunk itself).
DEGREE = 3
DEGREES = (1, 3)
#: Default control points (at most the chunk's length).
DEFAULT_CONTROL_POINTS = 8
#: Default bounds on the probe's fit residual, as fractions of the narrowest action range.
DEFAULT_FIT_RMS_FRACTION = 0.05
DEFAULT_FIT_ABS_FRACTION = 0.25
#: Where a feature without min / max statistics gets its range: mean +- this many std.
STD_RANGE = 3.0
#: A range narrower than this (a constant feature) is widened to +-1 around its value.
MIN_RANGE_WIDTH = 1e-6


def _range(stats: dict[str, dict[str, np.ndarray]], key: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The [min, max] abp normalizes ``key`` over: LeRobot's min / max, else mean +- 3 std."""
    s = stats.get(key, {})
    if "min" in s and "max" in s:
        lo, hi = np.asarray(s["min"], np.float64).reshape(-1), np.asarray(s["max"], np.float64).reshape(-1)
    elif "mean" in s and "std" in s:
        mean, std = np.asarray(s["mean"], np.float64).reshape(-1), np.asarray(s["std"], np.float64).reshape(-1)
        lo, hi = mean - STD_RANGE * std, mean + STD_RANGE * std
    else:
        raise ImportRefused(f"{key} has no min/max or mean/std statistics: abp's [-1, 1] range cannot be set")
    if lo.shape != (dim,) or hi.shape != (dim,):
        raise ImportRefused(f"the statistics of {key} have {lo.size} values, the feature has {dim}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise ImportRefused(f"the statistics of {key} are not a finite range")
    flat = hi - lo < MIN_RANGE_WIDTH
    lo, hi = np.where(flat, lo - 1.0, lo), np.where(flat, hi + 1.0, hi)
    # policy.json stores float32: bake exactly the values the server reads.
    return lo.astype(np.float32).astype(np.float64), hi.astype(np.float32).astype(np.float64)


def _cameras(ckpt: LerobotCheckpoint) -> list[dict]:
    cams = []
    for key in ckpt.image_keys:
        shape = tuple(int(v) for v in ckpt.config.image_features[key].shape)
        if len(shape) != 3 or shape[0] != 3:
            raise ImportRefused(f"{key} has shape {list(shape)}: only RGB images [3, H, W] are supported")
        cams.append({"name": key.removeprefix(IMAGE_KEY_PREFIX), "width": shape[2], "height": shape[1]})
    if len({(c["width"], c["height"]) for c in cams}) > 1:
        raise ImportRefused("the cameras differ in size: abp's images input holds one size for all cameras")
    if not cams:
        raise ImportRefused("the policy has no camera input")
    return cams


def chunk_shape(ckpt: LerobotCheckpoint) -> tuple[int, tuple[int, int] | None, int]:
    """(chunk_steps H', noise shape or None, state_history) of a checkpoint's chunk graph."""
    cfg = ckpt.config
    if ckpt.policy_type == "act":
        return int(cfg.chunk_size), None, 1
    return int(cfg.n_action_steps), (int(cfg.horizon), ckpt.action_dim), int(cfg.n_obs_steps)


#: CCR's free control points in an imported package. LeRobot's chunks start at the observation (P = 0), so
#: the executed window ``[0, u_sw)`` holds only the actions commanded between the observation and the
#: switch: one at the shortest round trip. With the last free point held by the penalty (w > 0), n_free - 1
#: samples determine the free points, so 2 is what one sample can refit. With the default 4 no chunk of
#: a 15 ms round trip could be refitted: the client ran every one as predicted (449 of 449 in two
#: episodes of the ACT of docs/paper-results.md) and gave the episodes up as faults.
IMPORTED_CCR_N_FREE = 2


def make_spec(ckpt: LerobotCheckpoint, args: argparse.Namespace) -> PolicySpec:
    """policy.json of the imported package."""
    chunk_steps, noise, history = chunk_shape(ckpt)
    n = args.control_points or min(DEFAULT_CONTROL_POINTS, chunk_steps)
    degree = args.degree
    if not degree + 1 <= n <= chunk_steps:
        raise ImportRefused(f"--control-points {n} must be in {degree + 1}..={chunk_steps} (the chunk's length)")
    state_min, state_max = _range(ckpt.stats, STATE_KEY, ckpt.state_dim)
    action_min, action_max = _range(ckpt.stats, ACTION_KEY, ckpt.action_dim)
    narrowest = float(np.min(action_max - action_min))
    names = args.action_names.split(",") if args.action_names else [f"action_{i}" for i in range(ckpt.action_dim)]
    if len(names) != ckpt.action_dim:
        raise ImportRefused(f"--action-names has {len(names)} names, the policy has {ckpt.action_dim} actions")
    return PolicySpec(
        name=args.name or args.out.name,
        version=args.version,
        action_names=names,
        degree=degree,
        num_control_points=n,
        history_steps=0,
        horizon_steps=chunk_steps,
        control_rate_hz=args.rate_hz,
        state_dim=ckpt.state_dim,
        state_history=history,
        action_min=action_min,
        action_max=action_max,
        state_min=state_min,
        state_max=state_max,
        cameras=_cameras(ckpt),
        sampler_steps=1,
        refit_dims=list(range(ckpt.action_dim)),
        ccr_n_free=min(IMPORTED_CCR_N_FREE, n),
        raw_chunk=RawChunk(
            chunk_steps=chunk_steps,
            rate_hz=args.rate_hz,
            start_steps=0,
            noise=noise,
            max_rms=args.fit_max_rms if args.fit_max_rms is not None else DEFAULT_FIT_RMS_FRACTION * narrowest,
            max_abs=args.fit_max_abs if args.fit_max_abs is not None else DEFAULT_FIT_ABS_FRACTION * narrowest,
        ),
    )


def input_names(spec: PolicySpec) -> list[str]:
    """The chunk graph's inputs: ``state``, ``images``, and ``noise`` when declared."""
    return [STATE_INPUT, IMAGES_INPUT] + ([NOISE_INPUT] if spec.raw_chunk.noise else [])


def example_inputs(spec: PolicySpec, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Random chunk graph inputs: state in [-1, 1], images in [0, 1], standard normal noise (float32)."""
    cam = spec.cameras[0]
    out = [
        rng.uniform(-1.0, 1.0, (batch, spec.state_history, spec.state_dim)),
        rng.uniform(0.0, 1.0, (batch, len(spec.cameras), 3, cam["height"], cam["width"])),
    ]
    if spec.raw_chunk.noise:
        out.append(rng.standard_normal((batch, *spec.raw_chunk.noise)))
    return [a.astype(np.float32) for a in out]


def export_chunk(module, spec: PolicySpec, path: Path) -> None:
    """Dynamo export of the chunk module with a symbolic batch axis; weights inside the file."""
    import torch

    args = tuple(torch.from_numpy(a) for a in example_inputs(spec, EXAMPLE_BATCH, np.random.default_rng(0)))
    export_onnx(module, args, path, input_names(spec), [ACTIONS_OUTPUT])


def _session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def check_parity(module, spec: PolicySpec, path: Path, seed: int = 0) -> float:
    """Largest |ONNX Runtime - PyTorch| over random inputs at :data:`PARITY_BATCHES` (normalized units)."""
    import torch

    sess = _session(path)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for b in PARITY_BATCHES:
        inputs = example_inputs(spec, b, rng)
        got = sess.run([ACTIONS_OUTPUT], dict(zip(input_names(spec), inputs)))[0]
        with torch.no_grad():
            ref = module(*(torch.from_numpy(a) for a in inputs)).numpy()
        if got.shape != ref.shape:
            raise ImportRefused(f"the exported graph returns {list(got.shape)}, PyTorch {list(ref.shape)}")
        worst = max(worst, float(np.max(np.abs(got.astype(np.float64) - ref))))
    return worst


def knots(spec: PolicySpec) -> np.ndarray:
    """The clamped uniform knot vector of DESIGN.md on [0, P + H - 1]."""
    end = float(spec.history_steps + spec.horizon_steps - 1)
    inner = np.linspace(0.0, end, spec.num_control_points - spec.degree + 1)
    return np.concatenate([[0.0] * spec.degree, inner, [end] * spec.degree])


def probe_residual(spec: PolicySpec, path: Path) -> tuple[float, float]:
    """The fit residual (RMS, largest; action units) of abp-server's load-time probe on the package's graph."""
    from scipy.interpolate import make_lsq_spline

    from .noise import server_noise

    cam = spec.cameras[0]
    feeds = {
        STATE_INPUT: np.zeros((1, spec.state_history, spec.state_dim), np.float32),
        IMAGES_INPUT: np.full((1, len(spec.cameras), 3, cam["height"], cam["width"]), PROBE_GREY, np.float32),
    }
    if spec.raw_chunk.noise:
        feeds[NOISE_INPUT] = server_noise(PROBE_SEED, *spec.raw_chunk.noise)[None]
    chunk = spec.denormalize_action(_session(path).run([ACTIONS_OUTPUT], feeds)[0][0].astype(np.float64))
    if not np.all(np.isfinite(chunk)):
        raise ImportRefused("the chunk graph returns a non-finite action on abp-server's probe observation")
    u = spec.raw_chunk.positions(spec.history_steps)
    residual = make_lsq_spline(u, chunk, knots(spec), k=spec.degree)(u) - chunk
    return float(np.sqrt(np.mean(residual**2))), float(np.max(np.abs(residual)))


def _readme(ckpt: LerobotCheckpoint, spec: PolicySpec, parity: float, probe: tuple[float, float]) -> str:
    cfg = ckpt.config
    if ckpt.policy_type == "act":
        what = f"ACT, chunk_size {cfg.chunk_size}: one forward pass, the whole chunk from the observation's tick."
    else:
        what = (
            f"Diffusion Policy, horizon {cfg.horizon}, n_obs_steps {cfg.n_obs_steps}, n_action_steps "
            f"{cfg.n_action_steps}: {cfg.noise_scheduler_type} (eta 0) over {len(ckpt.policy.diffusion.noise_scheduler.timesteps)} "
            "steps in one graph from the input `noise`; the chunk is LeRobot's predict_action_chunk slice."
        )
    return (
        f"# {spec.name} model package\n\n"
        f"Imported by `python -m abp_train.import_lerobot` (LeRobot {SUPPORTED_LEROBOT_VERSION}) from `{ckpt.directory.parent.name}/{ckpt.directory.name}`.\n\n"
        f"{what}\n\nRaw-chunk package (docs/model-package.md): N = {spec.num_control_points}, P = 0, "
        f"H = {spec.horizon_steps}, {spec.control_rate_hz:g} Hz. ONNX vs PyTorch: {parity:.1e} (normalized units); "
        f"abp-server's probe fit residual RMS {probe[0]:.2e}, largest {probe[1]:.2e} (action units).\n"
    )


def import_checkpoint(args: argparse.Namespace) -> str:
    """Load, export, check and write; returns the summary line (ImportRefused: why nothing was written)."""
    import torch

    from .lerobot_chunk import chunk_module

    overrides: dict = {}
    if args.scheduler == "ddim":
        overrides["noise_scheduler_type"] = "DDIM"
    if args.inference_steps is not None:
        overrides["num_inference_steps"] = args.inference_steps
    config_type = _peek_type(args.checkpoint)
    if overrides and config_type != "diffusion":
        raise ImportRefused("--scheduler and --inference-steps apply to Diffusion Policy checkpoints only")
    ckpt = load_checkpoint(args.checkpoint, overrides)
    if ckpt.policy_type == "diffusion" and ckpt.config.noise_scheduler_type != "DDIM":
        raise ImportRefused(
            f"this Diffusion Policy samples with {ckpt.config.noise_scheduler_type}, which draws fresh noise inside every step: "
            "import it with --scheduler ddim (LeRobot's DDIM scheduler, eta 0, on the same weights and betas)"
        )
    if not (np.isfinite(args.rate_hz) and args.rate_hz > 0):
        raise ImportRefused(f"--rate-hz {args.rate_hz} must be a positive number")
    spec = make_spec(ckpt, args)
    torch.manual_seed(0)
    module = chunk_module(ckpt, spec.state_min, spec.state_max, spec.action_min, spec.action_max)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{args.out.name}.", dir=args.out.parent) as tmp:
        stage = Path(tmp)
        try:
            export_chunk(module, spec, stage / CHUNK_ONNX)
        except Exception as e:  # noqa: BLE001 - the exporter's failures are many; the first line says which
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ImportRefused(f"the ONNX export failed: {first}") from None
        parity = check_parity(module, spec, stage / CHUNK_ONNX)
        if not parity <= PARITY_TOLERANCE:
            raise ImportRefused(f"ONNX Runtime and PyTorch differ by {parity:.2e} > {PARITY_TOLERANCE:.0e} (normalized units)")
        rms, largest = probe_residual(spec, stage / CHUNK_ONNX)
        fit = spec.raw_chunk
        if rms > fit.max_rms or largest > fit.max_abs:
            raise ImportRefused(
                f"the spline (N = {spec.num_control_points}) does not carry the chunk: probe fit residual RMS {rms:.3e}, "
                f"largest {largest:.3e} exceed {fit.max_rms:.3e} / {fit.max_abs:.3e} (raise --control-points or --fit-max-*)"
            )
        spec.write(stage)
        (stage / "README.md").write_text(_readme(ckpt, spec, parity, (rms, largest)))
        args.out.mkdir(parents=True, exist_ok=True)
        for name in ("policy.json", CHUNK_ONNX, "README.md"):
            shutil.move(str(stage / name), str(args.out / name))
    size_mb = (args.out / CHUNK_ONNX).stat().st_size / 1e6
    return (
        f"imported LeRobot {ckpt.policy_type} into {args.out}: chunk {spec.raw_chunk.chunk_steps} x {spec.action_dim}"
        f"{' from noise ' + str(list(spec.raw_chunk.noise)) if spec.raw_chunk.noise else ''}, N = {spec.num_control_points}, "
        f"{spec.control_rate_hz:g} Hz; ONNX vs PyTorch {parity:.1e}; probe fit residual RMS {rms:.2e}, largest {largest:.2e}; "
        f"chunk.onnx {size_mb:.1f} MB"
    )


def _peek_type(directory: Path) -> str | None:
    try:
        return json.loads((Path(directory) / "config.json").read_text()).get("type")
    except Exception:  # noqa: BLE001 - load_checkpoint reports an unreadable config
        return None


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m abp_train.import_lerobot", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="a LeRobot pretrained_model directory")
    p.add_argument("--out", type=Path, required=True, help="package directory to write")
    p.add_argument("--name", help="policy name (default: the --out directory's name)")
    p.add_argument("--version", default="1.0.0", help="policy version (default 1.0.0)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="the training data's frame rate (LeRobot's fps; default 30)")
    p.add_argument("--control-points", type=int, help=f"N of the package's spline (default min({DEFAULT_CONTROL_POINTS}, chunk length))")
    p.add_argument("--degree", type=int, choices=DEGREES, default=DEGREE,
                   help="spline degree (default 3; 1 with --control-points = chunk length executes the raw chunk)")
    p.add_argument("--fit-max-rms", type=float, help="raw_chunk.fit.max_rms, action units (default 5 %% of the narrowest action range)")
    p.add_argument("--fit-max-abs", type=float, help="raw_chunk.fit.max_abs, action units (default 25 %% of the narrowest action range)")
    p.add_argument("--action-names", help="comma-separated action names (default action_0, action_1, ...)")
    p.add_argument("--scheduler", choices=["checkpoint", "ddim"], default="checkpoint",
                   help="Diffusion Policy: sample with the checkpoint's scheduler (DDIM only) or LeRobot's DDIM (eta 0)")
    p.add_argument("--inference-steps", type=int, help="Diffusion Policy: num_inference_steps (default: the checkpoint's)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """CLI: one summary line on success; one error line and exit 1 when the checkpoint is refused."""
    args = parse_args(argv)
    return run_import("import_lerobot", args.checkpoint, lambda: import_checkpoint(args))


if __name__ == "__main__":
    sys.exit(main())
