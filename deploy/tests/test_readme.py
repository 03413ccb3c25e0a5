"""deploy/README.md names only things that exist."""

from __future__ import annotations

import re

import chart
import contract


def test_readme_names_only_metrics_the_server_registers() -> None:
    text = (contract.REPO / "deploy" / "README.md").read_text()
    registered = contract.metric_names()
    suffixes = ("_total", "_bucket", "_sum", "_count")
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
