"""PyTorch eager timing of the DiT-sized benchmark model and the report of ``scripts/bench-sampling.sh``.

``python -m abp_train.bench_sampling eager --out FILE --batches 1,16 --threads 1``: one chunk (encoder once,
K Euler steps of the velocity network, no gradients) of :func:`abp_train.bench_model.build_bench_model`, the
same weights as the exported ``target/dit-bench`` package, timed in PyTorch eager; writes the medians as JSON.

``python -m abp_train.bench_sampling report FILE...``: reads every round's JSON (abp-server's
``ABP_BENCH_JSON`` and this module's), takes per (contender, threads, batch) the median over rounds, and
prints a Markdown table with each contender's speed-up over PyTorch eager.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

#: Untimed chunks before timing each batch size.
WARMUP = 2


def time_eager(
    batch_sizes: list[int],
    threads: int,
    seconds: float,
    min_runs: int,
    steps: int,
    device: str = "cpu",
    tiny: bool = False,
) -> list[dict]:
    """Median (and p99) milliseconds per chunk in PyTorch eager for each batch size, on ``device``
    (``cuda``: the chunk's time includes a synchronize, as the server's includes the copy back)."""
    import torch

    from .bench_model import TINY_SIZES, bench_config, build_bench_model
    from .flow import sample_control_points

    torch.set_num_threads(threads)
    model = build_bench_model(bench_config(*TINY_SIZES) if tiny else None).to(device)
    cfg = model.cfg
    gen = torch.Generator().manual_seed(0)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    rows = []
    for b in batch_sizes:
        state = (torch.rand((b, cfg.state_history, cfg.state_dim), generator=gen) * 2 - 1).to(device)
        z = torch.randn((b, cfg.num_control_points, cfg.action_dim), generator=gen).to(device)

        def chunk():
            with torch.no_grad():
                out = sample_control_points(model, model.encode(state), z, steps)
            sync()
            return out

        for _ in range(WARMUP):
            chunk()
        times, started = [], time.perf_counter()
        while len(times) < min_runs or time.perf_counter() - started < seconds:
            t0 = time.perf_counter()
            chunk()
            times.append((time.perf_counter() - t0) * 1e3)
        rows.append({"layout": "pytorch-eager", "batch": b, "runs": len(times), "median_ms": float(np.median(times)),
                     "p99_ms": float(np.percentile(times, 99)), "threads": threads, "steps": steps,
                     "device": device})
    return rows


def report(files: list[Path]) -> str:
    """The Markdown table of every contender's median over rounds, per threads and batch."""
    samples: dict[tuple, list[float]] = defaultdict(list)
    for f in files:
        for row in json.loads(Path(f).read_text()):
            samples[(row["threads"], row["batch"], row["layout"])].append(row["median_ms"])
    keys = sorted({(t, b) for t, b, _ in samples})
    contenders = sorted({c for _, _, c in samples}, key=lambda c: (c != "pytorch-eager", c))
    head = "| threads | batch | " + " | ".join(contenders) + " | best vs eager |"
    lines = [head, "|" + "---:|" * (head.count("|") - 1)]
    for t, b in keys:
        meds = {c: float(np.median(samples[(t, b, c)])) for c in contenders if (t, b, c) in samples}
        eager = meds.get("pytorch-eager")
        cells = []
        for c in contenders:
            if c not in meds:
                cells.append("—")
            elif eager and c != "pytorch-eager":
                cells.append(f"{meds[c]:.0f} ms ({eager / meds[c]:.2f}x)")
            else:
                cells.append(f"{meds[c]:.0f} ms")
        ours = [v for c, v in meds.items() if c != "pytorch-eager"]
        best = f"{eager / min(ours):.2f}x" if eager and ours else "—"
        lines.append(f"| {t} | {b} | " + " | ".join(cells) + f" | {best} |")
    rounds = max(len(v) for v in samples.values())
    return "\n".join(lines) + f"\n\n(median over {rounds} rounds; in brackets: speed-up over PyTorch eager)"


def main(argv: list[str] | None = None) -> int:
    """CLI: ``eager`` or ``report``."""
    parser = argparse.ArgumentParser(prog="python -m abp_train.bench_sampling", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    eager = sub.add_parser("eager", help="time PyTorch eager and write JSON")
    eager.add_argument("--out", type=Path, required=True)
    eager.add_argument("--batches", default="1,16")
    eager.add_argument("--threads", type=int, default=1)
    eager.add_argument("--seconds", type=float, default=2.0)
    eager.add_argument("--min-runs", type=int, default=5)
    eager.add_argument("--steps", type=int, default=10)
    eager.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    eager.add_argument("--tiny", action="store_true", help="the tiny bench model (dry runs)")
    rep = sub.add_parser("report", help="print the table of several rounds' JSON files")
    rep.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args(argv)
    if args.command == "eager":
        batches = [int(b) for b in args.batches.split(",")]
        rows = time_eager(batches, args.threads, args.seconds, args.min_runs, args.steps, args.device, args.tiny)
        args.out.write_text(json.dumps(rows, indent=2))
        return 0
    print(report(args.files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
