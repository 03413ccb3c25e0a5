"""deploy/README.md names only things that exist."""

from __future__ import annotations

import re

import chart
import contract
import fleet as fleet_mod


def test_readme_names_only_metrics_the_server_or_the_client_registers(fleet: fleet_mod.Fleet) -> None:
    text = (contract.REPO / "deploy" / "README.md").read_text()
    _, client = fleet_mod.scrape(fleet.client_metrics, fleet_mod.PROMETHEUS_ACCEPT)
    registered = contract.metric_names() | fleet_mod.family_names(client)
    suffixes = ("_total", "_bucket", "_sum", "_count")
    # Recorded series (`level:metric:operations`, rules.yml) are not families: checked by test_prometheus.
    text = re.sub(r"\b\w+:\w+:\w+", "", text)
    named = set(re.findall(r"\babp_[a-z_]+", text))
    assert len(named) >= 8
    for name in named:
        base = name
        for s in suffixes:
            base = base.removesuffix(s)
        assert base in registered or name == "abp_queue_wait_seconds_mean", name


def test_readme_shows_the_adapter_rule_that_ships() -> None:
    text = (contract.REPO / "deploy" / "README.md").read_text()
    [rule] = chart.load_yaml(chart.DEPLOY / "helm" / "prometheus-adapter-values.yaml")["rules"]["custom"]
    assert rule["seriesQuery"] in text
    for line in rule["metricsQuery"].split(" / "):
        assert line.strip() in " ".join(text.split()), line
