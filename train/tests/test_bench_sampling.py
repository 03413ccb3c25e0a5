"""The bench-sampling report: medians over rounds per contender, and each one's speed-up over PyTorch eager."""

from __future__ import annotations

import json
from pathlib import Path

from abp_train.bench_sampling import report


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text(json.dumps(rows))
    return path


def test_the_report_takes_the_median_over_rounds_and_the_ratio_to_eager(tmp_path: Path) -> None:
    files = []
    # Three rounds: eager 300/280/290 ms (median 290), hoisted 150/140/145 (median 145).
    for i, (eager, hoisted) in enumerate([(300.0, 150.0), (280.0, 140.0), (290.0, 145.0)]):
        files.append(_write(tmp_path / f"e{i}.json", [{"layout": "pytorch-eager", "batch": 1, "threads": 1, "median_ms": eager}]))
        files.append(_write(tmp_path / f"h{i}.json", [{"layout": "fp32 hoisted", "batch": 1, "threads": 1, "median_ms": hoisted}]))
    table = report(files).splitlines()
    assert table[0] == "| threads | batch | pytorch-eager | fp32 hoisted | best vs eager |"
    assert table[2] == "| 1 | 1 | 290 ms | 145 ms (2.00x) | 2.00x |"
    assert table[-1] == "(median over 3 rounds; in brackets: speed-up over PyTorch eager)"


def test_a_missing_contender_is_a_dash_not_a_made_up_number(tmp_path: Path) -> None:
    f = _write(tmp_path / "r.json", [
        {"layout": "fp32 unrolled", "batch": 16, "threads": 2, "median_ms": 900.0},
        {"layout": "pytorch-eager", "batch": 1, "threads": 2, "median_ms": 250.0},
    ])
    lines = report([f]).splitlines()
    assert lines[2] == "| 2 | 1 | 250 ms | — | — |"
    assert lines[3] == "| 2 | 16 | — | 900 ms | — |"


def test_eager_times_the_tiny_model_on_the_named_device_with_its_p99() -> None:
    from abp_train.bench_sampling import time_eager

    rows = time_eager([1, 2], threads=1, seconds=0.0, min_runs=3, steps=2, device="cpu", tiny=True)
    assert [(r["batch"], r["runs"], r["device"], r["steps"]) for r in rows] == [(1, 3, "cpu", 2), (2, 3, "cpu", 2)]
    for r in rows:
        assert 0 < r["median_ms"] <= r["p99_ms"]
