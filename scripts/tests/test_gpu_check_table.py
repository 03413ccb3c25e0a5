"""The table of scripts/gpu-check.sh from its steps' files: figures passed through, derived ones exact,
missing steps named rather than invented."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "lib"))

import gpu_check_table as t  # noqa: E402


def _bench(out: Path, name: str, rows: list[dict], mem: str) -> None:
    (out / f"bench-{name}.json").write_text(json.dumps(rows))
    (out / f"{name}.mem").write_text(mem + "\n")


def test_bench_rows_give_chunks_per_second_and_the_runs_peak_memory(tmp_path: Path) -> None:
    _bench(tmp_path, "dit-cuda-fp32", [{"layout": "dit cuda fp32 unrolled", "batch": 16, "median_ms": 8.0, "p99_ms": 9.5}], "2345")
    lines = t.bench_rows(tmp_path)
    assert lines[2] == "| dit cuda fp32 unrolled | 16 | 8.00 | 9.50 | 2000.0 | 2345 |"


def test_the_anchor_ratio_is_eager_over_the_fastest_dit_fp32_row_at_batch_1(tmp_path: Path) -> None:
    _bench(tmp_path, "dit-cuda-fp32", [
        {"layout": "dit cuda fp32 per-step", "batch": 1, "median_ms": 10.0, "p99_ms": 11.0},
        {"layout": "dit cuda fp32 unrolled", "batch": 1, "median_ms": 4.0, "p99_ms": 5.0},
        {"layout": "dit cuda fp32 unrolled", "batch": 4, "median_ms": 1.0, "p99_ms": 1.0},
    ], "100")
    _bench(tmp_path, "dit-cuda-fp16", [{"layout": "dit cuda fp16 unrolled", "batch": 1, "median_ms": 1.0, "p99_ms": 1.0}], "90")
    (tmp_path / "eager.json").write_text(json.dumps([{"batch": 1, "median_ms": 12.0, "p99_ms": 13.0}]))
    lines = t.anchor_rows(tmp_path, "cuda")
    assert lines[2] == "| pytorch-eager | 1 | 12.00 | 13.00 | 83.3 |"
    assert lines[-1] == "Batch 1: eager 12.00 ms / best server row `dit cuda fp32 unrolled` 4.00 ms = **3.00x** (goal 2.5x)"


def test_load_rows_and_the_decode_share(tmp_path: Path) -> None:
    report = {"robots": 64, "served_percent": 99.5, "round_trip_ms": {"p50": 3.0, "p99": 12.25},
              "batch_size": {"p50": 7.0}, "cpu": {"server_cores_busy": 2.0}, "limit": None, "requests_per_s": 1000.0}
    (tmp_path / "load-64.json").write_text(json.dumps(report))
    (tmp_path / "load-8.json").write_text("not json")
    lines = t.load_rows(tmp_path)
    assert lines[2:] == ["| 8 | failed (see load-8.log) | | | | |", "| 64 | 99.50 % | 3.00 / 12.25 | 7 | 2.00 | holds |"]
    (tmp_path / "decode.log").write_text("| two cameras | 900.0 µs (+800.0 µs over no image) | 1250 |\n")
    # 1000 requests/s x 800 µs = 0.80 cores, 40 % of the 2 busy cores.
    assert t.decode_share(tmp_path).endswith(
        "decoding would take 0.80 cores, 40 % of the server's busy CPU (mock robots send no images: the decode is added, not measured in the load)."
    )


def test_missing_steps_are_named_not_invented(tmp_path: Path) -> None:
    assert t.anchor_rows(tmp_path, "cuda") == ["PyTorch eager on cuda: no result (see eager.log)"]
    assert t.decode_share(tmp_path) == "image decode: no result (see decode.log)"
    assert t.load_rows(tmp_path)[2:] == []
