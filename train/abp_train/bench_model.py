"""A DiT-sized random-weight model package for the server benchmarks (issue 3).

``python -m abp_train.bench_model --out DIR [--time]``: hidden 512, 6 DiT blocks, 8 heads, N = 8 control
points, D = 7, state dim 7 with 8 history steps, no cameras, and 256 condition tokens (8 state-history
tokens + 248 learned tokens, mixed by one self-attention layer so every token depends on the observation).
The weights are random (fixed seed), exported with the dynamo exporter and a dynamic batch dimension, so
the package has the arithmetic of a real policy without needing training. The package is ~170 MB: write it
under target/ (e.g. target/dit-bench), never commit it.

With ``--time`` it also loads the package in ONNX Runtime (Python, CPU) and prints, for batch 1, 4, 16
and 64, the time of the encoder once plus K velocity steps (the server's work per batch), per batch and per
request; a first look, the server's criterion benchmark is the reference.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from .model import ABPolicyModel, ModelConfig, randomize_weights
from .package import PolicySpec

#: Sizes fixed by issue 3's benchmark.
BENCH_HIDDEN = 512
BENCH_DEPTH = 6
BENCH_HEADS = 8
BENCH_CONTROL_POINTS = 8
BENCH_ACTION_DIM = 7
BENCH_STATE_DIM = 7
BENCH_STATE_HISTORY = 8
BENCH_CONDITION_TOKENS = 256
#: Batch sizes the timing pass runs.
BENCH_BATCH_SIZES = (1, 4, 16, 64)
#: Standard deviation of the random weights (small enough that 6 blocks stay well-conditioned).
BENCH_WEIGHT_STD = 0.02
#: Seed of the random weights.
BENCH_SEED = 1234
#: The tiny variant's sizes (hidden, depth, heads, tokens): the same graphs at a size a dry run of
#: ``scripts/gpu-check.sh`` exports and times in seconds on a CPU.
TINY_SIZES = (64, 1, 2, 16)


def bench_config(
    hidden: int = BENCH_HIDDEN,
    depth: int = BENCH_DEPTH,
    heads: int = BENCH_HEADS,
    tokens: int = BENCH_CONDITION_TOKENS,
) -> ModelConfig:
    """The benchmark architecture (other sizes for tests)."""
    if tokens <= BENCH_STATE_HISTORY:
        raise ValueError(f"tokens ({tokens}) must exceed the {BENCH_STATE_HISTORY} state-history tokens")
    return ModelConfig(
        action_dim=BENCH_ACTION_DIM,
        state_dim=BENCH_STATE_DIM,
        num_control_points=BENCH_CONTROL_POINTS,
        state_history=BENCH_STATE_HISTORY,
        hidden=hidden,
        depth=depth,
        heads=heads,
        encoder_layers=1,
        num_learned_tokens=tokens - BENCH_STATE_HISTORY,
    )


def bench_spec(steps: int = 10) -> PolicySpec:
    """policy.json of the benchmark package: unit normalization ranges, all dims refit."""
    ones = np.ones(BENCH_ACTION_DIM)
    return PolicySpec(
        name="dit-bench",
        version="random-weights",
        action_names=[f"joint_{i}" for i in range(BENCH_ACTION_DIM)],
        degree=3,
        num_control_points=BENCH_CONTROL_POINTS,
        history_steps=8,
        horizon_steps=32,
        control_rate_hz=30.0,
        state_dim=BENCH_STATE_DIM,
        state_history=BENCH_STATE_HISTORY,
        action_min=-ones,
        action_max=ones,
        state_min=-ones,
        state_max=ones,
        sampler_steps=steps,
        refit_dims=list(range(BENCH_ACTION_DIM)),
    )


def build_bench_model(cfg: ModelConfig | None = None, seed: int = BENCH_SEED) -> ABPolicyModel:
    """The random-weight benchmark model (eval mode)."""
    model = ABPolicyModel(cfg or bench_config())
    randomize_weights(model, seed, BENCH_WEIGHT_STD)
    return model.eval()


def time_package(package_dir: Path, batch_sizes=BENCH_BATCH_SIZES, repeats: int = 5, threads: int = 0) -> list[dict]:
    """Median seconds of encoder + K velocity steps per batch size on ONNX Runtime CPU (Python)."""
    from .export import load_sessions, onnx_sample

    spec = PolicySpec.read(package_dir)
    enc, vel = load_sessions(package_dir, threads=threads)
    rng = np.random.default_rng(0)
    rows = []
    for b in batch_sizes:
        state = rng.uniform(-1, 1, (b, spec.state_history, spec.state_dim)).astype(np.float32)
        z = rng.standard_normal((b, spec.num_control_points, spec.action_dim)).astype(np.float32)
        onnx_sample(enc, vel, spec, [state], z, spec.sampler_steps)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            onnx_sample(enc, vel, spec, [state], z, spec.sampler_steps)
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        enc.run(None, {"state": state})
        enc_s = time.perf_counter() - t0
        med = float(np.median(times))
        rows.append({"batch": b, "batch_ms": med * 1e3, "per_request_ms": med * 1e3 / b, "encoder_ms": enc_s * 1e3})
    return rows


def main(argv: list[str] | None = None) -> int:
    """CLI: write the benchmark package and optionally time it."""
    from .export import check_parity, export_package

    parser = argparse.ArgumentParser(prog="python -m abp_train.bench_model", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="package directory (e.g. target/dit-bench)")
    parser.add_argument("--steps", type=int, default=10, help="denoising steps in policy.json")
    parser.add_argument("--time", action="store_true", help="time batch 1/4/16/64 in ONNX Runtime afterwards")
    parser.add_argument("--threads", type=int, default=0, help="ONNX Runtime intra-op threads for --time (0 = all)")
    parser.add_argument("--no-check", action="store_true", help="skip the ONNX-vs-PyTorch parity check")
    parser.add_argument("--time-only", action="store_true", help="only time the package already in --out")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per batch size (median reported)")
    parser.add_argument("--tiny", action="store_true", help="hidden 64, 1 block, 16 tokens (dry runs, not figures)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("abp_train").setLevel(logging.INFO)
    if args.time_only:
        _print_timings(args.out, args.threads, args.repeats)
        return 0
    model = build_bench_model(bench_config(*TINY_SIZES) if args.tiny else None)
    spec = bench_spec(args.steps)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"DiT bench model: {n_params / 1e6:.1f}M parameters, {model.encoder.num_tokens} condition tokens")
    export_package(model, spec, args.out)
    sizes = {p.name: p.stat().st_size for p in Path(args.out).iterdir()}
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in sorted(sizes.items())))
    if not args.no_check:
        report = check_parity(model, spec, args.out, batch_sizes=(1, 4))
        print(
            f"parity: encoder {report.encoder_max_abs:.2e}, velocity {report.velocity_max_abs:.2e},"
            f" sampled {report.sampled_max_abs:.2e}"
        )
        if not report.ok():
            print("error: ONNX and PyTorch disagree beyond the tolerance", file=sys.stderr)
            return 1
    if args.time:
        _print_timings(args.out, args.threads, args.repeats)
    return 0


def _print_timings(package_dir: Path, threads: int, repeats: int) -> None:
    """A markdown table of :func:`time_package`."""
    spec = PolicySpec.read(package_dir)
    rows = time_package(package_dir, threads=threads, repeats=repeats)
    print(f"ONNX Runtime (Python, CPU, {threads or 'all'} threads), encoder + {spec.sampler_steps} velocity steps:")
    print("| batch | per batch (ms) | per request (ms) | x batch 1 | encoder alone (ms) |")
    print("|---:|---:|---:|---:|---:|")
    base = rows[0]["batch_ms"]
    for row in rows:
        print(
            f"| {row['batch']} | {row['batch_ms']:.1f} | {row['per_request_ms']:.2f} |"
            f" {row['batch_ms'] / base:.2f} | {row['encoder_ms']:.1f} |"
        )


if __name__ == "__main__":
    sys.exit(main())
