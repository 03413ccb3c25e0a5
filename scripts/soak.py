#!/usr/bin/env python3
"""Soak test of the ABPolicy runtime (`make soak`, not part of `make test`).

What runs (release binaries; every child in its own process group, killed on every exit path):
  - `abp-server --model models/turntable` (the state policy: the mock robots of `abp-loadtest` send no
    images and refuse a camera model, see loadtest/README.md), restarted every `--restart-every` s:
    SIGTERM, wait for it to exit (it drains), start it again on the same port;
  - `abp-proxy` (tests/src/bin/abp-proxy.rs: the end-to-end tests' in-process fault proxy as a process)
    between every robot and the server: `--latency-ms` +- `--jitter-ms` each way, and `--outages`
    outages of `--outage-s` s each (a silent network by default: `--outage-kind freeze`), placed at about
    i/(n+1) of the run and moved to the middle of a server lifetime, away from the restarts;
  - `abp-loadtest --robots N` mock robots through the proxy, writing a snapshot of their counters every
    `--sample-every` s (`--snapshots`: requests, responses, abandoned, in flight, breaks, timeouts,
    starved ticks, each window's round trips);
  - one real `abp-client run --robot sim` through the proxy (`--report run.json --record run.csv`).
Nobody tells the clients about a restart or an outage: they must reconnect by themselves.

Every `--sample-every` s (10) the harness records, into out/soak/samples.csv: VmRSS, Threads (from
/proc/PID/status) and open fds (/proc/PID/fd) of the server, the client, the load tester and the proxy;
the server's /metrics (`abp_streams_in_flight`, `abp_connections_open`, `abp_requests_in_flight`,
`abp_requests_total`, `abp_errors_total`, queue-wait / encode / denoise means over the window from their
histograms); and the load tester's latest snapshot (round trip p50/p99/max of the window as the robots
saw it, through the proxy).

Windows. An *event window* is a restart ([SIGTERM - 1 s, server ready + `--settle-s`]) or an outage
([start - 1 s, end + `--settle-s`]); the first `--warmup-s` s (robots connecting, first chunks, the
allocators growing to their working set) are a window too. Failures caused by an event are expected
inside its window and are failures anywhere else.

Leak rule (`leak_verdict`). For each series (RSS, fds, threads of each process; the server's open
streams and connections) take the samples after the warm-up, outside every window, and, for the
server, also not within `--life-warmup-s` of the start of its process (each restart begins a new
process with its own warm-up). Group them by process lifetime (the server's PID changes at each
restart; the other processes have one lifetime) and fit one common slope with a separate intercept per
lifetime (the within-lifetime least-squares slope, b = sum (t - mean_g t)(y - mean_g y) /
sum (t - mean_g t)^2, with its standard error from the residuals). Restarts therefore never look like a
drop or a rise, and a leak that restarts hide (each lifetime grows, then starts again from low) is still
caught. A series fails when b > its limit AND b > 2 standard errors (the growth is both large and not
noise). The samples are also split at every restart and outage window: each stretch between two
events gets its own level, because a reconnect storm raises RSS once (the allocator keeps its
high-water mark: +4 MiB for the server after a 20 s outage on the development machine) and that step
is not growth. A process that lives through the whole run (client, load tester, proxy) must in
addition not grow from its first stretch to its last by more than the limit per minute (steps that
add up at every event are a leak per reconnect). Limits, per minute: RSS 0.5 MiB, fds 0.5, threads
0.5, streams and connections 0.5; the real client's RSS 0.1 (`CLIENT_RSS_LIMIT_MIB_PER_MIN`: it lives on
the robot PC for days, in fixed memory by design). A leak of
1 MiB/min gives b = 1 MiB/min with a standard error of a few KiB/min over 30 min of 10 s samples: caught;
a flat series with noise gives |b| of the order of its standard error: not caught. A short run (3 min)
has few samples per lifetime; the rule then only reports, it cannot prove much either way.
Streams are also bounded: outside the windows the server's `abp_streams_in_flight` must not exceed the
fleet (robots + the real client); stale streams after an outage show there at once.

Request accounting (`request_accounting`). Every request a mock robot sends is answered (`responses`:
a chunk, a stale chunk, an in-band error, a protocol violation), abandoned (`abandoned`: its session
ended first: the stream broke, the server closed it, no response within the link's response timeout of
about 1.2 s, shutdown) or in flight (one per robot at most). Failures:
  - lost: a request in flight for longer than `LOST_AFTER_MS` at a snapshot outside the windows (never
    answered and never given up on), or, at the end (robots stopped, nothing in flight), requests -
    responses - abandoned > 0 (the load tester's `lost_requests`), or a snapshot whose counters do not
    add up by more than the fleet (reads of a running robot may be off by one request each);
  - abandoned or timed out outside the windows: a stream broke or a response never came while there
    was no restart and no outage.
In-band errors are answers (counted in the report, not failures).

Real client (`client_checks`): exit status 0 and no `error`; 0 position / velocity / acceleration limit
violations; boundary jump max within the acceleration limit a_max dt^2 (5 rad/s^2 at 30 Hz: 5.56e-3
rad/tick^2, plus 1 %); 0 starved ticks outside the windows (from run.csv, ticks mapped to the harness
clock by the client's start time); 0 dropped records; at least one reconnect per restart; deadlines
missed on at most 1 % of ticks (a shared, loaded host).

Every mock robot must have been served in the last `--settle-s` s of the run (each one reconnected after
the last event).

The load tester's own exit status is recorded (`loadtest_exit_status`) but not judged: it is 1 whenever
its capacity verdict fails (`holds`: answers within its round-trip budget and no robot a chunk without
one), which every restart and outage is meant to cause; the harness does its own request accounting
above, and a load tester that wrote no report fails the soak.

Outputs in `--out` (out/soak): report.json (settings, events, figures, verdicts, failures), samples.csv,
soak.png (RSS of server and client, round trip p50/p99 per window, streams; restarts and outages
marked), snapshots.jsonl, loadtest.json, run.json, run.csv and the logs of every process. Prints a short
table; exits 1 with one line per failure.
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: A request in flight longer than this at a snapshot is lost (the link gives up after about 1.2 s).
LOST_AFTER_MS = 5000.0
#: Leak limits per minute, by kind of series.
LEAK_LIMITS_PER_MIN = {"rss_mib": 0.5, "fds": 0.5, "threads": 0.5, "streams": 0.5, "connections": 0.5}
#: The real client's RSS limit, MiB/min, tighter than the others': it runs on the robot PC for days
#: and holds a fixed amount of memory by design (its run report accumulates figures, not series,
#: `client/src/motion.rs`); the only thing that fills is the 10-minute acceleration window, about
#: 1 MiB once. The series it kept before grew 0.34 MiB/min, which this limit catches.
CLIENT_RSS_LIMIT_MIB_PER_MIN = 0.1
#: Acceleration limit of the simulated Piper (rad/s^2) and the control rate (Hz): the boundary jump cap.
A_MAX_RAD_S2 = 5.0
RATE_HZ = 30.0
JUMP_LIMIT = A_MAX_RAD_S2 / RATE_HZ**2 * 1.01
#: Most deadlines the real client may miss, as a share of its ticks.
MAX_MISSED_DEADLINE_SHARE = 0.01
#: Longest wait for a server to exit after SIGTERM, or to be ready after starting, s.
SERVER_EXIT_TIMEOUT_S = 30.0
SERVER_READY_TIMEOUT_S = 60.0
#: Longest wait for the clients to finish after the run, s.
CLIENT_EXIT_TIMEOUT_S = 90.0
#: Scrape timeout of /metrics, s.
SCRAPE_TIMEOUT_S = 2.0
#: Slack before an event's window, s.
WINDOW_BEFORE_S = 1.0


# ----------------------------------------------------------------------------------------------
# Pure functions (tested in scripts/tests/test_soak.py)


@dataclass(frozen=True)
class Window:
    """A span of the harness clock in which an event's effects are expected."""

    kind: str
    start_s: float
    end_s: float

    def overlaps(self, a: float, b: float) -> bool:
        """Whether [a, b] meets the window."""
        return a <= self.end_s and b >= self.start_s

    def contains(self, t: float) -> bool:
        return self.start_s <= t <= self.end_s


def in_any(t: float, windows: list[Window]) -> bool:
    return any(w.contains(t) for w in windows)


def plan_outages(duration_s: float, restart_every_s: float, count: int, outage_s: float) -> list[tuple[float, float]]:
    """`count` outages of `outage_s` at about i/(count+1) of the run, each moved to the middle of the
    server lifetime (between two restarts) it falls in, so that outages and restarts never overlap."""
    out = []
    for i in range(1, count + 1):
        at = duration_s * i / (count + 1)
        if restart_every_s > 0:
            life = math.floor(at / restart_every_s)
            centre = (life + 0.5) * restart_every_s
            if centre + outage_s / 2 > duration_s:
                centre = (life - 0.5) * restart_every_s
        else:
            centre = at
        start = max(0.0, centre - outage_s / 2)
        if out and start < out[-1][1] + outage_s:
            raise ValueError(f"{count} outages of {outage_s:g} s do not fit apart between the restarts of a {duration_s:g} s run")
        out.append((start, start + outage_s))
    return out


def plan_restarts(duration_s: float, restart_every_s: float) -> list[float]:
    """Restart times: every `restart_every_s` from the start, none in the run's last 10 %."""
    if restart_every_s <= 0:
        return []
    times, t = [], restart_every_s
    while t < duration_s * 0.95 - 1e-9:
        times.append(t)
        t += restart_every_s
    return times


def pooled_slope(ts: list[float], ys: list[float], groups: list[object]) -> tuple[float, float, int]:
    """Least-squares slope common to all groups, each with its own intercept (per unit of t), its
    standard error, and the samples used. Groups with fewer than 3 samples are left out. (nan, nan,
    n) when too few samples remain to tell."""
    by: dict[object, list[tuple[float, float]]] = {}
    for t, y, g in zip(ts, ys, groups):
        if math.isfinite(t) and math.isfinite(y):
            by.setdefault(g, []).append((t, y))
    sxx = sxy = 0.0
    n = 0
    kept = []
    for pts in by.values():
        if len(pts) < 3:
            continue
        mt = sum(p[0] for p in pts) / len(pts)
        my = sum(p[1] for p in pts) / len(pts)
        kept.append((pts, mt, my))
        for t, y in pts:
            sxx += (t - mt) ** 2
            sxy += (t - mt) * (y - my)
        n += len(pts)
    dof = n - len(kept) - 1
    if sxx <= 0 or dof < 1:
        return math.nan, math.nan, n
    b = sxy / sxx
    ss = sum((y - my - b * (t - mt)) ** 2 for pts, mt, my in kept for t, y in pts)
    se = math.sqrt(ss / dof / sxx)
    return b, se, n


@dataclass
class LeakVerdict:
    name: str
    slope_per_min: float
    se_per_min: float
    samples: int
    limit_per_min: float
    leaks: bool
    net_per_min: float = math.nan

    def line(self) -> str:
        net = f", {self.net_per_min:+.3f}/min from the first segment to the last" if math.isfinite(self.net_per_min) else ""
        return (
            f"{self.name} grows {self.slope_per_min:+.3f}/min (+- {self.se_per_min:.3f}, {self.samples} samples){net}, "
            f"limit {self.limit_per_min:.3g}/min"
        )


def segment_keys(ts: list[float], lives: list[object], windows: list[Window]) -> list[tuple[object, int]]:
    """Segment of each sample: its process lifetime and how many restart or outage windows ended
    before it. Each segment gets its own level in the leak rule."""
    ends = sorted(w.end_s for w in windows if w.kind in ("restart", "outage"))
    return [(g, sum(1 for e in ends if e < t)) for t, g in zip(ts, lives)]


def net_growth_per_min(ts: list[float], ys: list[float], keys: list[object]) -> float:
    """(median of the last segment - median of the first) / (time between their middles), per minute,
    over the segments with at least 3 samples (nan with fewer than two such segments)."""
    by: dict[object, list[tuple[float, float]]] = {}
    for t, y, k in zip(ts, ys, keys):
        if math.isfinite(t) and math.isfinite(y):
            by.setdefault(k, []).append((t, y))
    segs = sorted((pts for pts in by.values() if len(pts) >= 3), key=lambda pts: pts[0][0])
    if len(segs) < 2:
        return math.nan
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    (t0, y0), (t1, y1) = [(med([p[0] for p in g]), med([p[1] for p in g])) for g in (segs[0], segs[-1])]
    return (y1 - y0) / (t1 - t0) * 60.0 if t1 > t0 else math.nan


def leak_verdict(
    name: str,
    ts: list[float],
    ys: list[float],
    lives: list[object],
    limit_per_min: float,
    excluded: list[Window],
    life_starts: dict[object, float] | None = None,
    life_warmup_s: float = 0.0,
    across_events: bool = False,
) -> LeakVerdict:
    """The leak rule of the module docstring on one series sampled at `ts` (s) with values `ys`:
    `lives` names each sample's process lifetime, and the samples are split further into segments
    at every restart or outage window in `excluded` (`segment_keys`). With `across_events` (a process that lives through
    the whole run) the net growth from the first segment to the last must stay under the limit too."""
    keep_t, keep_y, keep_g = [], [], []
    for t, y, g in zip(ts, ys, lives):
        if in_any(t, excluded):
            continue
        if life_starts is not None and t < life_starts.get(g, -math.inf) + life_warmup_s:
            continue
        keep_t.append(t)
        keep_y.append(y)
        keep_g.append(g)
    keys = segment_keys(keep_t, keep_g, excluded)
    b, se, n = pooled_slope(keep_t, keep_y, keys)
    b_min, se_min = b * 60.0, se * 60.0
    limit = limit_per_min
    leaks = bool(math.isfinite(b_min) and b_min > limit and b_min > 2.0 * se_min)
    net = net_growth_per_min(keep_t, keep_y, keys) if across_events else math.nan
    if math.isfinite(net) and net > limit:
        leaks = True
    return LeakVerdict(name, b_min, se_min, n, limit, leaks, net)


@dataclass
class Accounting:
    """What `request_accounting` found."""

    requests: int = 0
    responses: int = 0
    abandoned: int = 0
    abandoned_outside: int = 0
    timeouts_outside: int = 0
    breaks_outside: int = 0
    requests_outside: int = 0
    responses_outside: int = 0
    stuck_samples: int = 0
    oldest_in_flight_ms_outside: float = 0.0
    max_unaccounted: int = 0
    lost_at_end: int = 0
    failures: list[str] = field(default_factory=list)


def request_accounting(
    snapshots: list[dict],
    offset_s: float,
    windows: list[Window],
    fleet: int,
    lost_at_end: int,
    lost_after_ms: float = LOST_AFTER_MS,
) -> Accounting:
    """Sent / answered / abandoned / lost, from the load tester's cumulative snapshots (their `t_s` plus
    `offset_s` is the harness clock) and its final `lost_requests`; failures as in the module docstring.
    An interval between two snapshots counts as outside the windows only when it meets none."""
    acc = Accounting(lost_at_end=lost_at_end)
    prev = None
    for s in snapshots:
        t = s["t_s"] + offset_s
        acc.max_unaccounted = max(acc.max_unaccounted, abs(int(s.get("unaccounted", 0))))
        if not in_any(t, windows) and s.get("oldest_in_flight_ms", 0.0) > lost_after_ms:
            acc.stuck_samples += 1
        if not in_any(t, windows):
            acc.oldest_in_flight_ms_outside = max(acc.oldest_in_flight_ms_outside, s.get("oldest_in_flight_ms", 0.0))
        if prev is not None:
            t0 = prev["t_s"] + offset_s
            if not any(w.overlaps(t0, t) for w in windows):
                d = lambda k: int(s.get(k, 0)) - int(prev.get(k, 0))  # noqa: E731
                acc.abandoned_outside += d("abandoned")
                acc.timeouts_outside += d("response_timeouts")
                acc.breaks_outside += d("stream_breaks")
                acc.requests_outside += d("requests")
                acc.responses_outside += d("responses")
        prev = s
    if snapshots:
        last = snapshots[-1]
        acc.requests, acc.responses, acc.abandoned = last["requests"], last["responses"], last["abandoned"]
    if acc.stuck_samples:
        acc.failures.append(
            f"lost requests: {acc.stuck_samples} snapshot(s) outside restarts and outages with a request in flight "
            f"for over {lost_after_ms / 1e3:.0f} s (oldest {acc.oldest_in_flight_ms_outside:.0f} ms)"
        )
    if lost_at_end > 0:
        acc.failures.append(f"lost requests: {lost_at_end} sent, never answered and never abandoned (load tester's count at the end)")
    if acc.max_unaccounted > fleet:
        acc.failures.append(f"request counters do not add up: off by {acc.max_unaccounted} (more than the {fleet} robots)")
    if acc.abandoned_outside > 0 or acc.timeouts_outside > 0:
        acc.failures.append(
            f"requests failed outside restarts and outages: {acc.abandoned_outside} abandoned, "
            f"{acc.timeouts_outside} response timeouts, {acc.breaks_outside} stream breaks"
        )
    return acc


def streams_over_fleet(ts: list[float], streams: list[float], windows: list[Window], fleet: int) -> list[float]:
    """The server's open-stream counts above the fleet outside the windows (stale streams)."""
    return [n for t, n in zip(ts, streams) if not in_any(t, windows) and math.isfinite(n) and n > fleet]


def starved_outside(rows: list[tuple[float, bool]], offset_s: float, windows: list[Window]) -> int:
    """Starved ticks (time_s on the client's clock, flag) outside the windows."""
    return sum(1 for t, starved in rows if starved and not in_any(t + offset_s, windows))


def client_checks(report: dict | None, exit_code: int | None, starved_out: int, restarts: int) -> list[str]:
    """Failures of the real client's run (see the module docstring)."""
    if report is None:
        return [f"real client: no report (exit status {exit_code})"]
    fails = []
    if exit_code != 0:
        fails.append(f"real client: exit status {exit_code}")
    if report.get("error"):
        fails.append(f"real client: run failed: {report['error']}")
    for key in ("position_limit_violations", "velocity_limit_violations", "acceleration_limit_violations"):
        if report.get(key, 0) != 0:
            fails.append(f"real client: {report[key]} {key.replace('_', ' ')}")
    jump = (report.get("boundary_jump") or {}).get("max", 0.0)
    if jump > JUMP_LIMIT:
        fails.append(f"real client: boundary jump max {jump:.3e} rad/tick^2 over the limit {JUMP_LIMIT:.3e}")
    if starved_out > 0:
        fails.append(f"real client: {starved_out} starved ticks outside restarts and outages")
    if report.get("dropped_records", 0) > 0:
        fails.append(f"real client: {report['dropped_records']} tick records dropped by the recorder")
    if report.get("reconnects", 0) < restarts:
        fails.append(f"real client: {report.get('reconnects', 0)} reconnects for {restarts} restarts")
    ticks = max(1, report.get("ticks", 0))
    missed = report.get("missed_deadlines", 0)
    if missed / ticks > MAX_MISSED_DEADLINE_SHARE:
        fails.append(f"real client: {missed} of {ticks} deadlines missed (over {MAX_MISSED_DEADLINE_SHARE:.0%})")
    return fails


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus/OpenMetrics text -> {'name{labels}': value} (comments skipped)."""
    out = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            continue
    return out


def metric_sum(m: dict[str, float], name: str) -> float:
    """Sum of a family's series (`name` or `name{...}`)."""
    return sum(v for k, v in m.items() if k == name or k.startswith(name + "{"))


# ----------------------------------------------------------------------------------------------
# Processes


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the harness dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class Children:
    """Every child in its own process group, so that Ctrl-C reaches only the harness and every group
    can be ended on the way out."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], log: Path, stdin=None, env=None) -> subprocess.Popen:
        f = open(log, "ab")
        p = subprocess.Popen(
            argv,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=stdin if stdin is not None else subprocess.DEVNULL,
            process_group=0,
            preexec_fn=_die_with_parent,
            env=env,
            cwd=ROOT,
        )
        f.close()
        self.procs.append(p)
        return p

    def stop_all(self, grace_s: float = 5.0) -> None:
        live = [p for p in self.procs if p.poll() is None]
        for p in live:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        for p in live:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)


def proc_figures(pid: int | None) -> dict[str, float]:
    """VmRSS (KiB), Threads, open fds of `pid` (nan when it is gone)."""
    nan = {"rss_kib": math.nan, "threads": math.nan, "fds": math.nan}
    if pid is None:
        return nan
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return nan
    out = dict(nan)
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            out["rss_kib"] = float(line.split()[1])
        elif line.startswith("Threads:"):
            out["threads"] = float(line.split()[1])
    out["fds"] = float(fds)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(path: Path, needle: str, timeout_s: float, proc: subprocess.Popen | None = None) -> str | None:
    """The first line of `path` containing `needle`, polled until `timeout_s` (None: not in time or the
    process exited)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            for line in path.read_text(errors="replace").splitlines():
                if needle in line:
                    return line
        except OSError:
            pass
        if proc is not None and proc.poll() is not None:
            return None
        time.sleep(0.1)
    return None


def scrape(url: str) -> dict[str, float]:
    try:
        with urllib.request.urlopen(url, timeout=SCRAPE_TIMEOUT_S) as r:
            return parse_metrics(r.read(4 << 20).decode(errors="replace"))
    except (OSError, ValueError):
        return {}


def read_jsonl(path: Path) -> list[dict]:
    out = []
    try:
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line being written
    except OSError:
        pass
    return out


def block_extra(model: Path) -> list[str]:
    """`--extra NAME=...` at the middle of each extra's training range (the state policy's block pose)."""
    spec = json.loads((model / "policy.json").read_text())
    args = []
    for e in spec["observation"].get("extras", []):
        n = 1
        for d in e["shape"]:
            n *= d
        lo, hi = e.get("min"), e.get("max")
        vals = [(a + b) / 2 for a, b in zip(lo, hi)] if lo and hi else [0.0] * n
        args += ["--extra", f"{e['name']}=" + ",".join(f"{v:.6g}" for v in vals)]
    return args


# ----------------------------------------------------------------------------------------------
# The run


class Soak:
    def __init__(self, args: argparse.Namespace) -> None:
        self.a = args
        self.out = Path(args.out)
        self.bin = Path(args.bin_dir)
        self.children = Children()
        self.t0 = time.monotonic()
        self.server: subprocess.Popen | None = None
        self.server_life = 0
        self.life_starts: dict[int, float] = {}
        self.events: list[dict] = []
        self.windows: list[Window] = []
        self.samples: list[dict] = []
        self.prev_metrics: tuple[int | None, dict[str, float]] = (None, {})
        self.grpc_port = free_port()
        self.metrics_port = free_port()
        self.proxy_port = free_port()

    def now(self) -> float:
        return time.monotonic() - self.t0

    def log(self, msg: str) -> None:
        print(f"soak {self.now():7.1f} s  {msg}", flush=True)

    # -- server
    def start_server(self) -> float:
        self.server_life += 1
        log = self.out / f"server-{self.server_life}.log"
        self.server = self.children.start(
            [
                str(self.bin / "abp-server"),
                "--model", str(self.a.model),
                "--listen", f"127.0.0.1:{self.grpc_port}",
                "--metrics", f"127.0.0.1:{self.metrics_port}",
                "--plaintext",
            ],
            log,
        )
        line = wait_for_line(log, "grpc listening on", SERVER_READY_TIMEOUT_S, self.server)
        if line is None:
            raise RuntimeError(f"abp-server did not start (see {log})")
        t = self.now()
        self.life_starts[self.server_life] = t
        return t

    def restart_server(self) -> None:
        assert self.server is not None
        t_term = self.now()
        self.log(f"restart {self.server_life}: SIGTERM to abp-server {self.server.pid}")
        self.server.send_signal(signal.SIGTERM)
        try:
            code = self.server.wait(timeout=SERVER_EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.server.pid, signal.SIGKILL)
            code = self.server.wait(timeout=5)
            self.failures.append(f"abp-server {self.server.pid} did not exit within {SERVER_EXIT_TIMEOUT_S:.0f} s of SIGTERM")
        if code != 0:
            self.failures.append(f"abp-server {self.server.pid} exited with status {code} after SIGTERM")
        t_exit = self.now()
        t_ready = self.start_server()
        self.log(f"restart: exited in {t_exit - t_term:.1f} s, serving again after {t_ready - t_term:.1f} s (pid {self.server.pid})")
        self.events.append({"kind": "restart", "sigterm_s": t_term, "exited_s": t_exit, "ready_s": t_ready, "exit_status": code})
        self.windows.append(Window("restart", t_term - WINDOW_BEFORE_S, t_ready + self.a.settle_s))

    # -- proxy
    def proxy_cmd(self, cmd: str) -> None:
        assert self.proxy.stdin is not None
        self.proxy.stdin.write((cmd + "\n").encode())
        self.proxy.stdin.flush()

    # -- sampling
    def sample(self) -> None:
        t = self.now()
        row: dict[str, float | int | str] = {"t_s": round(t, 2), "server_pid": self.server.pid if self.server else 0, "server_life": self.server_life}
        for name, p in (("server", self.server), ("client", self.client), ("loadtest", self.loadtest), ("proxy", self.proxy)):
            pid = p.pid if p is not None and p.poll() is None else None
            for k, v in proc_figures(pid).items():
                row[f"{name}_{k}"] = v
        m = scrape(f"http://127.0.0.1:{self.metrics_port}/metrics")
        pid = self.server.pid if self.server else None
        prev_pid, prev = self.prev_metrics
        row["streams"] = m.get("abp_streams_in_flight", math.nan)
        row["connections"] = m.get("abp_connections_open", math.nan)
        row["requests_in_flight"] = m.get("abp_requests_in_flight", math.nan)
        row["server_requests_total"] = metric_sum(m, "abp_requests_total") if m else math.nan
        row["server_errors_total"] = metric_sum(m, "abp_errors_total") if m else math.nan
        for h in ("queue_wait", "encode", "denoise"):
            s, c = metric_sum(m, f"abp_{h}_seconds_sum"), metric_sum(m, f"abp_{h}_seconds_count")
            if m and prev and prev_pid == pid:
                ds, dc = s - metric_sum(prev, f"abp_{h}_seconds_sum"), c - metric_sum(prev, f"abp_{h}_seconds_count")
                row[f"{h}_mean_ms"] = 1e3 * ds / dc if dc > 0 else math.nan
            else:
                row[f"{h}_mean_ms"] = math.nan
        if m:
            self.prev_metrics = (pid, m)
        snaps = read_jsonl(self.out / "snapshots.jsonl")
        if snaps:
            s = snaps[-1]
            row["lt_t_s"] = s["t_s"]
            for k in ("requests", "responses", "abandoned", "in_flight", "unaccounted", "oldest_in_flight_ms",
                      "response_timeouts", "stream_breaks", "reconnects", "connected", "starved_ticks", "window_responses",
                      "window_rtt_p50_ms", "window_rtt_p99_ms", "window_rtt_max_ms"):
                row[f"lt_{k}"] = s.get(k, math.nan)
        row["in_window"] = int(in_any(t, self.windows + self.planned_windows))
        self.samples.append(row)

    # -- main
    def run(self) -> int:
        a = self.a
        self.failures: list[str] = []
        self.out.mkdir(parents=True, exist_ok=True)
        for f in self.out.glob("*"):
            if f.is_file():
                f.unlink()
        for b in ("abp-server", "abp-client", "abp-loadtest", "abp-proxy"):
            if not (self.bin / b).is_file():
                raise RuntimeError(f"{self.bin / b} is missing: build the release binaries first (make soak does)")
        restarts = plan_restarts(a.duration, a.restart_every)
        try:
            outages = plan_outages(a.duration, a.restart_every, a.outages, a.outage_s)
        except ValueError as e:
            raise RuntimeError(str(e)) from e
        # Planned windows (the real ones replace them as events happen) keep the sampler honest.
        self.planned_windows = [Window("warmup", -1.0, a.warmup_s)] + [
            Window("outage", s - WINDOW_BEFORE_S, e + a.settle_s) for s, e in outages
        ]
        self.log(f"{a.duration:.0f} s, {a.robots} mock robots + 1 abp-client, restarts at {[round(r) for r in restarts]}, "
                 f"outages ({a.outage_kind}) {[(round(s), round(e)) for s, e in outages]}, {a.latency_ms} +- {a.jitter_ms} ms each way")
        self.start_server()
        self.proxy = self.children.start(
            [str(self.bin / "abp-proxy"), "--listen", f"127.0.0.1:{self.proxy_port}", "--upstream", f"127.0.0.1:{self.grpc_port}",
             "--latency-ms", str(a.latency_ms), "--jitter-ms", str(a.jitter_ms), "--seed", "7"],
            self.out / "proxy.log", stdin=subprocess.PIPE,
        )
        if wait_for_line(self.out / "proxy.log", "listening on", 10, self.proxy) is None:
            raise RuntimeError("abp-proxy did not start (see proxy.log)")
        url = f"http://127.0.0.1:{self.proxy_port}"
        extras = block_extra(Path(a.model))
        env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn,abp_client::link::transport=error"))
        self.lt_t0 = self.now()
        self.loadtest = self.children.start(
            [str(self.bin / "abp-loadtest"), "--server", url, "--robots", str(a.robots), "--duration", str(max(1.0, a.duration - 2.0)),
             "--warmup", "1", "--startup-timeout", "30", "--report", str(self.out / "loadtest.json"),
             "--snapshots", str(self.out / "snapshots.jsonl"), "--snapshot-every", str(a.sample_every), *extras],
            self.out / "loadtest.log", env=env,
        )
        self.client_t0 = self.now()
        self.client = self.children.start(
            [str(self.bin / "abp-client"), "run", "--server", url, "--robot", "sim", "--duration", str(a.duration),
             "--startup-timeout", "30", "--status-interval", "0", "--report", str(self.out / "run.json"),
             "--record", str(self.out / "run.csv"), *extras],
            self.out / "client.log", env=env,
        )
        # One timeline: samples, restarts, outage edges, in time order.
        actions: list[tuple[float, str, object]] = [(k * a.sample_every, "sample", None)
                                                   for k in range(1, int(a.duration // a.sample_every) + 1)]
        actions += [(r, "restart", None) for r in restarts]
        for s, e in outages:
            actions += [(s, "outage_on", (s, e)), (e, "outage_off", (s, e))]
        actions.sort(key=lambda x: (x[0], x[1] != "outage_off"))
        outage_started = 0.0
        for at, what, _ in actions:
            delay = at - self.now()
            if delay > 0:
                time.sleep(delay)
            for name, p in (("abp-loadtest", self.loadtest), ("abp-client", self.client), ("abp-proxy", self.proxy)):
                if p.poll() is not None and at < a.duration - 5:
                    raise RuntimeError(f"{name} exited early with status {p.returncode} (see {self.out})")
            if what == "sample":
                self.sample()
                if len(self.samples) % max(1, int(60 // a.sample_every)) == 0:
                    r = self.samples[-1]
                    self.log(f"server rss {r.get('server_rss_kib', 0) / 1024:.1f} MiB  client rss {r.get('client_rss_kib', 0) / 1024:.1f} MiB  "
                             f"streams {r.get('streams')}  rtt p50/p99 {r.get('lt_window_rtt_p50_ms', math.nan):.1f}/"
                             f"{r.get('lt_window_rtt_p99_ms', math.nan):.1f} ms")
            elif what == "restart":
                self.restart_server()
            elif what == "outage_on":
                outage_started = self.now()
                self.proxy_cmd(f"outage {a.outage_kind}")
                self.log(f"outage ({a.outage_kind}) for {a.outage_s:.0f} s")
            elif what == "outage_off":
                self.proxy_cmd("outage off")
                t = self.now()
                self.log("outage over")
                self.events.append({"kind": "outage", "start_s": outage_started, "end_s": t, "outage": a.outage_kind})
                self.windows.append(Window("outage", outage_started - WINDOW_BEFORE_S, t + a.settle_s))
        self.log("run over: waiting for the clients to finish")
        deadline = time.monotonic() + CLIENT_EXIT_TIMEOUT_S
        codes = {}
        for name, p in (("loadtest", self.loadtest), ("client", self.client)):
            try:
                codes[name] = p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                codes[name] = None
                self.failures.append(f"abp-{name} did not finish within {CLIENT_EXIT_TIMEOUT_S:.0f} s of the run's end")
        self.t_end = self.now()
        self.proxy_cmd("stats")
        self.proxy_cmd("quit")
        if self.server is not None:
            self.server.send_signal(signal.SIGTERM)
            try:
                self.server.wait(timeout=SERVER_EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.failures.append("the last abp-server did not exit after SIGTERM")
        return self.analyse(codes, len(restarts))

    def analyse(self, codes: dict, restarts: int) -> int:
        a = self.a
        # The load tester stops a little before the run's end: its last seconds are a window too.
        windows = [Window("warmup", -1.0, a.warmup_s), Window("end", a.duration - 3.0, math.inf)] + self.windows
        fleet = a.robots + 1
        verdicts = []
        t = [s["t_s"] for s in self.samples]
        for proc in ("server", "client", "loadtest", "proxy"):
            lives = [s["server_life"] if proc == "server" else 0 for s in self.samples]
            starts = self.life_starts if proc == "server" else None
            for k, kind, scale in (("rss_kib", "rss_mib", 1 / 1024), ("fds", "fds", 1), ("threads", "threads", 1)):
                ys = [s.get(f"{proc}_{k}", math.nan) * scale for s in self.samples]
                limit = CLIENT_RSS_LIMIT_MIB_PER_MIN if (proc, kind) == ("client", "rss_mib") else LEAK_LIMITS_PER_MIN[kind]
                verdicts.append(leak_verdict(f"{proc} {kind.replace('_mib', ' MiB')}", t, ys, lives, limit,
                                             windows, starts, a.life_warmup_s, across_events=proc != "server"))
        lives = [s["server_life"] for s in self.samples]
        for k in ("streams", "connections"):
            ys = [s.get(k, math.nan) for s in self.samples]
            verdicts.append(leak_verdict(f"server {k}", t, ys, lives, LEAK_LIMITS_PER_MIN[k], windows, self.life_starts, a.life_warmup_s))
        for v in verdicts:
            if v.leaks:
                self.failures.append(f"leak: {v.line()}")
        over = streams_over_fleet(t, [s.get("streams", math.nan) for s in self.samples], windows, fleet)
        if over:
            self.failures.append(f"server streams over the fleet of {fleet}: {len(over)} samples outside the windows, max {max(over):.0f}")
        # Requests.
        lt = {}
        try:
            lt = json.loads((self.out / "loadtest.json").read_text())
        except (OSError, json.JSONDecodeError):
            self.failures.append("abp-loadtest wrote no report")
        snaps = read_jsonl(self.out / "snapshots.jsonl")
        acc = request_accounting(snaps, self.lt_t0, windows, fleet, int(lt.get("lost_requests", 0)))
        self.failures += acc.failures
        end_s = self.lt_t0 + (snaps[-1]["t_s"] if snaps else 0.0)
        unserved = [r["robot"] for r in lt.get("per_robot", []) if r.get("last_inference_s", 0.0) < (end_s - self.lt_t0) - a.settle_s]
        if unserved:
            self.failures.append(f"{len(unserved)} mock robots not served in the run's last {a.settle_s:.0f} s (robots {unserved[:8]}...)")
        # The real client.
        report = None
        try:
            report = json.loads((self.out / "run.json").read_text())
        except (OSError, json.JSONDecodeError):
            pass
        rows = []
        try:
            with open(self.out / "run.csv", newline="") as f:
                for r in csv.DictReader(f):
                    rows.append((float(r["time_s"]), r["starved"] == "1"))
        except (OSError, KeyError, ValueError):
            pass
        starved_out = starved_outside(rows, self.client_t0, windows)
        self.failures += client_checks(report, codes.get("client"), starved_out, restarts)
        # Outputs.
        keys = sorted({k for s in self.samples for k in s}, key=lambda k: (k != "t_s", k))
        with open(self.out / "samples.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            for s in self.samples:
                w.writerow(s)
        summary = {
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
            "duration_s": self.t_end,
            "events": self.events,
            "windows": [vars(w) for w in windows],
            "leaks": [vars(v) for v in verdicts],
            "requests": {k: v for k, v in vars(acc).items() if k != "failures"},
            "loadtest": {k: lt.get(k) for k in ("requests", "responses", "abandoned_requests", "lost_requests", "inferences",
                                                   "round_trip_ms", "errors_by_code", "stream_breaks", "response_timeouts",
                                                   "reconnects", "connect_failures", "starved_ticks", "robots_never_served")},
            "client": {k: (report or {}).get(k) for k in ("ticks", "missed_deadlines", "requests", "inferences", "round_trip_ms", "starved_ticks",
                                                          "reconnects", "stream_breaks", "response_timeouts", "boundary_jump",
                                                          "position_limit_violations", "velocity_limit_violations",
                                                          "acceleration_limit_violations", "dropped_records", "error")},
            "client_starved_outside_windows": starved_out,
            "clock": {"loadtest_started_s": self.lt_t0, "client_started_s": self.client_t0,
                      "server_started_s": self.life_starts, "restarts_planned": restarts},
            "client_exit_status": codes.get("client"),
            "loadtest_exit_status": codes.get("loadtest"),
            "figures": self.figures(),
            "failures": self.failures,
            "passed": not self.failures,
        }
        (self.out / "report.json").write_text(json.dumps(summary, indent=2, default=str))
        try:
            plot(self.samples, snaps, self.lt_t0, self.events, self.out / "soak.png", a)
        except Exception as e:  # noqa: BLE001 - a plot must never hide the verdict
            self.failures.append(f"plot failed: {e}")
        self.print_table(verdicts, acc, report, starved_out)
        for f in self.failures:
            print(f"soak: FAIL {f}")
        print(f"soak: {'PASSED' if not self.failures else 'FAILED'}; report in {self.out / 'report.json'}")
        return 0 if not self.failures else 1

    def reanalyse(self) -> int:
        """Recomputes the verdict from a finished run's outputs in `--out` (new limits, a fixed rule)."""
        old = json.loads((self.out / "report.json").read_text())
        # The run's facts come from its report; the analysis choices (warm-ups) from this command line.
        for k in ("duration", "robots", "restart_every", "outages", "outage_s", "outage_kind", "latency_ms", "jitter_ms",
                  "sample_every", "settle_s", "model"):
            setattr(self.a, k, old["settings"][k])
        clock = old["clock"]
        self.lt_t0, self.client_t0 = clock["loadtest_started_s"], clock["client_started_s"]
        self.life_starts = {int(k): v for k, v in clock["server_started_s"].items()}
        self.t_end, self.events, self.failures = old["duration_s"], old["events"], []
        self.windows = [Window(w["kind"], w["start_s"], w["end_s"]) for w in old["windows"] if w["kind"] in ("restart", "outage")]
        with open(self.out / "samples.csv", newline="") as f:
            self.samples = [{k: (float(v) if v not in ("", None) else math.nan) for k, v in r.items()} for r in csv.DictReader(f)]
        for r in self.samples:
            r["server_life"] = int(r["server_life"])
        codes = {"client": old.get("client_exit_status"), "loadtest": old.get("loadtest_exit_status")}
        return self.analyse(codes, clock["restarts_planned"])

    def figures(self) -> dict:
        out = {}
        for proc in ("server", "client", "loadtest", "proxy"):
            vals = [s.get(f"{proc}_rss_kib", math.nan) / 1024 for s in self.samples]
            vals = [v for v in vals if math.isfinite(v)]
            if vals:
                out[f"{proc}_rss_mib"] = {"first": vals[0], "last": vals[-1], "min": min(vals), "max": max(vals)}
        for k in ("lt_window_rtt_p50_ms", "lt_window_rtt_p99_ms"):
            vals = sorted(s[k] for s in self.samples if k in s and s.get("in_window") == 0 and s[k] > 0)
            if vals:
                out[k.removeprefix("lt_window_") + "_outside_windows"] = {"median": vals[len(vals) // 2], "max": vals[-1]}
        return out

    def print_table(self, verdicts, acc, report, starved_out) -> None:
        print("\n| series | first | last | slope /min | +- | first to last stretch /min | limit /min | verdict |\n"
              "|---|---:|---:|---:|---:|---:|---:|---|")
        for v in verdicts:
            proc, _, what = v.name.partition(" ")
            key = {"rss MiB": "rss_kib"}.get(what, what)
            column = key if key in ("streams", "connections") else f"{proc}_{key}"
            vals = [s.get(column, math.nan) for s in self.samples]
            vals = [x / 1024 if key == "rss_kib" else x for x in vals if math.isfinite(x)]
            first, last = (f"{vals[0]:.1f}", f"{vals[-1]:.1f}") if vals else ("-", "-")
            net = f"{v.net_per_min:+.3f}" if math.isfinite(v.net_per_min) else "-"
            print(f"| {v.name} | {first} | {last} | {v.slope_per_min:+.3f} | {v.se_per_min:.3f} | {net} | {v.limit_per_min:.3g} | "
                  f"{'LEAK' if v.leaks else 'ok'} |")
        print(f"\nmock robots: {acc.requests} requests, {acc.responses} answered, {acc.abandoned} abandoned (all in restarts/outages: "
              f"{acc.abandoned_outside == 0}), lost {acc.lost_at_end}, stuck {acc.stuck_samples}; outside the windows "
              f"{acc.requests_outside} sent / {acc.responses_outside} answered")
        if report:
            rt = report.get("round_trip_ms") or {}
            print(f"real client: {report.get('ticks')} ticks, {report.get('inferences')} chunks, starved {report.get('starved_ticks')} "
                  f"({starved_out} outside windows), reconnects {report.get('reconnects')}, rtt p50/p99 {rt.get('p50', math.nan):.1f}/"
                  f"{rt.get('p99', math.nan):.1f} ms, jump max {(report.get('boundary_jump') or {}).get('max', math.nan):.2e}, "
                  f"limit violations {sum(report.get(k, 0) for k in ('position_limit_violations', 'velocity_limit_violations', 'acceleration_limit_violations'))}")
        f = self.figures()
        if "rtt_p50_ms_outside_windows" in f:
            print(f"robots' round trip outside windows: p50 median {f['rtt_p50_ms_outside_windows']['median']:.1f} ms, "
                  f"p99 median {f['rtt_p99_ms_outside_windows']['median']:.1f} ms (max {f['rtt_p99_ms_outside_windows']['max']:.1f})")


def plot(samples: list[dict], snaps: list[dict], lt_t0: float, events: list[dict], path: Path, a) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    tm = [s["t_s"] / 60 for s in samples]
    ax = axes[0]
    for proc, style in (("server", "-"), ("client", "-"), ("loadtest", "--")):
        ax.plot(tm, [s.get(f"{proc}_rss_kib", math.nan) / 1024 for s in samples], style, label=f"{proc} RSS")
    ax.set_ylabel("RSS (MiB)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    st = [(lt_t0 + s["t_s"]) / 60 for s in snaps]
    ax.plot(st, [s.get("window_rtt_p50_ms") or math.nan for s in snaps], label="round trip p50 (mock robots, per window)")
    ax.plot(st, [s.get("window_rtt_p99_ms") or math.nan for s in snaps], label="round trip p99")
    ax.set_yscale("log")
    ax.set_ylabel("ms")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[2]
    ax.plot(tm, [s.get("streams", math.nan) for s in samples], label="server open streams")
    ax.plot(tm, [s.get("connections", math.nan) for s in samples], label="server connections")
    ax.plot(tm, [s.get("server_fds", math.nan) for s in samples], "--", label="server fds")
    ax.set_ylabel("count")
    ax.set_xlabel("minutes")
    ax.legend(loc="upper left", fontsize=8)
    for e in events:
        for ax in axes:
            if e["kind"] == "restart":
                ax.axvline(e["sigterm_s"] / 60, color="red", lw=0.8, ls=":")
            else:
                ax.axvspan(e["start_s"] / 60, e["end_s"] / 60, color="grey", alpha=0.3)
    axes[0].set_title(f"soak: {a.duration / 60:.0f} min, {a.robots} mock robots + 1 abp-client, {a.latency_ms}+-{a.jitter_ms} ms; "
                      f"restarts (red dotted), outages (grey)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=1800.0, help="run length, s (default 1800)")
    p.add_argument("--restart-every", type=float, default=300.0, help="SIGTERM and restart the server every S s (0: never)")
    p.add_argument("--robots", type=int, default=64, help="mock robots of abp-loadtest")
    p.add_argument("--outages", type=int, default=2, help="network outages, at about i/(n+1) of the run, between restarts")
    p.add_argument("--outage-s", type=float, default=20.0, help="length of each outage, s")
    p.add_argument("--outage-kind", choices=("freeze", "drop"), default="freeze", help="silent network or resets")
    p.add_argument("--latency-ms", type=int, default=20, help="added delay each way, ms")
    p.add_argument("--jitter-ms", type=int, default=5, help="uniform jitter each way, +- ms")
    p.add_argument("--sample-every", type=float, default=10.0, help="sampling period, s")
    p.add_argument("--warmup-s", type=float, default=120.0, help="excluded from the leak rule at the start, s")
    p.add_argument("--life-warmup-s", type=float, default=60.0, help="excluded after each server start, s")
    p.add_argument("--settle-s", type=float, default=10.0, help="an event's window lasts this long after it, s")
    p.add_argument("--model", type=Path, default=ROOT / "models/turntable", help="model package the server serves")
    p.add_argument("--bin-dir", type=Path, default=Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release",
                   help="where the release binaries are (default $CARGO_TARGET_DIR/release or target/release)")
    p.add_argument("--out", type=Path, default=ROOT / "out/soak")
    p.add_argument("--reanalyse", action="store_true",
                   help="run nothing: recompute the verdict, report and plot from the outputs of a finished run in --out")
    a = p.parse_args(argv)
    if a.duration <= 0 or a.robots < 1 or a.sample_every <= 0:
        p.error("--duration, --robots and --sample-every must be positive")
    soak = Soak(a)

    def on_term(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    try:
        return soak.reanalyse() if a.reanalyse else soak.run()
    except KeyboardInterrupt:
        print("soak: interrupted; stopping every child", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"soak: FAIL {e}", file=sys.stderr)
        return 1
    finally:
        soak.children.stop_all()


if __name__ == "__main__":
    sys.exit(main())
