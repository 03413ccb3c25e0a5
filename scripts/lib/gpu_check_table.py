"""The one table of ``scripts/gpu-check.sh``: reads what its steps wrote into OUT and prints Markdown.

``python3 scripts/lib/gpu_check_table.py OUT DEVICES TORCH_DEVICE``. Inputs in OUT: ``bench-*.json``
(abp-server's ``batch_latency`` rows, with ``*.mem``: the peak GPU MiB of that run), ``eager.json``
(``abp_train.bench_sampling eager``), ``load-N.json`` (``abp-loadtest --report``), ``decode.log``
(``image_decode``'s table). A missing input is a row saying so, never a made-up figure.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def bench_rows(out: Path) -> list[str]:
    """One line per (package, provider, precision, layout, batch)."""
    lines = [
        "| package, provider, precision, layout | batch | p50 ms | p99 ms | chunks/s | GPU MiB (peak of run) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for f in sorted(out.glob("bench-*.json")):
        rows = _read_json(f) or []
        mem_file = out / (f.stem.removeprefix("bench-") + ".mem")
        mem = mem_file.read_text().strip() if mem_file.is_file() else "-"
        for r in rows:
            p50, p99 = r["median_ms"], r.get("p99_ms", float("nan"))
            lines.append(
                f"| {r['layout']} | {r['batch']} | {p50:.2f} | {p99:.2f} | {r['batch'] * 1e3 / p50:.1f} | {mem or '-'} |"
            )
        if not rows:
            lines.append(f"| {f.stem} | — | failed (see {f.stem.removeprefix('bench-')}.log) | | | |")
    return lines


def anchor_rows(out: Path, torch_device: str) -> list[str]:
    """PyTorch eager per batch, and the ratio of the fastest DiT fp32 server row at batch 1."""
    eager = _read_json(out / "eager.json")
    if not eager:
        return [f"PyTorch eager on {torch_device}: no result (see eager.log)"]
    lines = [f"| PyTorch eager ({torch_device}, DiT fp32) | batch | p50 ms | p99 ms | chunks/s |", "|---|---:|---:|---:|---:|"]
    for r in eager:
        lines.append(
            f"| pytorch-eager | {r['batch']} | {r['median_ms']:.2f} | {r.get('p99_ms', float('nan')):.2f} |"
            f" {r['batch'] * 1e3 / r['median_ms']:.1f} |"
        )
    base = next((r["median_ms"] for r in eager if r["batch"] == 1), None)
    dit = [
        r for f in out.glob("bench-dit-*-fp32.json") for r in (_read_json(f) or []) if r["batch"] == 1
    ]
    if base and dit:
        best = min(dit, key=lambda r: r["median_ms"])
        lines.append("")
        lines.append(
            f"Batch 1: eager {base:.2f} ms / best server row `{best['layout']}` {best['median_ms']:.2f} ms ="
            f" **{base / best['median_ms']:.2f}x** (goal 2.5x)"
        )
    return lines


def load_rows(out: Path) -> list[str]:
    """One line per robot count of the load test."""
    lines = [
        "| mock robots at 30 Hz | served | p50 / p99 round trip ms | batch p50 | server cores busy | verdict |",
        "|---:|---:|---:|---:|---:|---|",
    ]
    files = sorted(out.glob("load-*.json"), key=lambda p: int(p.stem.split("-")[1]))
    for f in files:
        r = _read_json(f)
        if not isinstance(r, dict):
            lines.append(f"| {f.stem.split('-')[1]} | failed (see {f.stem}.log) | | | | |")
            continue
        rtt, cpu = r.get("round_trip_ms", {}), r.get("cpu") or {}
        limit = r.get("limit")
        verdict = "holds" if not limit else f"limit: {limit.get('kind', limit) if isinstance(limit, dict) else limit}"
        lines.append(
            f"| {r['robots']} | {r['served_percent']:.2f} % | {rtt.get('p50', float('nan')):.2f} / {rtt.get('p99', float('nan')):.2f}"
            f" | {r.get('batch_size', {}).get('p50', float('nan')):.0f} | {cpu.get('server_cores_busy', float('nan')):.2f} | {verdict} |"
        )
    return lines


def decode_share(out: Path) -> str:
    """Decode time of two 224x224 JPEG cameras per request, and its share of the server's busy CPU at
    the largest load test's served rate (decode seconds per second / server cores busy)."""
    try:
        text = (out / "decode.log").read_text()
    except OSError:
        return "image decode: no result (see decode.log)"
    m = re.search(r"\| two cameras \| [\d.]+ µs \(\+([\d.]+) µs over no image\)", text)
    if not m:
        return "image decode: table not found in decode.log"
    decode_us = float(m.group(1))
    loads = [r for r in (_read_json(f) for f in out.glob("load-*.json")) if isinstance(r, dict)]
    line = f"Image decode (two 224x224 JPEG cameras, one core): {decode_us:.0f} µs per request."
    if loads:
        top = max(loads, key=lambda r: r["robots"])
        busy = (top.get("cpu") or {}).get("server_cores_busy")
        rate = top.get("requests_per_s", 0.0)
        if busy:
            line += (
                f" At the {top['robots']}-robot load ({rate:.0f} requests/s, server {busy:.2f} cores busy) decoding"
                f" would take {rate * decode_us / 1e6:.2f} cores, {100 * rate * decode_us / 1e6 / busy:.0f} % of the"
                " server's busy CPU (mock robots send no images: the decode is added, not measured in the load)."
            )
    return line


def main(argv: list[str]) -> int:
    """Prints the table; exit 0 (the script's status says whether each step ran)."""
    out, devices, torch_device = Path(argv[0]), argv[1], argv[2]
    print(f"## gpu-check (ONNX providers: {devices}; PyTorch device: {torch_device})\n")
    print("\n".join(bench_rows(out)))
    print()
    print("\n".join(anchor_rows(out, torch_device)))
    print()
    print("\n".join(load_rows(out)))
    print()
    print(decode_share(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
