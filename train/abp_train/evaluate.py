"""Offline accuracy of a trained policy on its held-out episodes.

``python -m abp_train.evaluate --checkpoint CKPT [--data DIR] [--stride 4] [--seed 0]``: re-creates the
training run's episode split (same data, columns, seed and validation fraction), samples a chunk for every
``stride``-th step of the validation episodes (server sampler, K steps from the checkpoint's policy), and
compares the spline's future part (u = P .. T-1) with the actions actually recorded (edge-padded at the
episode end), in action units. Two baselines put the numbers in context: holding the current action for
the whole horizon, and the least-squares spline fit of the true chunk (the representation's own error).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data import load_episodes, parse_columns
from .flow import sample_control_points
from .spline import ChunkFitter
from .targets import MinMax, chunk_indices, history_indices, make_spline
from .train import TrainConfig, load_checkpoint, split_episodes


@dataclass
class EvalReport:
    """Mean absolute errors over the future part of the chunks, in action units (averaged over dims)."""

    chunks: int
    policy_mae: float
    hold_mae: float
    fit_mae: float
    per_dim_policy_mae: list[float]


def evaluate(checkpoint: Path, data: Path | None = None, stride: int = 4, seed: int = 0) -> EvalReport:
    """Sampled-chunk error of a checkpoint on the validation episodes of its own training split."""
    model, spec, ckpt = load_checkpoint(checkpoint)
    cfg = TrainConfig(**ckpt["train_config"])
    if spec.cameras:
        raise ValueError("evaluate supports policies without cameras")
    episodes = load_episodes(Path(data or cfg.data), cfg.format, cameras=[]).select_columns(
        parse_columns(cfg.state_cols), parse_columns(cfg.action_cols)
    ).select_observations([], cfg.extras)
    _, val = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    if val is None:
        raise ValueError("the run has no validation episodes (val_fraction = 0)")
    state_norm = MinMax(spec.state_min, spec.state_max)
    action_norm = MinMax(spec.action_min, spec.action_max)
    chunk = make_spline(spec.num_control_points, spec.history_steps, spec.horizon_steps, spec.degree)
    fitter = ChunkFitter(chunk)
    future_u = np.arange(spec.history_steps, chunk.chunk_len, dtype=np.float64)
    gen = torch.Generator().manual_seed(seed)
    errors, hold, fit = [], [], []
    for ep in val.episodes:
        steps = np.arange(0, len(ep), stride)
        state = torch.tensor(state_norm.normalize(ep.state)[history_indices(steps, spec.state_history)], dtype=torch.float32)
        z = torch.randn((len(steps), spec.num_control_points, spec.action_dim), generator=gen)
        with torch.no_grad():
            extras = {k: torch.tensor(v[steps], dtype=torch.float32) for k, v in ep.extras.items()}
            points = sample_control_points(model, model.encode(state, None, extras), z, spec.sampler_steps)
        predicted = chunk.evaluate(action_norm.denormalize(points.numpy().astype(np.float64)), future_u)
        truth_chunks = ep.action[chunk_indices(steps, spec.history_steps, spec.horizon_steps, len(ep))]
        truth = truth_chunks[:, spec.history_steps :]
        errors.append(np.abs(predicted - truth))
        hold.append(np.abs(ep.action[steps][:, None, :] - truth))
        fitted = chunk.evaluate(fitter.fit(truth_chunks), future_u)
        fit.append(np.abs(fitted - truth))
    err = np.concatenate(errors)
    return EvalReport(
        chunks=len(err),
        policy_mae=float(err.mean()),
        hold_mae=float(np.concatenate(hold).mean()),
        fit_mae=float(np.concatenate(fit).mean()),
        per_dim_policy_mae=[float(x) for x in err.mean(axis=(0, 1))],
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m abp_train.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, help="dataset directory (default: the one the run trained on)")
    parser.add_argument("--stride", type=int, default=4, help="evaluate every stride-th step")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    args = parser.parse_args(argv)
    report = evaluate(args.checkpoint, args.data, args.stride, args.seed)
    print(f"{report.chunks} validation chunks, future part (u = P..T-1), mean absolute error in action units:")
    print(f"  policy (sampled)        {report.policy_mae:.4f}")
    print(f"  hold current action     {report.hold_mae:.4f}")
    print(f"  spline fit of the truth {report.fit_mae:.4f}")
    print("  policy per dimension    " + " ".join(f"{x:.4f}" for x in report.per_dim_policy_mae))
    return 0


if __name__ == "__main__":
    sys.exit(main())
