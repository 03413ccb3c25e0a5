"""What the deployment files must agree with, read from the sources where they live.

The manifests name binaries, flags, ports, metric names and config keys of abp-server and abp-client;
these helpers read them from the Rust sources, the proto, the Makefile and Cargo.toml, so a rename there
fails the deploy checks instead of shipping a manifest that no longer starts.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# Flags the security work (issue 7, item 2) adds to abp-server and abp-client: agreed names that may not
# be in the sources yet. A manifest flag must be in the binary's clap arguments or in these sets.
SERVER_PENDING_FLAGS: set[str] = set()  # all of them are in server/src/config.rs now
# The TLS and token flags live in one struct that `abp-client run` and `abp-loadtest` both flatten in.
CLIENT_TRANSPORT_STRUCT = ("client/src/link/transport_flags.rs", "TransportArgs")
# The flags of the `abp-loadtest` binary.
LOADTEST_ARGS_STRUCT = ("loadtest/src/args.rs", "LoadtestArgs")


def read(rel: str) -> str:
    return (REPO / rel).read_text(encoding="utf-8")


def _struct_fields(source: str, struct: str) -> list[str]:
    m = re.search(r"pub struct " + struct + r"\s*\{(.*?)\n\}", source, re.S)
    if m is None:
        raise AssertionError(f"struct {struct} not found")
    return re.findall(r"^\s*pub (\w+):", m.group(1), re.M)


def clap_flags(source: str, struct: str) -> set[str]:
    """Long flags of a clap derive struct: `#[arg(long = "x")]` is `--x`, `#[arg(long)] pub max_batch` is
    `--max-batch`."""
    m = re.search(r"pub struct " + struct + r"\s*\{(.*?)\n\}", source, re.S)
    if m is None:
        raise AssertionError(f"struct {struct} not found")
    flags = set()
    for attrs, name in re.findall(r"((?:\s*#\[[^\n]*\]\s*)+)\s*pub (\w+):", m.group(1)):
        arg = re.search(r"#\[arg\(([^\n]*)\)\]", attrs)
        if arg is None or not re.search(r"\blong\b", arg.group(1)):
            continue
        renamed = re.search(r'\blong\s*=\s*"([\w-]+)"', arg.group(1))
        flags.add("--" + (renamed.group(1) if renamed else name.replace("_", "-")))
    return flags


def server_cli_flags() -> set[str]:
    """Long flags of abp-server's clap `Cli`."""
    return clap_flags(read("server/src/config.rs"), "Cli")


def server_flags() -> set[str]:
    """Flags a manifest may pass to abp-server: the current ones and the agreed pending ones."""
    return server_cli_flags() | SERVER_PENDING_FLAGS


def client_transport_flags() -> set[str]:
    """`--tls-ca`, `--tls-cert`, `--tls-key`, `--token-file`: the client's transport flags."""
    path, struct = CLIENT_TRANSPORT_STRUCT
    return clap_flags(read(path), struct)


def client_run_flags() -> set[str]:
    """Flags a manifest may pass to `abp-client run`."""
    return clap_flags(read("client/src/config.rs"), "RunArgs") | client_transport_flags()


def client_file_config_keys() -> set[str]:
    """Top-level keys of the client's TOML config (FileConfig has deny_unknown_fields)."""
    return set(_struct_fields(read("client/src/config.rs"), "FileConfig"))


def client_loadtest_flags() -> set[str]:
    """Flags of `abp-loadtest`: its clap struct plus the shared transport flags."""
    path, struct = LOADTEST_ARGS_STRUCT
    return clap_flags(read(path), struct) | client_transport_flags()


def server_file_config_keys() -> set[str]:
    """Keys the server's TOML config accepts (FileConfig has deny_unknown_fields)."""
    return set(_struct_fields(read("server/src/config.rs"), "FileConfig"))


def _const_str(source: str, name: str) -> str:
    m = re.search(r"pub const " + name + r': &str = "([^"]*)";', source)
    if m is None:
        raise AssertionError(f"const {name} not found")
    return m.group(1)


def server_default_ports() -> tuple[int, int]:
    """(gRPC, metrics) ports of the server's default listen addresses."""
    src = read("server/src/config.rs")
    grpc = _const_str(src, "DEFAULT_LISTEN").rsplit(":", 1)[1]
    metrics = _const_str(src, "DEFAULT_METRICS").rsplit(":", 1)[1]
    return int(grpc), int(metrics)


def policy_service_name() -> str:
    """Fully qualified gRPC service name, the health-check service the server marks SERVING."""
    proto = read("proto/abpolicy/v1/policy.proto")
    package = re.search(r"^package\s+([\w.]+);", proto, re.M)
    service = re.search(r"^service\s+(\w+)", proto, re.M)
    if package is None or service is None:
        raise AssertionError("package or service not found in policy.proto")
    return f"{package.group(1)}.{service.group(1)}"


def metric_names() -> set[str]:
    """Prometheus names the server registers: prefix + '_' + name (histograms add _bucket/_sum/_count)."""
    src = read("server/src/metrics.rs")
    prefix = re.search(r'Registry::with_prefix\("(\w+)"\)', src)
    if prefix is None:
        raise AssertionError("metrics registry prefix not found")
    names = re.findall(r'registry\.register\(\s*"(\w+)"', src)
    return {f"{prefix.group(1)}_{n}" for n in names}


def metrics_path() -> str:
    m = re.search(r'\.route\(\s*"(/[\w/]*)"', read("server/src/metrics.rs"))
    if m is None:
        raise AssertionError("metrics route not found")
    return m.group(1)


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
