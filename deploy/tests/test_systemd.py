"""The edge client's systemd unit, its environment file, its config and the CAN network file."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import tomllib
from pathlib import Path
from urllib.parse import urlparse

import pytest

import contract

SYSTEMD = contract.REPO / "deploy" / "systemd"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd's INI dialect: sections, `Key=value`, repeated keys accumulate (configparser rejects them)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path.name}:{n}: key outside a section"
        assert "=" in line, f"{path.name}:{n}: not Key=value: {line}"
        key, _, value = line.partition("=")
        assert re.fullmatch(r"[A-Za-z][A-Za-z0-9]*", key.strip()), f"{path.name}:{n}: bad key {key!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def parse_env(path: Path) -> dict[str, str]:
    out = {}
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"{path.name}:{n}: {line}"
        out[key] = value
    return out


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(SYSTEMD / "abp-client.service")


@pytest.fixture(scope="module")
def env() -> dict[str, str]:
    return parse_env(SYSTEMD / "abp-client.env")


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section][key]
    assert len(values) == 1, f"{key} set {len(values)} times"
    return values[0]


def test_sections_and_start_order(unit: dict[str, dict[str, list[str]]]) -> None:
    assert set(unit) == {"Unit", "Service", "Install"}
    assert one(unit, "Unit", "Description")
    assert "network-online.target" in unit["Unit"]["Wants"]
    after = " ".join(unit["Unit"]["After"]).split()
    assert {"network-online.target", "sys-subsystem-net-devices-can0.device"} <= set(after)
    assert one(unit, "Unit", "BindsTo") == "sys-subsystem-net-devices-can0.device"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_exec_start_runs_the_client_on_its_config_file_and_environment(unit: dict[str, dict[str, list[str]]]) -> None:
    assert one(unit, "Service", "EnvironmentFile") == "/etc/abp/abp-client.env"
    exec_start = one(unit, "Service", "ExecStart")
    cmd = shlex.split(exec_start)
    # Settings come from the file and the ABP_CLIENT_* variables: no flags or variables spliced in.
    assert cmd == ["/usr/local/bin/abp-client", "run", "--config", "/etc/abp/client.toml"]
    assert set(w for w in cmd if w.startswith("--")) <= contract.client_run_flags()
    assert "$" not in exec_start


def test_restart_policy(unit: dict[str, dict[str, list[str]]]) -> None:
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "RestartSec") == "2s"
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 1
    assert one(unit, "Service", "Type") == "exec"
    assert one(unit, "Service", "User") == "abp" != "root"


def test_real_time_settings_are_consistent_with_the_client_config(unit: dict[str, dict[str, list[str]]]) -> None:
    svc = "Service"
    assert one(unit, svc, "CPUSchedulingPolicy") == "fifo"
    process_prio = int(one(unit, svc, "CPUSchedulingPriority"))
    rtprio = int(one(unit, svc, "LimitRTPRIO"))
    config = tomllib.loads((SYSTEMD / "client.toml").read_text())
    thread_prio = config["realtime_priority"]
    # The control thread outranks the rest of the process and stays within the limit.
    assert 1 <= process_prio < thread_prio <= rtprio <= 99
    assert one(unit, svc, "LimitMEMLOCK") == "infinity"
    cpus = [int(c) for c in one(unit, svc, "CPUAffinity").split()]
    assert cpus == [2, 3]
    assert one(unit, svc, "RestrictRealtime") == "no"  # "yes" forbids SCHED_FIFO
    assert int(one(unit, svc, "OOMScoreAdjust")) < 0


def test_hardening_keeps_can_and_scheduling_working(unit: dict[str, dict[str, list[str]]]) -> None:
    svc = unit["Service"]
    families = " ".join(svc["RestrictAddressFamilies"]).split()
    assert {"AF_CAN", "AF_INET", "AF_INET6", "AF_UNIX"} <= set(families)
    assert "PrivateNetwork" not in svc  # CAN interfaces live in the host's network namespace
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "ProtectKernelModules": "yes",
        "ProtectKernelTunables": "yes",
        "ProtectControlGroups": "yes",
        "LockPersonality": "yes",
        "MemoryDenyWriteExecute": "yes",
        "SystemCallArchitectures": "native",
        "StateDirectory": "abp",
    }.items():
        assert svc[key] == [value], key
    assert svc["CapabilityBoundingSet"] == [""]
    # The filter allows @system-service (with @resources: sched_setscheduler, setrlimit) and denies
    # nothing that the real-time setup or CAN sockets use.
    filters = svc["SystemCallFilter"]
    assert filters[0] == "@system-service"
    denied = {s for f in filters[1:] for s in f.lstrip("~").split()}
    assert all(f.startswith("~") for f in filters[1:])
    assert not denied & {"@resources", "@memlock", "@network-io", "sched_setscheduler", "setrlimit", "socket"}
    # The state directory is writable under ProtectSystem=strict, and it is where the client writes.
    config = tomllib.loads((SYSTEMD / "client.toml").read_text())
    assert one(unit, "Service", "WorkingDirectory") == "/var/lib/abp"
    for key in ("record", "report"):
        assert config[key].startswith("/var/lib/abp/")


def test_client_config_uses_only_keys_the_client_accepts() -> None:
    config = tomllib.loads((SYSTEMD / "client.toml").read_text())
    keys = contract.client_file_config_keys()
    assert {"server", "realtime_priority", "rate_hz"} <= keys  # the parser sees the real struct
    assert set(config) <= keys, set(config) - keys
    assert config["mode"] == "async" and config["merge"] == {"mode": "ccr"} and config["rate_hz"] == 30.0


def test_env_file_values(env: dict[str, str]) -> None:
    for url in env["ABP_CLIENT_SERVER"].split(","):
        u = urlparse(url)
        assert u.scheme == "https" and u.hostname and u.port, url
    assert env["ABP_CLIENT_ROBOT"] in {"piper", "sim"}
    assert env["ABP_CLIENT_CAN"] == "can0"
    files = ["ABP_CLIENT_TLS_CA", "ABP_CLIENT_TLS_CERT", "ABP_CLIENT_TLS_KEY", "ABP_CLIENT_TOKEN_FILE"]
    assert all(env[name].startswith("/etc/abp/") for name in files), {n: env.get(n) for n in files}
    assert env["RUST_LOG"]
    # Only the client's variables and its log filter; no flag strings to splice into ExecStart.
    assert set(env) == {"ABP_CLIENT_SERVER", "ABP_CLIENT_ROBOT", "ABP_CLIENT_CAN", *files, "RUST_LOG"}


def test_every_client_variable_of_the_env_file_is_a_key_the_client_accepts(env: dict[str, str]) -> None:
    keys = contract.client_file_config_keys()  # from the built binary's --print-config
    assert {"server", "robot", "can", "tls_ca", "tls_cert", "tls_key", "token_file"} <= keys
    prefix = "ABP_CLIENT_"
    named = {name[len(prefix) :].lower() for name in env if name.startswith(prefix)}
    assert named <= keys, named - keys


def test_the_client_starts_with_the_shipped_config_and_environment(env: dict[str, str], tmp_path: Path) -> None:
    """`abp-client run --print-config` under the unit's environment and file: exit 0 means the settings pass
    the start-up checks (the TLS files and the arm are not opened), and the variables win over the file."""
    proc = subprocess.run(
        [str(contract.binary("abp-client")), "run", "--config", str(SYSTEMD / "client.toml"), "--print-config"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", **env},
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    effective = tomllib.loads(proc.stdout)
    file = tomllib.loads((SYSTEMD / "client.toml").read_text())
    prefix = "ABP_CLIENT_"
    for name, value in env.items():
        if name.startswith(prefix):
            assert effective[name[len(prefix) :].lower()] == value, name
    for key in ("rate_hz", "mode", "realtime_priority", "record", "report", "merge"):
        assert effective[key] == file[key], key


def test_can_network_matches_the_unit_and_the_piper_bitrate(env: dict[str, str]) -> None:
    net = parse_unit(SYSTEMD / "80-can0.network")
    assert net["Match"]["Name"] == [env["ABP_CLIENT_CAN"]]
    assert net["CAN"]["BitRate"] == ["1M"]
    # The Piper driver's own hint names the same bitrate.
    assert "bitrate 1000000" in contract.read("piper/src/bus.rs")
    assert net["CAN"]["RestartSec"] == ["100ms"]


def analyzable_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart's binary swapped for a stub (verify insists the executable exists)."""
    stub = tmp_path / "abp-client"
    stub.write_text("#!/bin/sh\n")
    stub.chmod(0o755)
    unit = tmp_path / "abp-client.service"
    unit.write_text((SYSTEMD / "abp-client.service").read_text().replace("/usr/local/bin/abp-client", str(stub)))
    return unit


def systemd_analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.fail("systemd-analyze is missing: `make deploy-check` installs Debian's systemd")
    return exe


def test_systemd_analyze_verify_accepts_every_line(tmp_path: Path) -> None:
    unit = analyzable_copy(tmp_path)
    proc = subprocess.run(
        [systemd_analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60
    )
    # verify exits 0 on unknown keys and bad values (it only warns), so any output is a failure.
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc.stderr
    # And it does report a misspelt key, so an empty output means something.
    unit.write_text(unit.read_text().replace("RestrictRealtime=no", "RestrictRealtme=no"))
    bad = subprocess.run(
        [systemd_analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60
    )
    assert "Unknown key 'RestrictRealtme'" in bad.stderr


def test_systemd_security_exposure_is_low(tmp_path: Path) -> None:
    unit = analyzable_copy(tmp_path)
    proc = subprocess.run(
        [systemd_analyze(), "security", "--offline=yes", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for abp-client\.service: (\d+\.\d+)", proc.stdout + proc.stderr)
    assert m, proc.stdout[-2000:]
    # 10 is unconfined; what is left is inherent: host network (CAN), SCHED_FIFO, @resources for it.
    assert float(m.group(1)) <= 2.0, proc.stdout
