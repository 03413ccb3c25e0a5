"""What the deployment files must agree with, read from where it is true.

The manifests name binaries, flags, ports, metric names and config keys of abp-server, abp-client and
abp-loadtest. Flags come from each built binary's `--help`, config keys and default ports from its
`--print-config`, metric names from the `/metrics` page of a running server; the proto, the Makefile and
Cargo.toml are read as files. A rename anywhere fails the deploy checks instead of shipping a manifest
that no longer starts. The binaries are the debug builds in target/debug (`make deploy-check` builds them;
`ABP_BIN_DIR` points elsewhere).
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import threading
import tomllib
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BIN_DIR = Path(os.environ.get("ABP_BIN_DIR", REPO / "target" / "debug"))
# The path the server serves Prometheus text on; a running server is scraped there.
METRICS_PATH = "/metrics"
# Accept header that asks the metrics endpoint for OpenMetrics (without one it answers the classic text).
OPENMETRICS_ACCEPT = "application/openmetrics-text; version=1.0.0"
# Stdout line with which abp-server announces the metrics address it bound (tests/src/lib.rs reads it too).
METRICS_ADDR_PREFIX = "abp-server: metrics listening on "
# How long a binary may take to print its help or config, and the server to come up, in seconds.
COMMAND_TIMEOUT_S = 60

def read(rel: str) -> str:
    return (REPO / rel).read_text(encoding="utf-8")


def binary(name: str) -> Path:
    """A built binary; a missing one fails with the command that builds it."""
    path = BIN_DIR / name
    if not path.is_file():
        raise AssertionError(f"{path} is missing: build it with `cargo build --workspace --bins`")
    return path


def _run(*args: str | Path) -> str:
    """Stdout of a command that must succeed."""
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)
    if r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} exited {r.returncode}: {r.stderr.strip()}")
    return r.stdout


@functools.cache
def help_flags(name: str, *subcommand: str) -> frozenset[str]:
    """Long flags a binary's `--help` lists (`-h, --help` and `      --max-batch <N>` lines)."""
    text = _run(binary(name), *subcommand, "--help")
    flags = frozenset(re.findall(r"^\s+(?:-\w,\s+)?(--[a-z0-9][a-z0-9-]*)", text, re.M))
    if "--help" not in flags:
        raise AssertionError(f"{name} {' '.join(subcommand)} --help lists no flags:\n{text}")
    return flags


# `--print-config` names each key without a value (its default is derived at start-up) on such a line.
UNSET_LINE = re.compile(r"^# unset: (\w+)$", re.M)


@functools.cache
def server_print_config() -> str:
    """abp-server's effective configuration with its defaults (`--print-config`), as printed."""
    return _run(binary("abp-server"), "--print-config", "--plaintext", "--model", REPO / "models" / "oracle")


def server_settings() -> dict:
    """abp-server's effective configuration with its defaults."""
    return tomllib.loads(server_print_config())


@functools.cache
def client_print_config() -> str:
    """`abp-client run`'s effective configuration with its defaults (`--print-config`), as printed."""
    return _run(binary("abp-client"), "run", "--print-config", "--server", "http://127.0.0.1:1")


def server_cli_flags() -> set[str]:
    """Long flags of abp-server."""
    return set(help_flags("abp-server"))


def server_flags() -> set[str]:
    """Flags a manifest may pass to abp-server."""
    return server_cli_flags()


def client_transport_flags() -> set[str]:
    """`--tls-ca`, `--tls-cert`, `--tls-key`, `--token-file`: the client's transport flags."""
    return {f for f in help_flags("abp-client", "run") if f.startswith(("--tls-", "--token"))}


def client_run_flags() -> set[str]:
    """Flags a manifest may pass to `abp-client run`."""
    return set(help_flags("abp-client", "run"))


def client_file_config_keys() -> set[str]:
    """Top-level keys of the client's TOML config: those with a value and those printed as unset."""
    text = client_print_config()
    return set(tomllib.loads(text)) | set(UNSET_LINE.findall(text))


def client_loadtest_flags() -> set[str]:
    """Flags of `abp-loadtest`."""
    return set(help_flags("abp-loadtest"))


def server_file_config_keys() -> set[str]:
    """Keys the server's TOML config accepts: those with a value and those printed as unset."""
    text = server_print_config()
    return set(tomllib.loads(text)) | set(UNSET_LINE.findall(text))


def _const_str(source: str, name: str) -> str:
    m = re.search(r"pub const " + name + r': &str = "([^"]*)";', source)
    if m is None:
        raise AssertionError(f"const {name} not found")
    return m.group(1)


def server_default_ports() -> tuple[int, int]:
    """(gRPC, metrics) ports of the server's default listen addresses."""
    settings = server_settings()
    return int(settings["listen"].rsplit(":", 1)[1]), int(settings["metrics"].rsplit(":", 1)[1])


def policy_service_name() -> str:
    """Fully qualified gRPC service name, the health-check service the server marks SERVING."""
    proto = read("proto/abpolicy/v1/policy.proto")
    package = re.search(r"^package\s+([\w.]+);", proto, re.M)
    service = re.search(r"^service\s+(\w+)", proto, re.M)
    if package is None or service is None:
        raise AssertionError("package or service not found in policy.proto")
    return f"{package.group(1)}.{service.group(1)}"


@functools.cache
def scraped_metrics() -> str:
    """The OpenMetrics text of a running abp-server (the oracle model on free loopback ports): asked for
    as Prometheus asks, so that `# TYPE` names each family without its `_total`."""
    cmd = [binary("abp-server"), "--model", REPO / "models" / "oracle", "--plaintext"]
    cmd += ["--listen", "127.0.0.1:0", "--metrics", "127.0.0.1:0"]
    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    found: list[str] = []
    lines: list[str] = []

    def watch() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith(METRICS_ADDR_PREFIX):
                found.append(line.removeprefix(METRICS_ADDR_PREFIX).strip())
                return

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    try:
        reader.join(COMMAND_TIMEOUT_S)
        if not found:
            proc.kill()
            _, err = proc.communicate(timeout=COMMAND_TIMEOUT_S)
            raise AssertionError(f"abp-server announced no metrics address:\n{''.join(lines)}{err}")
        request = urllib.request.Request(f"http://{found[0]}{METRICS_PATH}", headers={"Accept": OPENMETRICS_ACCEPT})
        with urllib.request.urlopen(request, timeout=COMMAND_TIMEOUT_S) as r:
            if r.status != 200:
                raise AssertionError(f"GET {METRICS_PATH}: HTTP {r.status}")
            return r.read().decode()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=COMMAND_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()


def metric_names() -> set[str]:
    """Metric families a running server exposes (`# TYPE` lines; histograms add _bucket/_sum/_count
    and counters _total to their samples)."""
    names = set(re.findall(r"^# TYPE (abp_\w+) ", scraped_metrics(), re.M))
    if len(names) < 8:
        raise AssertionError(f"only {sorted(names)} on {METRICS_PATH}")
    return names


def metrics_path() -> str:
    """The path the running server answered Prometheus text on."""
    scraped_metrics()
    return METRICS_PATH


def makefile_ort_version() -> str:
    m = re.search(r"^ORT_VERSION\s*:=\s*(\S+)", read("Makefile"), re.M)
    if m is None:
        raise AssertionError("ORT_VERSION not in Makefile")
    return m.group(1)


def runtime_ort_version() -> str:
    return _const_str(read("server/src/runtime.rs"), "ORT_VERSION")


def workspace() -> dict:
    return tomllib.loads(read("Cargo.toml"))


def package_name(member: str) -> str:
    return tomllib.loads(read(f"{member}/Cargo.toml"))["package"]["name"]


def has_default_bin(member: str) -> bool:
    """Whether the crate has a binary named after the package (src/main.rs or a [[bin]] of that name)."""
    manifest = tomllib.loads(read(f"{member}/Cargo.toml"))
    name = manifest["package"]["name"]
    if (REPO / member / "src" / "main.rs").is_file():
        return True
    return any(b.get("name") == name for b in manifest.get("bin", []))


def flags_in(args: list[str]) -> set[str]:
    """The long flags in an argument list (`--a=1`, `--b 2`, `--c`)."""
    return {a.split("=", 1)[0] for a in args if a.startswith("--")}
