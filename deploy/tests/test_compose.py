"""Structure of deploy/compose.yaml: a CPU server and mock robots that can actually reach it."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import pytest

import chart
import contract
import dockerfile

COMPOSE = contract.REPO / "deploy" / "compose.yaml"


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return chart.load_yaml(COMPOSE)


def flag_values(args: list[str]) -> dict[str, str]:
    out = {}
    for a in args:
        assert a.startswith("--"), a
        k, _, v = a.partition("=")
        out[k] = v
    return out


def resolve_default(value: str) -> str:
    """`${VAR:-default}` as compose resolves it with VAR unset."""
    if value.startswith("${") and ":-" in value:
        return value[value.index(":-") + 2 : -1]
    return value


def test_services_and_profiles(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"server", "server-2", "loadtest", "robot"}
    assert "profiles" not in services["server"] and "profiles" not in services["loadtest"]
    assert services["server-2"]["profiles"] == ["replicas"]
    assert services["robot"]["profiles"] == ["sim"]
    assert compose["volumes"] == {"reports": {}}


@pytest.mark.parametrize(
    ("service", "dockerfile_name"), [("server", "server"), ("loadtest", "loadtest"), ("robot", "client")]
)
def test_images_build_from_the_repository_with_the_deploy_dockerfiles(
    compose: dict[str, Any], service: str, dockerfile_name: str
) -> None:
    build = compose["services"][service]["build"]
    context = (COMPOSE.parent / build["context"]).resolve()
    assert context == contract.REPO
    path = context / build["dockerfile"]
    assert path == contract.REPO / "deploy" / "docker" / f"{dockerfile_name}.Dockerfile"
    df = dockerfile.parse(path)
    if "target" in build:
        assert build["target"] in [s.name for s in df.stages]


def test_server_runs_on_the_cpu_with_known_flags(compose: dict[str, Any]) -> None:
    server = compose["services"]["server"]
    assert server["build"]["target"] == "cpu"
    args = server["command"]
    assert contract.flags_in(args) <= contract.server_flags()
    v = flag_values(args)
    assert v["--device"] == "cpu" and v["--model"] == "/models/oracle" and "--plaintext" in v
    grpc, metrics = contract.server_default_ports()
    assert v["--listen"] == f"0.0.0.0:{grpc}" and v["--metrics"] == f"0.0.0.0:{metrics}"
    assert server["ports"] == [f"{grpc}:{grpc}", f"{metrics}:{metrics}"]
    health = server["healthcheck"]["test"]
    assert health[:2] == ["CMD", "grpc_health_probe"]
    assert f"-addr=127.0.0.1:{grpc}" in health
    assert f"-service={contract.policy_service_name()}" in health
    # Same unprivileged user as the image, read-only root with a writable /tmp.
    assert server["user"] == "10001:10001" and server["read_only"] is True and server["tmpfs"] == ["/tmp"]
    assert server["cap_drop"] == ["ALL"]
    # Longer than the server's default drain (30 s), so SIGTERM's drain is not cut short.
    assert server["stop_grace_period"] == "40s"
    # The second replica is the same server on other host ports.
    second = compose["services"]["server-2"]
    assert second["command"] == args
    assert second["ports"] == [f"50052:{grpc}", f"9465:{metrics}"]


def test_mock_robots_wait_for_a_healthy_server_and_dial_it(compose: dict[str, Any]) -> None:
    services = compose["services"]
    lt = services["loadtest"]
    assert lt["depends_on"]["server"] == {"condition": "service_healthy"}
    assert lt["depends_on"]["server-2"] == {"condition": "service_healthy", "required": False}
    args = lt["command"]
    # The abp-loadtest image's entrypoint is the load tester: the command is its flags alone.
    assert all(a.startswith("--") for a in args), args
    assert contract.flags_in(args) <= contract.client_loadtest_flags()
    v = flag_values(args)
    assert int(resolve_default(v["--robots"])) >= 1
    assert float(resolve_default(v["--duration"])) > 0 and v["--rate"] == "30"
    grpc, _ = contract.server_default_ports()
    for url in resolve_default(v["--server"]).split(","):
        u = urlparse(url)
        assert u.scheme == "http" and u.hostname in services and u.port == grpc, url
    assert v["--report"].startswith("/var/lib/abp/")
    assert lt["volumes"] == ["reports:/var/lib/abp"]
    robot = services["robot"]
    assert robot["command"][0] == "run"
    assert contract.flags_in(robot["command"][1:]) <= contract.client_run_flags()
    robot_flags = flag_values(robot["command"][1:])
    assert robot_flags["--robot"] == "sim"
    # The oracle (the image's bundled model) needs its 7-value goal extra.
    goal = [float(x) for x in resolve_default(robot_flags["--goal"]).split(",")]
    oracle = chart.load_yaml(contract.REPO / "models" / "oracle" / "policy.json")
    assert len(goal) == oracle["action_dim"] == 7
    assert [e["name"] for e in oracle["observation"]["extras"]] == ["goal"]
    assert robot["depends_on"]["server"] == {"condition": "service_healthy"}


def test_bearer_tokens_and_per_client_limits_are_on_and_every_caller_has_the_token(
    compose: dict[str, Any],
) -> None:
    # The production settings are the defaults: the server needs a token, and every robot sends it.
    secrets = compose["secrets"]
    assert secrets == {"robot_token": {"environment": "ABP_TOKEN"}}
    services = compose["services"]
    server = services["server"]
    v = flag_values(server["command"])
    assert v["--auth-tokens"] == "/run/secrets/robot_token" and server["secrets"] == ["robot_token"]
    # Sized for the load tester's robots, which share the one token (one client): 256 at 30 Hz.
    streams = int(resolve_default(v["--max-streams-per-client"]))
    rate = float(resolve_default(v["--max-requests-per-second-per-client"]))
    assert streams >= 256 and 256 * 30 <= rate < 256 * 30 * 2, (streams, rate)
    assert services["server-2"]["command"] == server["command"]
    assert services["server-2"]["secrets"] == ["robot_token"]
    for name, args in (("loadtest", services["loadtest"]["command"]), ("robot", services["robot"]["command"][1:])):
        assert flag_values(args)["--token-file"] == "/run/secrets/robot_token", name
        assert services[name]["secrets"] == ["robot_token"], name
    assert int(resolve_default(flag_values(services["loadtest"]["command"])["--robots"])) <= streams


def check_jsonschema(path: Path) -> subprocess.CompletedProcess[str]:
    """Validates a compose file against the Compose Specification schema that check-jsonschema vendors."""
    if importlib.util.find_spec("check_jsonschema") is None:
        pytest.fail("check-jsonschema is missing: `make deploy-check` installs deploy/tests/requirements.txt")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    return subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


def test_compose_file_matches_the_compose_specification(tmp_path: Path) -> None:
    ok = check_jsonschema(COMPOSE)
    assert ok.returncode == 0 and "ok -- validation done" in ok.stdout, ok.stdout + ok.stderr
    bad = tmp_path / "compose.yaml"
    bad.write_text(COMPOSE.read_text().replace("condition: service_healthy", "condition: service_healty", 1))
    refused = check_jsonschema(bad)
    assert refused.returncode != 0 and "service_healty" in refused.stdout
