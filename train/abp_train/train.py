"""Train ABPolicy with flow matching on BiAP B-spline targets.

``python -m abp_train.train --data DIR --out OUT [--config FILE.toml] [flags]``: reads the episodes
(:mod:`abp_train.data`), splits them by episode into training and validation sets, fits every step's
chunk to control points (:mod:`abp_train.targets`), and trains the encoder + DiT
(:mod:`abp_train.model`) with the flow-matching loss, AdamW and a cosine learning-rate schedule with
linear warmup. A progress bar shows the loss; the validation loss (fixed noise, so comparable across
evaluations) is computed every ``val_every`` steps. Checkpoints: ``OUT/checkpoints/last.pt`` and
``best.pt`` (lowest validation loss), with the optimizer state; ``--resume CKPT`` continues a run from one
(same model and data) up to ``steps``. ``OUT/train_log.csv`` has one row per evaluation. Configuration
comes from a TOML file whose keys are the :class:`TrainConfig` fields; command-line flags win.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .data import EpisodeSet, decode_image, load_episodes, parse_columns
from .flow import DEFAULT_SAMPLER_STEPS, flow_matching_loss
from .model import ABPolicyModel, ModelConfig
from .package import DEFAULT_CONTROL_RATE_HZ, PolicySpec
from .spline import ChunkFitter
from .targets import MinMax, biap_targets, history_indices, make_spline

log = logging.getLogger("abp_train.train")

#: Gradient-norm clip applied every step.
GRAD_CLIP_NORM = 1.0
#: Seed offset of the fixed validation noise (kept apart from the training stream).
VAL_SEED_OFFSET = 10_000


@dataclass
class TrainConfig:
    """Every setting of a training run (TOML keys of ``--config`` have these names)."""

    data: str = ""
    out: str = ""
    format: str = "auto"
    state_cols: str = ""
    action_cols: str = ""
    #: Recorded cameras and extras the policy observes (None: all the recording has; [] none).
    cameras: list[str] | None = None
    extras: list[str] | None = None
    name: str = "abpolicy"
    version: str = "0.1.0"
    # Chunk and spline.
    history_steps: int = 8
    horizon_steps: int = 32
    num_control_points: int = 8
    degree: int = 3
    state_history: int = 8
    control_rate_hz: float = DEFAULT_CONTROL_RATE_HZ
    # Model.
    hidden: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    encoder_layers: int = 1
    num_learned_tokens: int = 0
    camera_encoder: str = "vit"
    vit: dict = field(default_factory=dict)
    resnet: dict = field(default_factory=dict)
    image_width: int = 0
    image_height: int = 0
    # Optimization.
    steps: int = 2000
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05
    val_fraction: float = 0.1
    val_every: int = 200
    val_batches: int = 4
    seed: int = 0
    threads: int = 0
    resume: str = ""
    # Package defaults written into policy.json.
    sampler_steps: int = DEFAULT_SAMPLER_STEPS
    refit_dims: list[int] | None = None
    ccr_n_free: int = 4
    ccr_last_point_weight: float = 0.05

    @staticmethod
    def from_toml(path: Path) -> "TrainConfig":
        """A config from a TOML file; unknown keys are an error that names them."""
        data = tomllib.loads(Path(path).read_text())
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown config keys {unknown}")
        return TrainConfig(**data)


class ChunkDataset:
    """Every step of a set of episodes as (normalized state history, raw extras, frames, normalized target)."""

    def __init__(
        self,
        episodes: EpisodeSet,
        cfg: TrainConfig,
        state_norm: MinMax,
        action_norm: MinMax,
        image_size: tuple[int, int] | None,
    ) -> None:
        fitter = ChunkFitter(make_spline(cfg.num_control_points, cfg.history_steps, cfg.horizon_steps, cfg.degree))
        states, targets, extras = [], [], {k: [] for k in episodes.extras}
        self.frames: list[tuple[int, int]] = []  # (episode, step) per sample, for image decoding
        self.episodes = episodes.episodes
        self.cameras = episodes.cameras
        self.image_size = image_size
        for e, ep in enumerate(episodes.episodes):
            steps = np.arange(len(ep))
            norm_state = state_norm.normalize(ep.state)
            states.append(norm_state[history_indices(steps, cfg.state_history)])
            targets.append(biap_targets(action_norm.normalize(ep.action), fitter, cfg.history_steps, cfg.horizon_steps))
            for k in extras:
                extras[k].append(ep.extras[k])
            self.frames += [(e, int(s)) for s in steps]
        self.state = torch.tensor(np.concatenate(states), dtype=torch.float32)
        self.target = torch.tensor(np.concatenate(targets), dtype=torch.float32)
        self.extras = {k: torch.tensor(np.concatenate(v), dtype=torch.float32) for k, v in extras.items()}

    def __len__(self) -> int:
        return len(self.target)

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, dict, torch.Tensor]:
        """(state [B, S, state_dim], images [B, cams, 3, H, W] or None, extras, target [B, N, D])."""
        images = None
        if self.cameras:
            frames = []
            for i in idx.tolist():
                e, s = self.frames[i]
                ep = self.episodes[e]
                frames.append(np.stack([decode_image(ep.images[c][s], self.image_size) for c in self.cameras]))
            images = torch.tensor(np.stack(frames), dtype=torch.float32).permute(0, 1, 4, 2, 3) / 255.0
        return self.state[idx], images, {k: v[idx] for k, v in self.extras.items()}, self.target[idx]


def split_episodes(episodes: EpisodeSet, val_fraction: float, seed: int) -> tuple[EpisodeSet, EpisodeSet | None]:
    """Split by whole episodes (at least one for validation when val_fraction > 0 and there are two or more)."""
    n = len(episodes.episodes)
    n_val = min(n - 1, max(1, round(n * val_fraction))) if val_fraction > 0 and n > 1 else 0
    order = np.random.default_rng(seed).permutation(n)
    val_idx, train_idx = sorted(order[:n_val]), sorted(order[n_val:])

    def subset(ids):
        return EpisodeSet([episodes.episodes[i] for i in ids], episodes.state_names, episodes.action_names, episodes.rate_hz)

    return subset(train_idx), (subset(val_idx) if n_val else None)


def lr_lambda(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Linear warmup to 1, then cosine decay to min_lr_ratio at total_steps."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def float32_minmax(data: np.ndarray) -> MinMax:
    """Min-max stats rounded to float32, so that training and the served policy.json use identical values."""
    mm = MinMax.from_data(data)
    return MinMax(mm.low.astype(np.float32).astype(np.float64), mm.high.astype(np.float32).astype(np.float64))


def build(cfg: TrainConfig, episodes: EpisodeSet) -> tuple[ABPolicyModel, PolicySpec, MinMax, MinMax]:
    """Model, package spec and normalization stats for a dataset."""
    all_state = np.concatenate([ep.state for ep in episodes.episodes])
    all_action = np.concatenate([ep.action for ep in episodes.episodes])
    state_norm, action_norm = float32_minmax(all_state), float32_minmax(all_action)
    cameras = []
    if episodes.cameras:
        first = decode_image(episodes.episodes[0].images[episodes.cameras[0]][0])
        width = cfg.image_width or first.shape[1]
        height = cfg.image_height or first.shape[0]
        cameras = [{"name": c, "width": width, "height": height} for c in episodes.cameras]
        vit = dict(cfg.vit)
        if cfg.camera_encoder == "vit" and vit.get("frozen", True) and not vit.get("weights"):
            # A frozen, randomly initialised backbone would train a policy on random features.
            raise ValueError(
                f"the dataset has cameras {episodes.cameras} and the camera backbone is frozen"
                " (vit.frozen = true, the default) without pretrained weights: set vit.weights to a local"
                " DINOv2 file (.pth or .safetensors, e.g. ViT-S/14), vit.frozen = false to train the ViT, or"
                " camera_encoder = \"resnet\" (trains from scratch)"
            )
    extras = {k: list(v) for k, v in episodes.extras.items()}
    mcfg = ModelConfig(
        action_dim=episodes.episodes[0].action_dim,
        state_dim=episodes.episodes[0].state_dim,
        num_control_points=cfg.num_control_points,
        state_history=cfg.state_history,
        cameras=cameras,
        extras=extras,
        hidden=cfg.hidden,
        depth=cfg.depth,
        heads=cfg.heads,
        mlp_ratio=cfg.mlp_ratio,
        encoder_layers=cfg.encoder_layers,
        num_learned_tokens=cfg.num_learned_tokens,
        camera_encoder=cfg.camera_encoder,
        vit=dict(cfg.vit),
        resnet=dict(cfg.resnet),
    )
    model = ABPolicyModel(mcfg)
    extra_ranges = {}
    for k in extras:
        values = np.concatenate([ep.extras[k].reshape(len(ep), -1) for ep in episodes.episodes])
        mm = float32_minmax(values)
        model.encoder.set_extra_normalization(k, torch.tensor(mm.low), torch.tensor(mm.high))
        extra_ranges[k] = {"min": mm.low, "max": mm.high}
    d = mcfg.action_dim
    names = episodes.action_names if len(episodes.action_names) == d else [f"action_{i}" for i in range(d)]
    spec = PolicySpec(
        name=cfg.name,
        version=cfg.version,
        action_names=list(names),
        degree=cfg.degree,
        num_control_points=cfg.num_control_points,
        history_steps=cfg.history_steps,
        horizon_steps=cfg.horizon_steps,
        control_rate_hz=float(episodes.rate_hz or cfg.control_rate_hz),
        state_dim=mcfg.state_dim,
        state_history=cfg.state_history,
        action_min=action_norm.low,
        action_max=action_norm.high,
        state_min=state_norm.low,
        state_max=state_norm.high,
        cameras=cameras,
        extras=[{"name": k, "shape": v, **extra_ranges[k]} for k, v in extras.items()],
        sampler_steps=cfg.sampler_steps,
        refit_dims=list(range(d)) if cfg.refit_dims is None else list(cfg.refit_dims),
        ccr_n_free=cfg.ccr_n_free,
        ccr_last_point_weight=cfg.ccr_last_point_weight,
    )
    return model, spec, state_norm, action_norm


def _resume(path: Path, model: ABPolicyModel, spec: PolicySpec, opt: torch.optim.Optimizer) -> tuple[int, float]:
    """Load weights and optimizer state of a checkpoint of the same run; returns (step, best val loss)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt["model_config"] != model.cfg.to_dict():
        raise ValueError(f"{path}: the checkpoint's model config differs from this run's")
    if ckpt["spec"]["normalization"] != spec.to_json()["normalization"]:
        raise ValueError(f"{path}: the checkpoint's normalization stats differ (another dataset or split?)")
    model.load_state_dict(ckpt["state_dict"])
    if "optimizer" in ckpt:
        opt.load_state_dict(ckpt["optimizer"])
    return int(ckpt.get("step", 0)), float(ckpt.get("best_val_loss", math.inf))


def save_checkpoint(path: Path, model: ABPolicyModel, spec: PolicySpec, cfg: TrainConfig, **extra) -> None:
    """Model weights, its config, the package spec and the training config (plus optimizer state etc.)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model_config": model.cfg.to_dict(),
            "state_dict": model.state_dict(),
            "spec": spec.to_json(),
            "train_config": dataclasses.asdict(cfg),
            **extra,
        },
        tmp,
    )
    tmp.replace(path)  # never leave a half-written checkpoint behind


def load_checkpoint(path: Path) -> tuple[ABPolicyModel, PolicySpec, dict]:
    """(model in eval mode, spec, the whole checkpoint dict) of a saved checkpoint."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    mcfg = ModelConfig.from_dict(ckpt["model_config"])
    mcfg.vit.weights = None  # the weights are in the state dict; the original file is not needed
    model = ABPolicyModel(mcfg)
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), PolicySpec.from_json(ckpt["spec"]), ckpt


@torch.no_grad()
def validation_loss(model: ABPolicyModel, data: ChunkDataset, cfg: TrainConfig) -> float:
    """Mean flow-matching loss over fixed validation batches with fixed noise (comparable across calls)."""
    model.eval()
    gen = torch.Generator().manual_seed(cfg.seed + VAL_SEED_OFFSET)
    losses = []
    for _ in range(cfg.val_batches):
        idx = torch.randint(len(data), (min(cfg.batch_size, len(data)),), generator=gen)
        state, images, extras, target = data.batch(idx)
        losses.append(float(flow_matching_loss(model, model.encode(state, images, extras), target, gen)))
    model.train()
    return float(np.mean(losses))


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Run one training; returns a summary (final losses, checkpoint paths, steps run here, seconds)."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    # Video frames (LeRobot) are decoded at load time: at the model's camera size when the config gives it.
    decode_size = (cfg.image_width, cfg.image_height) if cfg.image_width and cfg.image_height else None
    episodes = load_episodes(Path(cfg.data), cfg.format, decode_size, cfg.cameras).select_columns(
        parse_columns(cfg.state_cols), parse_columns(cfg.action_cols)
    ).select_observations(cfg.cameras, cfg.extras)
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    model, spec, state_norm, action_norm = build(cfg, train_eps)
    image_size = (spec.cameras[0]["width"], spec.cameras[0]["height"]) if spec.cameras else None
    train_data = ChunkDataset(train_eps, cfg, state_norm, action_norm, image_size)
    val_data = ChunkDataset(val_eps, cfg, state_norm, action_norm, image_size) if val_eps else None
    n_params = sum(p.numel() for p in model.trainable_parameters())
    log.info(
        "%d training episodes (%d steps), %d validation episodes; %d condition tokens; %.2fM trainable parameters",
        len(train_eps.episodes), len(train_data), len(val_eps.episodes) if val_eps else 0,
        model.encoder.num_tokens, n_params / 1e6,
    )
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    best_val = math.inf
    if cfg.resume:
        start, best_val = _resume(Path(cfg.resume), model, spec, opt)
        log.info("resumed %s at step %d", cfg.resume, start)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_lambda(s + start, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    )
    gen = torch.Generator().manual_seed(cfg.seed + start)
    ckpt_dir = out / "checkpoints"
    val = math.nan
    history = []
    started = time.perf_counter()
    model.train()
    bar = tqdm(
        range(start, cfg.steps), desc="train", unit="step", disable=not progress, dynamic_ncols=True,
        mininterval=1.0, initial=start, total=cfg.steps,
    )
    running = None
    if val_data is not None:
        initial = validation_loss(model, val_data, cfg)
        history.append({"step": start, "train_loss": math.nan, "val_loss": initial, "lr": sched.get_last_lr()[0]})
        log.info("validation loss at step %d: %.4f", start, initial)
    for step in bar:
        idx = torch.randint(len(train_data), (min(cfg.batch_size, len(train_data)),), generator=gen)
        state, images, extras, target = train_data.batch(idx)
        loss = flow_matching_loss(model, model.encode(state, images, extras), target, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.trainable_parameters(), GRAD_CLIP_NORM)
        opt.step()
        sched.step()
        value = loss.item()
        running = value if running is None else 0.98 * running + 0.02 * value
        last = step + 1 == cfg.steps
        if (step + 1) % cfg.val_every == 0 or last:
            val = validation_loss(model, val_data, cfg) if val_data else math.nan
            history.append({"step": step + 1, "train_loss": running, "val_loss": val, "lr": sched.get_last_lr()[0]})
            if val_data is not None and val < best_val:
                best_val = val
            state_extra = {"step": step + 1, "val_loss": val, "best_val_loss": best_val, "optimizer": opt.state_dict()}
            save_checkpoint(ckpt_dir / "last.pt", model, spec, cfg, **state_extra)
            if val_data is None or val <= best_val:
                save_checkpoint(ckpt_dir / "best.pt", model, spec, cfg, **state_extra)
        bar.set_postfix(loss=f"{running:.4f}", val=f"{val:.4f}", lr=f"{sched.get_last_lr()[0]:.1e}")
    bar.close()
    with open(out / "train_log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["step", "train_loss", "val_loss", "lr"])
        writer.writeheader()
        writer.writerows(history)
    return {
        "steps": cfg.steps - start,
        "seconds": time.perf_counter() - started,
        "train_loss": running,
        "val_loss": val,
        "best_val_loss": best_val if val_data else math.nan,
        "best": str(ckpt_dir / "best.pt"),
        "last": str(ckpt_dir / "last.pt"),
        "history": history,
    }


def _parse_args(argv: list[str] | None) -> tuple[TrainConfig, bool]:
    """The run's config (file, then flags) and whether to show the progress bar."""
    parser = argparse.ArgumentParser(prog="python -m abp_train.train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, help="TOML file with TrainConfig keys (flags win)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("vit", "resnet", "refit_dims"):
            continue
        kind = {"int": int, "float": float, "str": str}.get(str(f.type), str)
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None)
    parser.add_argument("--refit-dims", dest="refit_dims", help="comma-separated action dims CCR refits (default all)")
    parser.add_argument("--vit-weights", dest="vit_weights", help="DINOv2/ViT state dict for the camera encoder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")
    args = parser.parse_args(argv)
    cfg = TrainConfig.from_toml(args.config) if args.config else TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        value = getattr(args, f.name, None)
        if value is None or f.name in ("vit", "resnet"):
            continue
        if f.name == "refit_dims":
            value = [int(x) for x in value.split(",") if x]
        elif f.name in ("cameras", "extras"):
            value = [x for x in value.split(",") if x]  # --extras "" observes none
        setattr(cfg, f.name, value)
    if args.vit_weights:
        cfg.vit = {**cfg.vit, "weights": args.vit_weights}
    if not cfg.data or not cfg.out:
        parser.error("--data and --out are required (on the command line or in the config)")
    return cfg, not args.no_progress


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("abp_train").setLevel(logging.INFO)
    cfg, progress = _parse_args(argv)
    summary = train(cfg, progress=progress)
    print(
        f"trained {summary['steps']} steps in {summary['seconds']:.0f} s: train loss {summary['train_loss']:.4f},"
        f" val loss {summary['val_loss']:.4f} (best {summary['best_val_loss']:.4f}); checkpoints {summary['best']},"
        f" {summary['last']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
