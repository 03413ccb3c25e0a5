"""A live fleet on loopback for the monitoring checks: one real abp-server (the oracle model) and one real
`abp-client run` on the simulated arm against it, both with their metrics endpoints on free ports.

The checks scrape the two endpoints as Prometheus and promtool would (`scrape`), compare the process series
with what the kernel says about the same process (`/proc/PID`), and point a real Prometheus at them. Every
failure is one AssertionError line with what the process printed.
"""

from __future__ import annotations

import subprocess
import threading
import time
import urllib.request
from collections import deque
from pathlib import Path

import contract

# Stdout prefixes with which the binaries announce what they bound (server/src/main.rs, client/src/metrics).
SERVER_GRPC_PREFIX = "abp-server: grpc listening on "
CLIENT_METRICS_PREFIX = "abp-client: metrics listening on "
# Accept headers: Prometheus 2.42's own (scrape/scrape.go), and the classic format alone.
PROMETHEUS_ACCEPT = (
    "application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;q=0.75,"
    "text/plain;version=0.0.4;q=0.5,*/*;q=0.1"
)
TEXT_ACCEPT = "text/plain; version=0.0.4"
OPENMETRICS_CONTENT_TYPE = "application/openmetrics-text; version=1.0.0; charset=utf-8"
TEXT_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
# How long a binary may take to announce its addresses, s.
START_TIMEOUT_S = 60
# The oracle model's `goal` extra: a reachable pose of the simulated arm (as tests/tests/client_common).
GOAL = "0.4,0.8,-0.6,0.3,0.2,-0.3,0.0"
# The client runs longer than any check needs; it is stopped at the end.
CLIENT_DURATION_S = 600
# Output lines kept per process for failure messages.
LINES_KEPT = 200


class Process:
    """A child process whose stdout is read by a thread; `wait_line` returns the rest of a line with a prefix."""

    def __init__(self, args: list[str | Path]) -> None:
        self.args = [str(a) for a in args]
        self.started_at = time.time()
        self.proc = subprocess.Popen(
            self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, errors="replace"
        )
        self.lines: deque[str] = deque(maxlen=LINES_KEPT)
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_line(self, prefix: str) -> str:
        deadline = time.monotonic() + START_TIMEOUT_S
        with self._cond:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line.removeprefix(prefix).strip()
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    output = "\n".join(self.lines)
                    raise AssertionError(f"{self.args[0]} printed no `{prefix}` line:\n{output}")
                self._cond.wait(min(left, 0.5))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=20)


class Fleet:
    """A server and a client on loopback; `close` stops both."""

    def __init__(self) -> None:
        self.server = Process(
            [
                contract.binary("abp-server"),
                "--model",
                contract.REPO / "models" / "oracle",
                "--plaintext",
                "--listen",
                "127.0.0.1:0",
                "--metrics",
                "127.0.0.1:0",
            ]
        )
        self.client: Process | None = None
        try:
            grpc = self.server.wait_line(SERVER_GRPC_PREFIX)
            self.server_metrics = self.server.wait_line(contract.METRICS_ADDR_PREFIX)
            self.client = Process(
                [
                    contract.binary("abp-client"),
                    "run",
                    "--server",
                    f"http://{grpc}",
                    "--robot",
                    "sim",
                    "--goal",
                    GOAL,
                    "--duration",
                    str(CLIENT_DURATION_S),
                    "--status-interval",
                    "0",
                    "--metrics",
                    "127.0.0.1:0",
                ]
            )
            self.client_metrics = self.client.wait_line(CLIENT_METRICS_PREFIX)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.client is not None:
            self.client.stop()
        self.server.stop()


def scrape(addr: str, accept: str | None) -> tuple[str, str]:
    """(Content-Type, body) of `GET http://ADDR/metrics`, with `Accept: accept` unless None."""
    headers = {} if accept is None else {"Accept": accept}
    request = urllib.request.Request(f"http://{addr}{contract.METRICS_PATH}", headers=headers)
    with urllib.request.urlopen(request, timeout=10) as r:
        if r.status != 200:
            raise AssertionError(f"GET {addr}{contract.METRICS_PATH}: HTTP {r.status}")
        return r.headers.get("Content-Type", ""), r.read().decode()


def samples(text: str) -> dict[str, float]:
    """The sample lines of a metrics text: `name{labels}` -> value."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            out[key] = float(value)
    return out


def family_names(openmetrics: str) -> set[str]:
    """Family names (`# TYPE` lines) of an OpenMetrics text."""
    return {line.split()[2] for line in openmetrics.splitlines() if line.startswith("# TYPE ")}
