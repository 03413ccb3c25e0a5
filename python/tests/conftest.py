"""Shared fixtures: a real `abp-server` process on loopback, for tests of the Python package.

- `AbpServer` runs the binary with a model package on `127.0.0.1:0` (gRPC and metrics), reads the
  addresses it bound from its stdout (`abp-server: grpc listening on ADDR`, as the Rust harness in
  `tests/src/lib.rs` does), waits until `grpc.health.v1` reports SERVING, and stops it with SIGTERM
  (SIGKILL after a grace period).
- `abp_server_factory` (module scope) starts servers with any extra flags and stops them all at the
  end of the module; `oracle_server` / `oracle_url` are one plaintext server with `models/oracle`.

The binary is `$ABP_TEST_SERVER_BIN`, else `<repo>/target/debug/abp-server`. A missing binary fails the
tests (never skips them): build it with `cargo build --bins`. The server loads ONNX Runtime from
`$ORT_DYLIB_PATH` (else the repository's `.cache`), passed through from the environment.
"""

from __future__ import annotations

import collections
import os
import queue
import signal
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import pytest

#: Repository root (this file is python/tests/conftest.py).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: The exact-answer test model.
ORACLE_MODEL_DIR = REPO_ROOT / "models" / "oracle"
#: Prefix of the environment variables abp-server takes as configuration.
SERVER_ENV_PREFIX = "ABP_SERVER_"
#: Stdout line prefixes with which the server announces the addresses it bound.
GRPC_ADDR_PREFIX = "abp-server: grpc listening on "
METRICS_ADDR_PREFIX = "abp-server: metrics listening on "
#: How long the server may take from spawn to printing its addresses, and then to SERVING.
STARTUP_TIMEOUT_S = 30.0
HEALTH_TIMEOUT_S = 30.0
#: Pause between health probes.
HEALTH_POLL_S = 0.05
#: How long a stop waits after SIGTERM before SIGKILL.
EXIT_TIMEOUT_S = 20.0
#: Server output lines kept for failure messages (bounded: a chatty server cannot grow the test).
OUTPUT_LINES_KEPT = 2000
#: `grpc.health.v1.HealthCheckResponse{status: SERVING}` on the wire (field 1, varint 1); probing
#: with raw bytes avoids a dependency on grpcio-health-checking.
_HEALTH_SERVING = b"\x08\x01"


def server_binary() -> Path:
    """The `abp-server` binary to test; fails the test (not skips) when it is not built."""
    bin_path = Path(os.environ.get("ABP_TEST_SERVER_BIN", REPO_ROOT / "target" / "debug" / "abp-server"))
    if not bin_path.is_file():
        pytest.fail(
            f"abp-server binary not found at {bin_path}: run `cargo build --bins` first "
            "(or point ABP_TEST_SERVER_BIN at a built one)",
            pytrace=False,
        )
    return bin_path


class AbpServer:
    """A running `abp-server` process on loopback ports the OS picked; `stop()` ends it."""

    def __init__(
        self,
        model_dir: Path,
        extra_args: list[str],
        credentials: grpc.ChannelCredentials | None = None,
    ) -> None:
        """Starts the server and waits until it is SERVING; raises RuntimeError with its output
        when it exits or stalls first. `extra_args` follow `--model/--listen/--metrics`; add
        `--plaintext` yourself unless you pass TLS flags. A TLS server needs `credentials` that
        it accepts, for the health probe."""
        self.scheme = "http" if credentials is None else "https"
        self._credentials = credentials
        self._lines: collections.deque[str] = collections.deque(maxlen=OUTPUT_LINES_KEPT)
        self._events: queue.Queue[str | None] = queue.Queue()
        # The server reads every ABP_SERVER_* variable as configuration and refuses unknown ones:
        # the test names the server's settings as flags, so none of the caller's reach it.
        env = {k: v for k, v in os.environ.items() if not k.startswith(SERVER_ENV_PREFIX)}
        env.setdefault("RUST_LOG", "warn")
        cmd = [
            str(server_binary()),
            "--model",
            str(model_dir),
            "--listen",
            "127.0.0.1:0",
            "--metrics",
            "127.0.0.1:0",
            *extra_args,
        ]
        self._proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        self._reader = threading.Thread(target=self._read_output, daemon=True)
        self._reader.start()
        try:
            self.grpc_addr, self.metrics_addr = self._read_addresses()
            self._wait_serving()
        except BaseException:
            self.stop()
            raise

    def _read_output(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            line = line.rstrip("\n")
            self._lines.append(line)
            if line.startswith((GRPC_ADDR_PREFIX, METRICS_ADDR_PREFIX)):
                self._events.put(line)
        self._events.put(None)

    def _not_ready(self, reason: str) -> RuntimeError:
        return RuntimeError(
            f"abp-server did not become ready: {reason}\n--- server output ---\n{self.output()}"
        )

    def _read_addresses(self) -> tuple[str, str]:
        grpc_addr = metrics_addr = None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while grpc_addr is None or metrics_addr is None:
            try:
                line = self._events.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                raise self._not_ready("no bound addresses printed in time") from None
            if line is None:
                raise self._not_ready(f"process exited ({self._proc.wait()})")
            if line.startswith(GRPC_ADDR_PREFIX):
                grpc_addr = line.removeprefix(GRPC_ADDR_PREFIX).strip()
            else:
                metrics_addr = line.removeprefix(METRICS_ADDR_PREFIX).strip()
        return grpc_addr, metrics_addr

    def _wait_serving(self) -> None:
        """Probes `grpc.health.v1.Health/Check` (exempt from auth) until SERVING."""
        deadline = time.monotonic() + HEALTH_TIMEOUT_S
        if self._credentials is None:
            channel = grpc.insecure_channel(self.grpc_addr)
        else:
            channel = grpc.secure_channel(self.grpc_addr, self._credentials)
        with channel:
            check = channel.unary_unary(
                "/grpc.health.v1.Health/Check",
                request_serializer=lambda _: b"",
                response_deserializer=lambda b: b,
            )
            while True:
                try:
                    if check(None, timeout=1.0) == _HEALTH_SERVING:
                        return
                except grpc.RpcError:
                    pass
                if self._proc.poll() is not None:
                    raise self._not_ready(f"process exited ({self._proc.returncode})")
                if time.monotonic() >= deadline:
                    raise self._not_ready("health never reported SERVING")
                time.sleep(HEALTH_POLL_S)

    @property
    def url(self) -> str:
        """`http://127.0.0.1:PORT` (`https://` for a TLS server)."""
        return f"{self.scheme}://{self.grpc_addr}"

    @property
    def port(self) -> int:
        """The gRPC port the server bound."""
        return int(self.grpc_addr.rsplit(":", 1)[1])

    def output(self) -> str:
        """What the server printed so far (the last OUTPUT_LINES_KEPT lines)."""
        return "\n".join(self._lines)

    def metrics_text(self) -> str:
        """The Prometheus text at `/metrics`."""
        with urllib.request.urlopen(f"http://{self.metrics_addr}/metrics", timeout=5) as resp:
            return resp.read().decode()

    def metric_sum(self, name: str) -> float:
        """The sum of every series of metric `name` (all label sets)."""
        total = 0.0
        for line in self.metrics_text().splitlines():
            if line.startswith(name) and line[len(name) : len(name) + 1] in ("{", " "):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after EXIT_TIMEOUT_S; idempotent."""
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGTERM)
            try:
                self._proc.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._reader.join(timeout=5)


#: Starts an `AbpServer`: `start(*extra_args, model_dir=ORACLE_MODEL_DIR, credentials=None)`.
ServerFactory = Callable[..., AbpServer]


@pytest.fixture(scope="module")
def abp_server_factory() -> Iterator[ServerFactory]:
    """Starts servers for a test module (any flags) and stops them all when the module is done."""
    started: list[AbpServer] = []

    def start(
        *extra_args: str,
        model_dir: Path = ORACLE_MODEL_DIR,
        credentials: grpc.ChannelCredentials | None = None,
    ) -> AbpServer:
        server = AbpServer(model_dir, list(extra_args), credentials)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="module")
def oracle_server(abp_server_factory: ServerFactory) -> AbpServer:
    """A plaintext `abp-server` serving `models/oracle` on loopback, for the whole module."""
    return abp_server_factory("--plaintext")


@pytest.fixture(scope="module")
def oracle_url(oracle_server: AbpServer) -> str:
    """`http://127.0.0.1:PORT` of `oracle_server`."""
    return oracle_server.url
