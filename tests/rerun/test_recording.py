"""`abp-client run --rerun run.rrd`, read back with the rerun-sdk dataframe API.

A real `abp-server` serving `models/oracle` on loopback and a real `abp-client run --robot sim` with both
`--record run.csv` and `--rerun run.rrd`; the recording is then read back as a user would (`rr.server.Server`
over the file, `dataset.reader(index=...)`, a DataFusion frame to pyarrow) and checked against the CSV
recorder and the JSON report:

- every joint's commanded value equals the CSV's `cmd_<joint>`, tick for tick and exactly (Rerun stores
  the scalars as f64 and the CSV holds each command in its shortest round-trip form);
- measured and planned likewise;
- one `chunk/id` entry and one "new chunk" event-log line per chunk the report counts (`inferences`), at
  distinct arrival times;
- `tick/switched` is 1 exactly at the CSV's switch ticks, each the tick a `chunk/id` entry was planned for,
  carrying that chunk's id as the CSV's trajectory id.

Binaries: `$ABP_TEST_SERVER_BIN` / `$ABP_TEST_CLIENT_BIN`, else `target/debug/abp-server` and
`target/debug/abp-client`; the client must be built with `--features rerun` (`make test` does). A missing
binary or a client without the feature fails the test (never skips it).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import time
from pathlib import Path

import pyarrow as pa
import pytest
import rerun as rr

REPO_ROOT = Path(__file__).resolve().parents[2]
ORACLE_MODEL_DIR = REPO_ROOT / "models" / "oracle"
GRPC_ADDR_PREFIX = "abp-server: grpc listening on "
STARTUP_TIMEOUT_S = 30.0
RUN_TIMEOUT_S = 60.0
RUN_DURATION_S = 4.0
GOAL_A = "0.4,0.8,-0.6,0.3,0.2,-0.3,0.0"
GOAL_B = "-0.3,1.3,-1.0,-0.2,-0.3,0.4,0.0"


def binary(env: str, name: str) -> Path:
    path = Path(os.environ.get(env, REPO_ROOT / "target" / "debug" / name))
    if not path.is_file():
        pytest.fail(f"{name} not found at {path}: build it first (see the docstring)", pytrace=False)
    return path


@pytest.fixture(scope="module")
def server_url():
    env = {k: v for k, v in os.environ.items() if not k.startswith("ABP_SERVER_")}
    env.setdefault("RUST_LOG", "warn")
    proc = subprocess.Popen(
        [
            str(binary("ABP_TEST_SERVER_BIN", "abp-server")),
            "--model",
            str(ORACLE_MODEL_DIR),
            "--listen",
            "127.0.0.1:0",
            "--metrics",
            "127.0.0.1:0",
            "--plaintext",
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        assert proc.stdout is not None
        url = None
        for line in proc.stdout:
            if line.startswith(GRPC_ADDR_PREFIX):
                url = "http://" + line.removeprefix(GRPC_ADDR_PREFIX).strip()
                break
            if time.monotonic() > deadline:
                break
        if url is None:
            pytest.fail(f"abp-server printed no address (exit {proc.poll()})", pytrace=False)
        yield url  # the client waits for the server to answer (--startup-timeout)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def run(server_url, tmp_path_factory):
    out = tmp_path_factory.mktemp("rerun")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ABP_CLIENT_")}
    cmd = [
        str(binary("ABP_TEST_CLIENT_BIN", "abp-client")),
        "run",
        "--server",
        server_url,
        "--robot",
        "sim",
        "--duration",
        str(RUN_DURATION_S),
        "--goal",
        GOAL_A,
        "--goal-at",
        f"{RUN_DURATION_S / 2}={GOAL_B}",
        "--seed",
        "1",
        "--realtime-priority",
        "0",
        "--status-interval",
        "0",
        "--record",
        str(out / "run.csv"),
        "--report",
        str(out / "run.json"),
        "--rerun",
        str(out / "run.rrd"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, env=env)
    assert done.returncode == 0, f"abp-client failed:\n{done.stdout}\n{done.stderr}"
    with open(out / "run.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    report = json.loads((out / "run.json").read_text())
    return out / "run.rrd", rows, report


@pytest.fixture(scope="module")
def read(run):
    """`read(index, contents)`: the recording's rows on timeline `index` for the entity expression
    `contents`, as a user reads them (a local Rerun server over the file, a DataFusion frame)."""
    rrd = run[0]
    with rr.server.Server(host="127.0.0.1", datasets={"run": [str(rrd)]}) as server:
        dataset = server.client().get_dataset("run")

        def read_table(index: str, contents: str) -> pa.Table:
            return dataset.filter_contents([contents]).reader(index=index).to_arrow_table()

        yield read_table


def scalar_series(table: pa.Table, entity: str, index: str) -> dict[int, float]:
    """`{index value: scalar}` of the `Scalars` column of `entity` (one scalar per row)."""
    column = f"{entity}:Scalars:scalars"
    assert column in table.column_names, f"{column} not in {table.column_names}"
    out = {}
    for key, values in zip(table.column(index).to_pylist(), table.column(column).to_pylist(), strict=True):
        if values is not None:
            assert len(values) == 1, (entity, key, values)
            out[key] = values[0]
    return out


def test_commanded_measured_and_planned_joints_equal_the_csv_tick_for_tick(run, read):
    _, rows, report = run
    names = [c.removeprefix("cmd_") for c in rows[0] if c.startswith("cmd_")]
    assert len(names) == 7 and len(rows) == report["ticks"] > 100
    table = read("tick", "/joint/**")
    for name in names:
        for series, prefix in (("commanded", "cmd"), ("measured", "meas"), ("planned", "plan")):
            logged = scalar_series(table, f"/joint/{name}/{series}", "tick")
            expected = {int(r["tick"]): float(r[f"{prefix}_{name}"]) for r in rows}
            assert logged.keys() == expected.keys(), f"{name} {series}: ticks differ"
            mismatched = [t for t in expected if logged[t] != expected[t]]
            assert not mismatched, f"{name} {series}: ticks {mismatched[:5]} differ"


def test_one_chunk_entry_per_response_and_switches_at_the_planned_ticks(run, read):
    _, rows, report = run
    assert report["inferences"] > 10
    by_time = read("session_time", "/chunk/id")
    chunk_ids = [v[0] for v in by_time.column("/chunk/id:Scalars:scalars").to_pylist() if v is not None]
    assert len(chunk_ids) == report["inferences"], "one chunk/id entry per chunk the report counts"
    assert len(set(chunk_ids)) == len(chunk_ids)
    # And one "new chunk" line per chunk in the event log, at its arrival (the frame has one row per
    # index value; arrivals never share one with a tick's events).
    events = read("session_time", "/events")
    texts = [t[0] for t in events.column("/events:TextLog:text").to_pylist() if t is not None]
    assert sum(t.startswith("new chunk ") for t in texts) == report["inferences"]

    by_tick = read("tick", "/chunk/id")
    planned: dict[int, list[int]] = {}
    for tick, ids in zip(
        by_tick.column("tick").to_pylist(), by_tick.column("/chunk/id:Scalars:scalars").to_pylist(), strict=True
    ):
        if ids is not None:
            planned.setdefault(tick, []).extend(int(i) for i in ids)

    switched = scalar_series(read("tick", "/tick/switched"), "/tick/switched", "tick")
    csv_switches = {int(r["tick"]) for r in rows if r["switched"] == "1"}
    assert {t for t, v in switched.items() if v == 1.0} == csv_switches
    assert len(csv_switches) == report["chunk_switches"]
    # Each switch runs the chunk planned for that tick; a plan the link published after its tick had
    # begun (a late switch, counted by the report) takes over at the next tick instead.
    trajectory = {int(r["tick"]): int(r["trajectory_id"]) for r in rows}
    planned_tick = {i: t for t, ids in planned.items() for i in ids}
    on_time = [t for t in csv_switches if planned_tick.get(trajectory[t]) == t]
    late = [t for t in csv_switches if t not in on_time]
    assert all(planned_tick.get(trajectory[t], t + 1) < t for t in late), f"switches {late} run no planned chunk"
    assert len(late) <= report["late_switches"], f"switches {late} not at their planned ticks"
