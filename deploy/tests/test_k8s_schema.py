"""Every rendered manifest against the Kubernetes JSON schemas (kubernetes-validate, strict: an unknown
field or a wrong type is an error), at the chart's minimum Kubernetes version and the newest one known."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

import chart

try:
    import kubernetes_validate
except ImportError:  # never skip: the check must run
    kubernetes_validate = None

VARIANTS: dict[str, tuple[list[Path], dict[str, Any] | None]] = {
    "default": ([], chart.REQUIRED),
    "mtls": ([chart.CHART / "values-mtls.yaml"], None),
    "tls-tokens-cpu-pvc": (
        [],
        {
            "server": {"device": "cpu", "steps": 4, "extraArgs": ["--ort-lib=/opt/onnxruntime/lib/x.so"]},
            "tls": {"enabled": True, "secretName": "srv"},
            "auth": {"enabled": True, "tokens": ["a", "b"]},
            "model": {"volume": {"persistentVolumeClaim": {"claimName": "models", "readOnly": True}}},
            "podDisruptionBudget": {"enabled": False},
            "service": {"headless": False, "type": "NodePort"},
            "imagePullSecrets": [{"name": "registry"}],
            "priorityClassName": "robot-critical",
            "nodeSelector": {"gpu": "h100"},
            "podAnnotations": {"team": "robots"},
            "podLabels": {"tier": "inference"},
        },
    ),
}


def min_kube_version() -> str:
    m = re.match(r">=\s*(\d+\.\d+)", chart.load_yaml(chart.CHART / "Chart.yaml")["kubeVersion"])
    assert m, "Chart.yaml kubeVersion"
    return m.group(1) + ".0"


@pytest.fixture(scope="module")
def validator() -> Any:
    if kubernetes_validate is None:
        pytest.fail("kubernetes-validate is missing: `make deploy-check` installs deploy/tests/requirements.txt")
    return kubernetes_validate


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_manifests_match_the_kubernetes_schemas(variant: str, renderer: Path, validator: Any) -> None:
    files, overrides = VARIANTS[variant]
    r = chart.render(renderer, files, overrides)
    assert len(r.docs) >= 5
    versions = [min_kube_version(), validator.utils.latest_version()]
    assert versions[0] == "1.27.0"
    for doc in r.docs:
        for version in versions:
            try:
                validator.validate(doc, version, strict=True)
            except validator.ValidationError as e:
                pytest.fail(f"{variant}: {doc['kind']} {doc['metadata']['name']} at {version}: {e}")


def test_the_schema_check_rejects_a_misspelt_field(validator: Any, renderer: Path) -> None:
    dep = chart.render(renderer, overrides=chart.REQUIRED).one("Deployment")
    validator.validate(dep, "1.27.0", strict=True)
    dep["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["periodSecond"] = 5
    with pytest.raises(validator.ValidationError, match="periodSecond"):
        validator.validate(dep, "1.27.0", strict=True)
