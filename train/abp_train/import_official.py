"""Import the paper's own model (the official ABPolicy code) as a flow model package.

``python -m abp_train.import_official --code CHECKOUT --config CFG --checkpoint CKPT --stats STATS
--out models/NAME [--backbone DIR]`` imports the official classes from the user's checkout of
teee000/ABPolicy-code at run time (:mod:`abp_train.official_checkout`), builds the policy as its
``infer_realtime.py`` does (:mod:`abp_train.official_policy`), exports ``encoder.onnx`` and
``velocity.onnx`` with the dynamo exporter, checks them against the PyTorch policy in ONNX Runtime, and only
then writes the package. A refused input prints one line and writes nothing.

What the package declares, read from the official code and config:

- cameras: ``--cameras`` (default the script's ``cam_high_left,cam_high_right``) at ``--camera-size``
  (default its 640x480); the encoder graph applies the official inference preprocessing (``CenterCrop``
  of ``dataset.preprocess.img_crop``, antialiased bilinear ``Resize`` to ``img_size``, / 255; no mean/std:
  the official image encoder takes [0, 1] pixels);
- state: ``qpos_obs_horizon`` joint-position vectors, oldest first, normalized over the **action** range
  (the official normalizer uses the action statistics for both); normalization: the action min / max of
  STATS times ``stats_scale_factor``, mapped to [-1, 1];
- spline: degree ``b_spline_k``, N = ``b_spline_ctrl_n``, P = ``action_history_horizon``,
  H = ``action_horizon`` (the official ``BSplineFitter`` on T = P + H samples; its knots are checked
  against abp's); sampler steps ``denoise_infer_steps``; CCR n_free 4, last-point weight 0.05 on every
  dimension (the script's ``refit_prefix_w``), control rate ``--control-rate`` (its 30 Hz).

The sampler convention is abp's, exactly: the official loop starts from z ~ N(0, I) at t = 0 and steps
``z <- z - (t_i - t_{i+1}) v(z, t_i)`` over ``linspace(0, 1, K + 1)``, i.e. ``z += (1 / K) v(z, i / K)``,
the velocity of the linear path ``x_t = (1 - t) z + t x`` (torchcfm's conditional flow matcher with sigma
0); so no field is declared and the velocity graph is the official ``forward`` unchanged.

Offline: the official script downloads its image backbone (``model.image_encoder.name``, a Hugging Face hub
id) and runs on CUDA. The importer builds the backbone from ``--backbone DIR`` (a local directory with the
model's ``config.json``; pretrained weights are not needed, the checkpoint carries them) on the CPU, and
says so in one line.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from .import_cli import run_import
from .onnx_export import EXAMPLE_BATCH, export_onnx
from .official_checkout import ImportRefused, OfficialClasses, load_classes
from .official_config import OfficialConfig, read_action_range, read_config
from .package import ENCODER_ONNX, IMAGES_INPUT, STATE_INPUT, T_INPUT, V_OUTPUT, VELOCITY_ONNX, X_INPUT, PolicySpec

#: ONNX Runtime vs PyTorch, normalized units: encoder outputs, one velocity and the sampled control points.
PARITY_TOLERANCE = 1e-4
#: Their normalizer vs abp's min-max formula on probe states, normalized units.
NORMALIZER_TOLERANCE = 1e-5
PARITY_BATCHES = (1, 3)
#: The official script's camera names, frame size and control rate (written in the script, not the config).
DEFAULT_CAMERAS = "cam_high_left,cam_high_right"
DEFAULT_CAMERA_SIZE = "640x480"
DEFAULT_CONTROL_RATE_HZ = 30.0
#: The official script's CCR (``refit_prefix_w(n_free=4, last_pt_weight=0.05)`` on all dimensions).
CCR_N_FREE = 4
CCR_LAST_POINT_WEIGHT = 0.05
#: Action names of the official 7-dimensional Piper arm action (6 joints in radians, gripper in [0, 1]).
PIPER_ACTION_NAMES = ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"]


def their_sample(velocity, z, steps: int):
    """The official sampling loop on a velocity callable ``velocity(z, t)`` (torch, normalized units):
    ``t_vals = linspace(0, 1, K + 1)``, ``z = z - (t_i - t_{i+1}) * v(z, t_i)``."""
    import torch

    t_vals = torch.linspace(0.0, 1.0, steps + 1)
    for i in range(steps):
        t = torch.full((z.shape[0],), float(t_vals[i]))
        r = torch.full((z.shape[0],), float(t_vals[i + 1]))
        z = z - (t - r)[:, None, None] * velocity(z, t)
    return z


def _camera_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ImportRefused(f"--camera-size {text!r} is not WIDTHxHEIGHT") from None
    if w < 1 or h < 1:
        raise ImportRefused(f"--camera-size {text!r} must be positive")
    return w, h


def _backbone_dir(cfg: OfficialConfig, given: Path | None) -> tuple[Path, str]:
    """The local backbone directory and the one line that says how the backbone is built."""
    name = cfg.image_encoder
    if "dino" not in name.lower():
        raise ImportRefused(f"model.image_encoder.name {name!r}: only the DINOv2 image encoder (DinoV2EncoderWrapper) is supported")
    if given is None:
        if Path(name).is_dir():
            given = Path(name)
        else:
            raise ImportRefused(
                f"model.image_encoder.name {name!r} is a hub id and this import is offline: pass --backbone DIR, "
                "a local directory with its config.json (its weights are not needed; the checkpoint carries them)"
            )
    note = (
        f"backbone: {name} built from {given}/config.json, first {cfg.image_backbone_used_layers} blocks, no pretrained "
        "weights (the checkpoint's replace them); on the CPU (the official script asks for CUDA)"
    )
    return Path(given), note


def check_spline(classes: OfficialClasses, cfg: OfficialConfig) -> None:
    """The official ``BSplineFitter``'s knots equal abp's clamped uniform knots on [0, P + H - 1]."""
    total = cfg.action_history_horizon + cfg.action_horizon
    if total < cfg.b_spline_ctrl_n or cfg.b_spline_ctrl_n < cfg.b_spline_k + 1:
        raise ImportRefused(f"spline: N = {cfg.b_spline_ctrl_n}, degree {cfg.b_spline_k} on {total} samples cannot be fitted")
    fitter = classes.BSplineFitter(T=total, k=cfg.b_spline_k, n_ctrl=cfg.b_spline_ctrl_n)
    theirs = np.asarray(getattr(fitter, "t", None), dtype=np.float64)
    end = float(total - 1)
    inner = np.linspace(0.0, end, cfg.b_spline_ctrl_n - cfg.b_spline_k + 1)
    ours = np.concatenate([[0.0] * cfg.b_spline_k, inner, [end] * cfg.b_spline_k])
    if theirs.shape != ours.shape or not np.allclose(theirs, ours, rtol=0, atol=1e-9):
        raise ImportRefused(f"spline: the official BSplineFitter's knots {theirs.tolist()} are not abp's {ours.tolist()}")


def check_normalizer(classes: OfficialClasses, spec: PolicySpec) -> float:
    """Largest |official StateActionNorm - abp's min-max| over probe values, both directions."""
    import torch

    lo32, hi32 = spec.action_min.astype(np.float32), spec.action_max.astype(np.float32)
    norm = classes.StateActionNorm(min_val=lo32.tolist(), max_val=hi32.tolist(), target_range="-1_1")
    rng = np.random.default_rng(0)
    raw = (lo32 + (hi32 - lo32) * rng.uniform(-0.1, 1.1, (16, spec.action_dim))).astype(np.float32)
    theirs = norm.normalize(torch.from_numpy(raw)).double().numpy()
    ours = 2.0 * (raw.astype(np.float64) - lo32) / (hi32.astype(np.float64) - lo32) - 1.0
    back = norm.denormalize(torch.from_numpy(ours.astype(np.float32))).double().numpy()
    worst = max(float(np.max(np.abs(theirs - ours))), float(np.max(np.abs(spec.denormalize_action(ours) - back) / (hi32 - lo32))))
    if not worst <= NORMALIZER_TOLERANCE:
        raise ImportRefused(f"the official StateActionNorm differs from abp's [-1, 1] min-max by {worst:.2e}")
    return worst


def make_spec(args: argparse.Namespace, cfg: OfficialConfig, lo: np.ndarray, hi: np.ndarray, state_dim: int) -> PolicySpec:
    """policy.json of the imported policy."""
    width, height = _camera_size(args.camera_size)
    cameras = [c for c in args.cameras.split(",") if c]
    names = PIPER_ACTION_NAMES if cfg.action_dim == len(PIPER_ACTION_NAMES) else [f"action_{i}" for i in range(cfg.action_dim)]
    if state_dim != cfg.action_dim:
        raise ImportRefused(
            f"the official state encoder takes {state_dim} values but action_dim is {cfg.action_dim}: "
            "the state is normalized with the action statistics, so they must agree"
        )
    return PolicySpec(
        name=args.name or args.out.name,
        version=args.version,
        action_names=names,
        degree=cfg.b_spline_k,
        num_control_points=cfg.b_spline_ctrl_n,
        history_steps=cfg.action_history_horizon,
        horizon_steps=cfg.action_horizon,
        control_rate_hz=args.control_rate,
        state_dim=state_dim,
        state_history=cfg.qpos_obs_horizon,
        action_min=lo,
        action_max=hi,
        state_min=lo.copy(),
        state_max=hi.copy(),
        cameras=[{"name": c, "width": width, "height": height} for c in cameras],
        sampler_steps=cfg.denoise_infer_steps,
        refit_dims=list(range(cfg.action_dim)),
        ccr_n_free=CCR_N_FREE,
        ccr_last_point_weight=CCR_LAST_POINT_WEIGHT,
    )


def _export(module, args: tuple, path: Path, inputs: list[str], outputs: list[str]) -> None:
    """:func:`export_onnx` with every warning of their modules' tracing silenced (not the user's news)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore")
        export_onnx(module, args, path, inputs, outputs)


def example_observation(spec: PolicySpec, batch: int, gen) -> tuple:
    """Normalized states in [-1, 1] and images in [0, 1] of the package's shapes."""
    import torch

    cam = spec.cameras[0]
    state = torch.rand((batch, spec.state_history, spec.state_dim), generator=gen) * 2 - 1
    images = torch.rand((batch, len(spec.cameras), 3, cam["height"], cam["width"]), generator=gen)
    return state, images


def check_parity(encoder, velocity, spec: PolicySpec, stage: Path) -> tuple[float, float, float]:
    """Largest |ONNX Runtime - PyTorch| of the encoder outputs, one velocity, and the control points of the
    server's sampler (ONNX) against the official loop (PyTorch) from the same noise; normalized units."""
    import torch

    from .export import load_sessions, onnx_sample_normalized

    enc_sess, vel_sess = load_sessions(stage)
    gen = torch.Generator().manual_seed(1)
    enc_err = vel_err = smp_err = 0.0
    for b in PARITY_BATCHES:
        obs = example_observation(spec, b, gen)
        onnx_cond = enc_sess.run(None, {STATE_INPUT: obs[0].numpy(), IMAGES_INPUT: obs[1].numpy()})
        with torch.no_grad():
            cond = encoder(*obs)
        enc_err = max(enc_err, *(float(np.max(np.abs(o - r.numpy()))) for o, r in zip(onnx_cond, cond)))
        x = torch.randn((b, spec.num_control_points, spec.action_dim), generator=gen)
        t = torch.rand((b,), generator=gen)
        names = [o.name for o in enc_sess.get_outputs()]
        v = vel_sess.run([V_OUTPUT], {X_INPUT: x.numpy(), T_INPUT: t.numpy(), **dict(zip(names, onnx_cond))})[0]
        with torch.no_grad():
            vel_err = max(vel_err, float(np.max(np.abs(v - velocity(x, t, *cond).numpy()))))
            z = torch.randn((b, spec.num_control_points, spec.action_dim), generator=gen)
            ref = their_sample(lambda zz, tt: velocity(zz, tt, *cond), z, spec.sampler_steps).numpy()
        ours = onnx_sample_normalized(enc_sess, vel_sess, spec, [obs[0].numpy(), obs[1].numpy()], z.numpy(), spec.sampler_steps)
        smp_err = max(smp_err, float(np.max(np.abs(ours - ref))))
    return enc_err, vel_err, smp_err


def _readme(args: argparse.Namespace, spec: PolicySpec, parity: tuple[float, float, float], note: str) -> str:
    return (
        f"# {spec.name} model package\n\n"
        f"The paper's own policy (official ABPolicy code, `{args.code}`), imported by `python -m abp_train.import_official` "
        f"from `{args.checkpoint.name}` with `{args.config.name}` and `{args.stats.name}`.\n\n"
        f"Flow package, abp's sampler convention (the official loop is the same Euler rule). N = {spec.num_control_points}, "
        f"P = {spec.history_steps}, H = {spec.horizon_steps}, {spec.sampler_steps} steps, cameras "
        f"{', '.join(c['name'] for c in spec.cameras)} at {spec.cameras[0]['width']}x{spec.cameras[0]['height']}.\n"
        f"{note}.\n\nONNX vs PyTorch (normalized units): encoder {parity[0]:.1e}, velocity {parity[1]:.1e}, "
        f"control points {parity[2]:.1e}.\n"
    )


def import_official(args: argparse.Namespace) -> str:
    """Load, check, export and write; returns the summary (ImportRefused: why nothing was written)."""
    import torch

    from .official_policy import (
        OBS_EMB,
        QPOS_EMB,
        CameraGeometry,
        EncoderGraph,
        VelocityGraph,
        build_backbone,
        build_policy,
        load_state_dict,
    )

    if not (np.isfinite(args.control_rate) and args.control_rate > 0):
        raise ImportRefused(f"--control-rate {args.control_rate} must be a positive number")
    cameras = [c for c in args.cameras.split(",") if c]
    if not cameras or len(set(cameras)) != len(cameras):
        raise ImportRefused(f"--cameras {args.cameras!r}: expected distinct comma-separated names")
    width, height = _camera_size(args.camera_size)
    # The cheap checks first: the checkout, the config, the statistics, the spline and the backbone's source.
    classes = load_classes(args.code)
    cfg = read_config(args.config)
    lo, hi = read_action_range(args.stats, cfg.action_dim, cfg.stats_scale_factor)
    check_spline(classes, cfg)
    if cfg.img_crop[0] > height or cfg.img_crop[1] > width:
        raise ImportRefused(f"img_crop {list(cfg.img_crop)} (height, width) does not fit the {width}x{height} camera frame")
    backbone_dir, note = _backbone_dir(cfg, args.backbone)
    state_dict = load_state_dict(args.checkpoint)
    torch.manual_seed(0)
    backbone = build_backbone(backbone_dir, cfg.image_backbone_used_layers)
    policy = build_policy(classes, cfg, backbone, cameras, state_dict, args.checkpoint)
    state_dim = int(getattr(getattr(policy, "qpos_encoder", None), "dim_in", cfg.action_dim))
    spec = make_spec(args, cfg, lo, hi, state_dim)
    check_normalizer(classes, spec)
    geometry = CameraGeometry(width, height, cfg.img_crop)
    encoder = EncoderGraph(policy, cameras, geometry, cfg.img_size).eval()
    velocity = VelocityGraph(policy).eval()
    gen = torch.Generator().manual_seed(0)
    obs = example_observation(spec, EXAMPLE_BATCH, gen)
    with torch.no_grad():
        try:
            cond = encoder(*obs)
            x = torch.randn((EXAMPLE_BATCH, spec.num_control_points, spec.action_dim), generator=gen)
            t = torch.rand((EXAMPLE_BATCH,), generator=gen)
            velocity(x, t, *cond)
        except Exception as err:  # the official forward on our shapes
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ImportRefused(f"the official policy fails on the package's observation shapes: {first}") from None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{args.out.name}.", dir=args.out.parent) as tmp:
        stage = Path(tmp)
        try:
            _export(encoder, obs, stage / ENCODER_ONNX, [STATE_INPUT, IMAGES_INPUT], [OBS_EMB, QPOS_EMB])
            _export(velocity, (x, t, *cond), stage / VELOCITY_ONNX, [X_INPUT, T_INPUT, OBS_EMB, QPOS_EMB], [V_OUTPUT])
        except Exception as err:  # noqa: BLE001 - the exporter's failures are many; the first line says which
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ImportRefused(f"the ONNX export failed: {first}") from None
        spec.write(stage)
        parity = check_parity(encoder, velocity, spec, stage)
        if not max(parity) <= PARITY_TOLERANCE:
            raise ImportRefused(
                f"ONNX Runtime and the official PyTorch policy differ: encoder {parity[0]:.2e}, velocity {parity[1]:.2e}, "
                f"control points {parity[2]:.2e} > {PARITY_TOLERANCE:.0e}"
            )
        (stage / "README.md").write_text(_readme(args, spec, parity, note))
        args.out.mkdir(parents=True, exist_ok=True)
        for name in ("policy.json", ENCODER_ONNX, VELOCITY_ONNX, "README.md"):
            shutil.move(str(stage / name), str(args.out / name))
    return (
        f"{note}\nimported the official policy into {args.out}: N = {spec.num_control_points}, P = {spec.history_steps}, "
        f"H = {spec.horizon_steps}, {spec.sampler_steps} steps, {len(cameras)} cameras; ONNX vs PyTorch: encoder "
        f"{parity[0]:.1e}, velocity {parity[1]:.1e}, control points {parity[2]:.1e}"
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m abp_train.import_official", description=__doc__.split("\n\n")[0])
    p.add_argument("--code", type=Path, required=True, help="a checkout of teee000/ABPolicy-code")
    p.add_argument("--config", type=Path, required=True, help="its training config (configs/cage.yaml)")
    p.add_argument("--checkpoint", type=Path, required=True, help="a state dict it saved (final_model_N.bin)")
    p.add_argument("--stats", type=Path, required=True, help="its statistics (assets/dataset_stats.json)")
    p.add_argument("--out", type=Path, required=True, help="package directory to write")
    p.add_argument("--backbone", type=Path, help="local directory with the image backbone's config.json (offline)")
    p.add_argument("--cameras", default=DEFAULT_CAMERAS, help=f"camera names in the policy's order (default {DEFAULT_CAMERAS})")
    p.add_argument("--camera-size", default=DEFAULT_CAMERA_SIZE, help=f"camera frame WIDTHxHEIGHT (default {DEFAULT_CAMERA_SIZE})")
    p.add_argument("--control-rate", type=float, default=DEFAULT_CONTROL_RATE_HZ, help="control rate, Hz (default 30)")
    p.add_argument("--name", help="policy name (default: the --out directory's name)")
    p.add_argument("--version", default="1.0.0", help="policy version (default 1.0.0)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """CLI: the backbone line and a summary line on success; one error line and exit 1 when refused."""
    args = parse_args(argv)
    return run_import("import_official", args.checkpoint, lambda: import_official(args))


if __name__ == "__main__":
    sys.exit(main())
