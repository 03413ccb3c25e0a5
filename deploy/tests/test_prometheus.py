"""The metrics endpoints, the Prometheus rules and the Grafana dashboard, checked with tools nobody here
wrote: Debian's `promtool` and `prometheus` (2.42) against a live abp-server and abp-client.

- Each endpoint answers the format its Accept header asks for, and its classic text passes
  `promtool check metrics` (no lint at all); Prometheus scrapes the OpenMetrics text without a parse error.
- The process series agree with what the kernel says about the same process (`/proc/PID`), the build
  series names the crate's version.
- `deploy/prometheus/rules.yml` passes `promtool check rules` and its unit tests (`promtool test rules
  rules_test.yml`: every alert fires after its `for` with its labels and annotations, and stays silent
  before), the example config passes `promtool check config`;
  a real Prometheus loads both, scrapes the fleet (plus a replica that is down), evaluates every rule
  without error, and each expression, recorded or alerting, and each dashboard query gives what a healthy
  fleet with one dead replica must give.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import chart
import contract
import fleet as fleet_mod
import pytest

PROMETHEUS_DIR = contract.REPO / "deploy" / "prometheus"
RULES = PROMETHEUS_DIR / "rules.yml"
DASHBOARD = contract.REPO / "deploy" / "grafana" / "abp-dashboard.json"
# Prometheus's scrape and rule evaluation interval in the live check, s.
LIVE_INTERVAL_S = 1
# Longest wait for Prometheus to be ready and for every recorded series to appear, s.
LIVE_TIMEOUT_S = 45


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:  # fail loudly, never skip
        pytest.fail(f"{name} is missing: apt-get install prometheus (make deploy-check installs it)")
    return path


def crate_version() -> str:
    return contract.workspace()["workspace"]["package"]["version"]


def endpoints(fleet: fleet_mod.Fleet) -> dict[str, tuple[str, int]]:
    """binary -> (metrics address, pid)."""
    assert fleet.client is not None
    return {
        "abp-server": (fleet.server_metrics, fleet.server.pid),
        "abp-client": (fleet.client_metrics, fleet.client.pid),
    }


@pytest.mark.parametrize("binary", ["abp-server", "abp-client"])
def test_each_endpoint_answers_the_format_asked_for_and_its_text_passes_promtool(
    fleet: fleet_mod.Fleet, binary: str
) -> None:
    addr, _ = endpoints(fleet)[binary]
    for accept, want in [
        (None, fleet_mod.TEXT_CONTENT_TYPE),
        ("*/*", fleet_mod.TEXT_CONTENT_TYPE),
        (fleet_mod.TEXT_ACCEPT, fleet_mod.TEXT_CONTENT_TYPE),
        (fleet_mod.PROMETHEUS_ACCEPT, fleet_mod.OPENMETRICS_CONTENT_TYPE),
    ]:
        content_type, body = fleet_mod.scrape(addr, accept)
        assert content_type == want, f"{binary}, Accept {accept!r}: {content_type}"
        if want == fleet_mod.OPENMETRICS_CONTENT_TYPE:
            assert body.endswith("# EOF\n") and "# UNIT process_resident_memory_bytes bytes\n" in body, body
            continue
        assert "# EOF" not in body and "# UNIT" not in body, body
        r = subprocess.run([tool("promtool"), "check", "metrics"], input=body, capture_output=True, text=True)
        lint = (r.stdout + r.stderr).strip()
        print(f"promtool check metrics, {binary}, Accept {accept!r}: exit {r.returncode} {lint or '(no lint)'}")
        assert r.returncode == 0 and lint == "", f"{binary}: promtool exit {r.returncode}:\n{lint}"


def proc_limit_nofile(pid: int) -> int:
    text = Path(f"/proc/{pid}/limits").read_text()
    m = re.search(r"^Max open files\s+(\d+)", text, re.M)
    assert m is not None, text
    return int(m.group(1))


@pytest.mark.parametrize("binary", ["abp-server", "abp-client"])
def test_process_and_build_series_agree_with_the_kernel_and_the_crate(fleet: fleet_mod.Fleet, binary: str) -> None:
    addr, pid = endpoints(fleet)[binary]
    process = fleet.server if binary == "abp-server" else fleet.client
    assert process is not None
    _, body = fleet_mod.scrape(addr, fleet_mod.TEXT_ACCEPT)
    fds_now = len(os.listdir(f"/proc/{pid}/fd"))
    rss_now = int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    s = fleet_mod.samples(body)
    for name in [
        "process_cpu_seconds_total",
        "process_resident_memory_bytes",
        "process_virtual_memory_bytes",
        "process_open_fds",
        "process_max_fds",
        "process_start_time_seconds",
    ]:
        assert name in s, f"{binary}: {name} missing from\n{body}"
    assert s["process_max_fds"] == proc_limit_nofile(pid)
    # The scrape's own socket and the endpoint's other connections come and go: a few either way.
    assert 3 <= s["process_open_fds"] <= s["process_max_fds"]
    assert abs(s["process_open_fds"] - fds_now) <= 4, (s["process_open_fds"], fds_now)
    assert 0 < s["process_resident_memory_bytes"] <= s["process_virtual_memory_bytes"]
    assert abs(s["process_resident_memory_bytes"] - rss_now) <= 0.25 * rss_now, (s["process_resident_memory_bytes"], rss_now)
    # The kernel's boot time is whole seconds and its start time in clock ticks: within 1.5 s of the spawn.
    assert abs(s["process_start_time_seconds"] - process.started_at) <= 1.5, (
        s["process_start_time_seconds"],
        process.started_at,
    )
    assert s["process_start_time_seconds"] > time.time() - 600
    assert s["process_cpu_seconds_total"] > 0
    profile_arch = [k for k in s if k.startswith("abp_build_info{")]
    assert profile_arch == [
        f'abp_build_info{{binary="{binary}",version="{crate_version()}",profile="debug",arch="{os.uname().machine}"}}'
    ], profile_arch
    assert s[profile_arch[0]] == 1


def rules_yaml() -> dict:
    return chart.load_yaml(RULES)


def all_rules() -> list[dict]:
    return [rule for group in rules_yaml()["groups"] for rule in group["rules"]]


def test_the_rules_and_the_example_config_pass_promtool() -> None:
    r = subprocess.run([tool("promtool"), "check", "rules", RULES], capture_output=True, text=True)
    print(r.stdout + r.stderr)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"SUCCESS: {len(all_rules())} rules found" in r.stdout, r.stdout
    r = subprocess.run(
        [tool("promtool"), "check", "config", PROMETHEUS_DIR / "prometheus.yml"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr
    alerts = [rule for rule in all_rules() if "alert" in rule]
    names = {rule["alert"] for rule in alerts}
    assert {
        "AbpClientStarvedTicks",
        "AbpServerRefusingRequests",
        "AbpQueueWaitP99High",
        "AbpServerReplicaDown",
        "AbpNoServerReplicas",
    } <= names
    for rule in alerts:
        assert rule.get("for") and rule["labels"]["severity"] in {"warning", "critical"}, rule
        assert rule["annotations"]["summary"] and rule["annotations"]["description"], rule


def test_every_alert_fires_on_its_unit_test_series() -> None:
    r = subprocess.run(
        [tool("promtool"), "test", "rules", "rules_test.yml"], cwd=PROMETHEUS_DIR, capture_output=True, text=True
    )
    print(r.stdout + r.stderr)
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr
    unit_tests = chart.load_yaml(PROMETHEUS_DIR / "rules_test.yml")["tests"]
    cases = [case for test in unit_tests for case in test.get("alert_rule_test", [])]
    for rule in all_rules():
        if "alert" in rule:
            mine = [case for case in cases if case["alertname"] == rule["alert"]]
            assert any(case["exp_alerts"] for case in mine), f"{rule['alert']}: no unit test where it fires"
            assert any(not case["exp_alerts"] for case in mine), f"{rule['alert']}: no unit test where it is silent"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Prometheus:
    """A real Prometheus on loopback with the shipped config and rules, targets and intervals replaced."""

    def __init__(self, tmp: Path, server: str, client: str, dead_server: str) -> None:
        config = chart.load_yaml(PROMETHEUS_DIR / "prometheus.yml")
        config["global"] = {"scrape_interval": f"{LIVE_INTERVAL_S}s", "evaluation_interval": f"{LIVE_INTERVAL_S}s"}
        targets = {"abp-server": [server, dead_server], "abp-client": [client]}
        assert {job["job_name"] for job in config["scrape_configs"]} == set(targets)
        for job in config["scrape_configs"]:
            job["static_configs"] = [{"targets": targets[job["job_name"]]}]
        rules = rules_yaml()
        for group in rules["groups"]:
            group.pop("interval", None)  # the global 1 s
        (tmp / "rules.yml").write_text(json.dumps(rules))  # JSON is YAML
        (tmp / "prometheus.yml").write_text(json.dumps(config))
        self.url = f"http://127.0.0.1:{free_port()}"
        self.proc = fleet_mod.Process(
            [
                tool("prometheus"),
                f"--config.file={tmp / 'prometheus.yml'}",
                f"--storage.tsdb.path={tmp / 'data'}",
                f"--web.listen-address={self.url.removeprefix('http://')}",
                "--log.level=warn",
            ]
        )

    def get(self, path: str) -> dict:
        with urllib.request.urlopen(self.url + path, timeout=10) as r:
            return json.loads(r.read())

    def query(self, expr: str) -> list[dict]:
        """The instant vector of `expr`; a PromQL error fails with the expression."""
        try:
            answer = self.get("/api/v1/query?" + urllib.parse.urlencode({"query": expr}))
        except urllib.error.HTTPError as e:
            raise AssertionError(f"{expr}: HTTP {e.code} {e.read().decode(errors='replace')}") from e
        assert answer["status"] == "success", (expr, answer)
        assert answer["data"]["resultType"] == "vector", (expr, answer)
        return answer["data"]["result"]

    def wait(self, what: str, ready) -> None:
        deadline = time.monotonic() + LIVE_TIMEOUT_S
        while True:
            try:
                if ready():
                    return
            except OSError:
                pass
            if time.monotonic() > deadline or self.proc.proc.poll() is not None:
                raise AssertionError(f"prometheus: no {what} within {LIVE_TIMEOUT_S} s:\n" + "\n".join(self.proc.lines))
            time.sleep(0.25)


def value(series: dict) -> float:
    return float(series["value"][1])


def test_every_rule_and_dashboard_query_evaluates_against_a_live_scrape(
    fleet: fleet_mod.Fleet, tmp_path: Path
) -> None:
    dead = f"127.0.0.1:{free_port()}"  # a replica that is down: nothing listens there
    prom = Prometheus(tmp_path, fleet.server_metrics, fleet.client_metrics, dead)
    started = time.monotonic()
    try:
        prom.wait("ready answer", lambda: urllib.request.urlopen(prom.url + "/-/ready", timeout=2).status == 200)
        recorded = [rule["record"] for rule in all_rules() if "record" in rule]

        def targets_scraped() -> bool:
            active = prom.get("/api/v1/targets")["data"]["activeTargets"]
            return len(active) == 3 and all(t["lastScrape"] != "0001-01-01T00:00:00Z" for t in active)

        prom.wait("scrape of every target", targets_scraped)
        # Queue wait needs two scrapes with requests between them; every recorded series a few evaluations.
        prom.wait(
            "finite queue-wait p99 and every recorded series",
            lambda: all(prom.query(name) for name in recorded)
            and all(math.isfinite(value(s)) for s in prom.query("job:abp_queue_wait_seconds:p99_rate5m")),
        )
        print(f"prometheus: every recorded series after {time.monotonic() - started:.1f} s")

        # Both live endpoints were scraped in OpenMetrics without a parse error; the dead one is down.
        for t in prom.get("/api/v1/targets")["data"]["activeTargets"]:
            address = t["labels"]["instance"]
            if address == dead:
                assert t["health"] == "down", t
            else:
                assert (t["health"], t["lastError"]) == ("up", ""), t

        # Prometheus asked for OpenMetrics and parsed it: the units of `# UNIT` reached its metadata.
        for metric, unit in [("process_resident_memory_bytes", "bytes"), ("abp_queue_wait_seconds", "seconds"),
                             ("abp_client_round_trip_seconds", "seconds")]:
            meta = prom.get("/api/v1/targets/metadata?" + urllib.parse.urlencode({"metric": metric}))["data"]
            assert meta and all(m["unit"] == unit for m in meta), (metric, meta)

        groups = prom.get("/api/v1/rules")["data"]["groups"]
        loaded = [rule for group in groups for rule in group["rules"]]
        assert len(loaded) == len(all_rules())
        for rule in loaded:
            assert (rule["health"], rule.get("lastError", "")) == ("ok", ""), rule

        one = lambda expr: [value(s) for s in prom.query(expr)]  # noqa: E731
        assert one("job:abp_server_replicas_up:sum") == [1.0]  # of 2 targets
        assert one('job:abp_requests:rate5m{job="abp-server"}')[0] > 0
        assert one("job:abp_errors:ratio_rate5m") == [0.0]
        assert all(v == 0.0 for v in one("job_code:abp_errors:rate5m"))
        assert all(v == 0.0 for v in one("job_reason:abp_rejected:rate5m"))
        [p99] = one("job:abp_queue_wait_seconds:p99_rate5m")
        assert 0 < p99 < 1.0, p99
        [starved] = one("instance:abp_client_starved_ticks:ratio_rate5m")
        assert 0 <= starved <= 1, starved
        [round_trip] = one("instance:abp_client_round_trip_seconds:p99_rate5m")
        assert 0 < round_trip < 5.0, round_trip

        # The alerts' expressions, as a healthy fleet with one dead replica gives them.
        alerts = {rule["alert"]: rule["expr"] for rule in all_rules() if "alert" in rule}
        down = prom.query(alerts["AbpServerReplicaDown"])
        assert [s["metric"]["instance"] for s in down] == [dead], down
        assert prom.query(alerts["AbpNoServerReplicas"]) == []
        assert prom.query(alerts["AbpServerRefusingRequests"]) == []
        # Load-dependent on a shared machine: evaluated, and consistent with the recorded figure.
        assert bool(prom.query(alerts["AbpQueueWaitP99High"])) == (p99 > 0.02)
        assert bool(prom.query(alerts["AbpClientStarvedTicks"])) == (starved > 0.01)

        # Every dashboard query is valid PromQL and reads a series from this fleet.
        dashboard = json.loads(DASHBOARD.read_text())
        exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
        assert len(exprs) >= 15
        for expr in exprs:
            assert prom.query(expr), f"dashboard query without data: {expr}"
        print(f"prometheus: {len(loaded)} rules and {len(exprs)} dashboard queries checked in {time.monotonic() - started:.1f} s")
    finally:
        prom.proc.stop()
