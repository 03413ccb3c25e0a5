"""Structure of the rendered Helm chart (deploy/helm/abp-server), for the default values, the mutual-TLS
example and targeted overrides."""

from __future__ import annotations

import base64
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

import chart
import contract

MTLS = chart.CHART / "values-mtls.yaml"
DNS_LABEL = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")
GPU = "nvidia.com/gpu"


@pytest.fixture(scope="module")
def default(renderer: Path) -> chart.Rendered:
    return chart.render(renderer, overrides=chart.REQUIRED)


@pytest.fixture(scope="module")
def mtls(renderer: Path) -> chart.Rendered:
    return chart.render(renderer, [MTLS])


@pytest.fixture(scope="module")
def values() -> dict[str, Any]:
    return chart.load_yaml(chart.CHART / "values.yaml")


def container(r: chart.Rendered) -> dict[str, Any]:
    containers = r.one("Deployment")["spec"]["template"]["spec"]["containers"]
    assert [c["name"] for c in containers] == ["abp-server"]
    return containers[0]


def pod_spec(r: chart.Rendered) -> dict[str, Any]:
    return r.one("Deployment")["spec"]["template"]["spec"]


def port(r: chart.Rendered, name: str) -> int:
    ports = {p["name"]: p["containerPort"] for p in container(r)["ports"]}
    return ports[name]


def args_map(r: chart.Rendered) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for a in container(r)["args"]:
        assert a.startswith("--"), a
        k, _, v = a.partition("=")
        assert k not in out, f"{k} passed twice"
        out[k] = v if v else None
    return out


def selects(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def pod_labels(r: chart.Rendered) -> dict[str, str]:
    return r.one("Deployment")["spec"]["template"]["metadata"]["labels"]


def mounts(r: chart.Rendered) -> dict[str, str]:
    return {m["name"]: m["mountPath"] for m in container(r)["volumeMounts"]}


def volumes(r: chart.Rendered) -> dict[str, dict[str, Any]]:
    return {v["name"]: v for v in pod_spec(r)["volumes"]}


def test_the_default_release_has_exactly_the_expected_objects(default: chart.Rendered) -> None:
    kinds = sorted(d["kind"] for d in default.docs)
    assert kinds == sorted(
        [
            "ConfigMap",
            "Deployment",
            "HorizontalPodAutoscaler",
            "PodDisruptionBudget",
            "Service",
            "Service",
            "ServiceAccount",
        ]
    )


def test_mtls_example_swaps_the_hpa_for_fixed_replicas(mtls: chart.Rendered) -> None:
    kinds = sorted(d["kind"] for d in mtls.docs)
    # existingSecret for the tokens: the chart creates no Secret; HPA off.
    assert kinds == sorted(
        ["ConfigMap", "Deployment", "PodDisruptionBudget", "Service", "Service", "ServiceAccount"]
    )
    assert mtls.one("Deployment")["spec"]["replicas"] == 3


@pytest.mark.parametrize("variant", ["default", "mtls"])
def test_every_document_is_a_well_formed_object(variant: str, request: pytest.FixtureRequest) -> None:
    r: chart.Rendered = request.getfixturevalue(variant)
    assert r.docs
    for d in r.docs:
        assert set(d) >= {"apiVersion", "kind", "metadata"}, d
        md = d["metadata"]
        assert DNS_LABEL.match(md["name"]) and len(md["name"]) <= 63, md["name"]
        assert md["namespace"] == chart.NAMESPACE
        labels = md["labels"]
        assert labels["app.kubernetes.io/name"] == "abp-server"
        assert labels["app.kubernetes.io/instance"] == chart.RELEASE
        assert labels["app.kubernetes.io/managed-by"] == "Helm"
        assert all(isinstance(v, str) for v in labels.values()), labels
    api = {d["kind"]: d["apiVersion"] for d in r.docs}
    expected = {
        "Deployment": "apps/v1",
        "Service": "v1",
        "ConfigMap": "v1",
        "ServiceAccount": "v1",
        "PodDisruptionBudget": "policy/v1",
        "HorizontalPodAutoscaler": "autoscaling/v2",
        "Secret": "v1",
    }
    for kind, version in api.items():
        assert version == expected[kind], kind


def test_deployment_selector_matches_its_pod_template(default: chart.Rendered) -> None:
    dep = default.one("Deployment")
    selector = dep["spec"]["selector"]["matchLabels"]
    assert selects(selector, pod_labels(default))
    # The selector is immutable in Kubernetes: it must not carry the version or chart labels.
    assert set(selector) == {"app.kubernetes.io/name", "app.kubernetes.io/instance"}
    spread = dep["spec"]["template"]["spec"]["topologySpreadConstraints"][0]
    assert spread["labelSelector"]["matchLabels"] == selector


def test_services_select_the_pods_and_route_to_container_ports(default: chart.Rendered) -> None:
    cports = {p["name"]: p["containerPort"] for p in container(default)["ports"]}
    services = {s["metadata"]["name"]: s for s in default.by_kind("Service")}
    assert set(services) == {"abp-abp-server", "abp-abp-server-headless"}
    for s in services.values():
        assert selects(s["spec"]["selector"], pod_labels(default))
        for p in s["spec"]["ports"]:
            assert p["targetPort"] in cports, p
            assert p["port"] == cports[p["targetPort"]]
            assert p["protocol"] == "TCP"
    main = services["abp-abp-server"]["spec"]
    assert main["type"] == "ClusterIP"
    assert {p["name"] for p in main["ports"]} == {"grpc", "metrics"}
    headless = services["abp-abp-server-headless"]["spec"]
    assert headless["clusterIP"] == "None"
    assert headless["publishNotReadyAddresses"] is False
    assert [(p["name"], p["appProtocol"]) for p in headless["ports"]] == [("grpc", "grpc")]


def test_ports_are_the_servers_defaults_and_the_flags_use_them(default: chart.Rendered) -> None:
    grpc, metrics = contract.server_default_ports()
    assert (port(default, "grpc"), port(default, "metrics")) == (grpc, metrics)
    a = args_map(default)
    assert a["--listen"] == f"0.0.0.0:{grpc}"
    assert a["--metrics"] == f"0.0.0.0:{metrics}"


def test_every_flag_is_one_the_server_has_or_is_agreed(default: chart.Rendered, mtls: chart.Rendered) -> None:
    known = contract.server_flags()
    # The parser must see the server's real flags, or this check would pass on an empty set.
    assert {"--model", "--listen", "--metrics", "--device", "--max-batch", "--max-wait-ms", "--config"} <= (
        contract.server_cli_flags()
    )
    for r in (default, mtls):
        used = set(args_map(r))
        assert used <= known, used - known


def test_numeric_flags_render_as_plain_numbers(default: chart.Rendered, values: dict[str, Any]) -> None:
    a = args_map(default)
    # Helm decodes numbers as float64; a large one would print as 1.6777216e+07 without printf.
    assert a["--max-message-bytes"] == str(values["limits"]["maxMessageBytes"])
    assert a["--max-batch"] == "16" and a["--max-wait-ms"] == "2"
    assert a["--max-streams-per-client"] == "4"
    assert a["--max-requests-per-second-per-client"] == "120"
    assert "--steps" not in a  # 0 means: the package's default


def test_native_grpc_probes_check_the_health_service_on_the_grpc_port(default: chart.Rendered) -> None:
    c = container(default)
    grpc = port(default, "grpc")
    service = contract.policy_service_name()
    assert service == "abpolicy.v1.PolicyService"
    for probe, svc in (("startupProbe", service), ("readinessProbe", service), ("livenessProbe", "")):
        assert c[probe]["grpc"] == {"port": grpc, "service": svc}, probe
        assert "exec" not in c[probe]
        assert c[probe]["periodSeconds"] > 0 and c[probe]["failureThreshold"] >= 1


def test_with_tls_the_probes_exec_grpc_health_probe_with_the_mounted_certs(mtls: chart.Rendered) -> None:
    c = container(mtls)
    grpc = port(mtls, "grpc")
    tls_dir = mounts(mtls)["tls"]
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert "grpc" not in c[probe], "kubelet's gRPC probe cannot speak TLS"
        cmd = c[probe]["exec"]["command"]
        assert cmd[0] == "grpc_health_probe"
        assert f"-addr=127.0.0.1:{grpc}" in cmd
        assert "-tls" in cmd
        assert f"-tls-ca-cert={tls_dir}/ca.crt" in cmd
        assert "-tls-server-name=abp-server.robots.svc" in cmd
        # mutual TLS: the probe presents the server's key pair
        assert f"-tls-client-cert={tls_dir}/tls.crt" in cmd
        assert f"-tls-client-key={tls_dir}/tls.key" in cmd
        has_service = f"-service={contract.policy_service_name()}" in cmd
        assert has_service == (probe != "livenessProbe"), probe


def test_gpu_is_requested_and_tolerated_on_cuda(default: chart.Rendered) -> None:
    c = container(default)
    assert c["resources"]["limits"][GPU] == 1
    assert c["resources"]["requests"][GPU] == 1  # extended resources: requests must equal limits
    assert args_map(default)["--device"] == "cuda"
    tolerations = pod_spec(default)["tolerations"]
    assert {"key": GPU, "operator": "Exists", "effect": "NoSchedule"} in tolerations
    # No surge pod: a GPU node rarely has a spare GPU.
    assert default.one("Deployment")["spec"]["strategy"]["rollingUpdate"] == {"maxSurge": 0, "maxUnavailable": 1}


def test_cpu_device_requests_no_gpu(renderer: Path) -> None:
    r = chart.render(renderer, overrides=chart.with_required({"server": {"device": "cpu"}}))
    c = container(r)
    assert GPU not in str(c["resources"])
    assert c["resources"]["requests"] == {"cpu": "4", "memory": "8Gi"}
    assert c["resources"]["limits"] == {"memory": "8Gi"}
    assert args_map(r)["--device"] == "cpu"


def test_scrape_annotations_point_at_the_metrics_port(default: chart.Rendered) -> None:
    ann = default.one("Deployment")["spec"]["template"]["metadata"]["annotations"]
    assert ann["prometheus.io/scrape"] == "true"
    assert ann["prometheus.io/port"] == str(port(default, "metrics"))
    assert ann["prometheus.io/path"] == contract.metrics_path() == "/metrics"


def test_hpa_scales_the_deployment_on_the_adapters_queue_wait_metric(default: chart.Rendered) -> None:
    hpa = default.one("HorizontalPodAutoscaler")["spec"]
    dep = default.one("Deployment")
    assert hpa["scaleTargetRef"] == {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "name": dep["metadata"]["name"],
    }
    assert 1 <= hpa["minReplicas"] <= hpa["maxReplicas"]
    [metric] = hpa["metrics"]
    assert metric["type"] == "Pods"
    assert metric["pods"]["target"] == {"type": "AverageValue", "averageValue": "5m"}
    # The metric is the one the adapter rule serves, derived from a histogram the server registers.
    adapter = chart.load_yaml(chart.DEPLOY / "helm" / "prometheus-adapter-values.yaml")
    [rule] = adapter["rules"]["custom"]
    assert metric["pods"]["metric"]["name"] == rule["name"]["as"]
    assert rule["resources"]["overrides"]["pod"] == {"resource": "pod"}
    histogram = "abp_queue_wait_seconds"
    assert histogram in contract.metric_names()
    assert f"{histogram}_count" in rule["seriesQuery"]
    assert f"{histogram}_sum" in rule["metricsQuery"] and f"{histogram}_count" in rule["metricsQuery"]
    assert "clamp_min" in rule["metricsQuery"]  # an idle pod reads 0, not NaN
    # With the HPA on, the Deployment leaves the replica count to it.
    assert "replicas" not in dep["spec"]


def test_pdb_selects_the_pods_and_never_blocks_a_drain(default: chart.Rendered, mtls: chart.Rendered) -> None:
    pdb = default.one("PodDisruptionBudget")["spec"]
    assert selects(pdb["selector"]["matchLabels"], pod_labels(default))
    assert pdb["maxUnavailable"] == 1 and "minAvailable" not in pdb
    strict = mtls.one("PodDisruptionBudget")["spec"]
    assert strict["minAvailable"] == 2 and "maxUnavailable" not in strict
    assert strict["minAvailable"] < mtls.one("Deployment")["spec"]["replicas"]


def test_plaintext_is_explicit_without_tls(default: chart.Rendered) -> None:
    a = args_map(default)
    assert "--plaintext" in a and a["--plaintext"] is None
    assert not {"--tls-cert", "--tls-key", "--tls-client-ca"} & set(a)
    assert not {"tls", "client-ca"} & set(volumes(default))
    assert "WARNING: TLS is off" in default.notes


def test_bearer_tokens_and_per_client_limits_are_on_by_default(renderer: Path, default: chart.Rendered) -> None:
    # The production settings are the defaults: without a token Secret the chart does not render.
    with pytest.raises(RuntimeError, match=re.escape("auth.tokens or auth.existingSecret is required")):
        chart.render(renderer)
    a, m, v = args_map(default), mounts(default), volumes(default)
    assert a["--auth-tokens"] == f"{m['auth']}/tokens"
    assert v["auth"]["secret"]["secretName"] == "abp-tokens"
    assert a["--max-streams-per-client"] == "4" and a["--max-requests-per-second-per-client"] == "120"
    assert "--token-file token.txt" in default.notes
    assert "bearer tokens are off" not in default.notes
    # Switched off explicitly: no token flag nor mount, and the notes warn.
    off = chart.render(renderer, overrides={"auth": {"enabled": False}})
    assert "--auth-tokens" not in args_map(off) and "auth" not in volumes(off)
    assert "WARNING: bearer tokens are off" in off.notes
    assert "--token-file" not in off.notes


def test_tls_client_ca_and_token_secrets_are_mounted_where_the_flags_point(mtls: chart.Rendered) -> None:
    a = args_map(mtls)
    assert "--plaintext" not in a
    m, v = mounts(mtls), volumes(mtls)
    assert v["tls"]["secret"]["secretName"] == "abp-server-tls"
    assert v["client-ca"]["secret"]["secretName"] == "abp-robots-ca"
    assert v["auth"]["secret"]["secretName"] == "abp-tokens"
    assert a["--tls-cert"] == f"{m['tls']}/tls.crt"
    assert a["--tls-key"] == f"{m['tls']}/tls.key"
    assert a["--tls-client-ca"] == f"{m['client-ca']}/ca.crt"
    assert a["--auth-tokens"] == f"{m['auth']}/tokens"
    for name in ("tls", "client-ca", "auth"):
        assert v[name]["secret"]["defaultMode"] == 0o440  # not world-readable
        [mount] = [x for x in container(mtls)["volumeMounts"] if x["name"] == name]
        assert mount["readOnly"] is True
    assert "WARNING" not in mtls.notes
    assert "https://abp-abp-server-headless.robots.svc.cluster.local:50051" in mtls.notes
    assert "--tls-cert robot.crt --tls-key robot.key --token-file token.txt" in mtls.notes
    lb = [s for s in mtls.by_kind("Service") if s["spec"].get("type") == "LoadBalancer"]
    assert [s["metadata"]["name"] for s in lb] == ["abp-abp-server"]
    assert lb[0]["metadata"]["annotations"] == {"service.beta.kubernetes.io/aws-load-balancer-type": "nlb"}


def test_tls_without_client_ca_is_server_auth_only(renderer: Path) -> None:
    r = chart.render(renderer, overrides=chart.with_required({"tls": {"enabled": True, "secretName": "srv"}}))
    a = args_map(r)
    assert {"--tls-cert", "--tls-key"} <= set(a) and "--tls-client-ca" not in a
    assert "client-ca" not in volumes(r)
    cmd = container(r)["readinessProbe"]["exec"]["command"]
    assert "-tls" in cmd and not any(x.startswith("-tls-client-") for x in cmd)
    assert "-tls-server-name=abp-abp-server" in cmd  # defaults to the full name


def test_tokens_from_values_become_a_secret_the_pod_mounts(renderer: Path) -> None:
    r = chart.render(renderer, overrides={"auth": {"enabled": True, "tokens": ["robot-a", "robot-b"]}})
    secret = r.one("Secret")
    assert secret["type"] == "Opaque"
    assert base64.b64decode(secret["data"]["tokens"]).decode() == "robot-a\nrobot-b\n"
    assert volumes(r)["auth"]["secret"]["secretName"] == secret["metadata"]["name"]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"auth": {"enabled": True}}, "auth.tokens or auth.existingSecret is required"),
        ({}, "auth.tokens or auth.existingSecret is required"),
        ({"tls": {"enabled": True}}, "tls.secretName is required"),
        (
            {"tls": {"enabled": True, "secretName": "s", "clientCA": {"enabled": True}}},
            "tls.clientCA.secretName is required",
        ),
        ({"image": {"repository": ""}}, "image.repository is required"),
    ],
)
def test_incomplete_values_fail_the_render(renderer: Path, overrides: dict[str, Any], message: str) -> None:
    with pytest.raises(RuntimeError, match=re.escape(message)):
        chart.render(renderer, overrides=overrides)


def test_config_map_holds_only_keys_the_server_accepts(default: chart.Rendered, values: dict[str, Any]) -> None:
    cm = default.one("ConfigMap")
    config = tomllib.loads(cm["data"]["server.toml"])
    assert set(config) <= contract.server_file_config_keys()
    assert config == {
        "workers": 2,
        "queue_capacity": 128,
        "intra_threads": 2,
        "tensorrt": False,
        "device_id": 0,
        "drain_timeout_s": values["config"]["drainTimeoutS"],
    }
    # Mounted where --config points.
    assert args_map(default)["--config"] == f"{mounts(default)['config']}/server.toml"
    assert volumes(default)["config"]["configMap"]["name"] == cm["metadata"]["name"]


def test_termination_grace_covers_pre_stop_and_drain(default: chart.Rendered) -> None:
    spec = pod_spec(default)
    drain_s = tomllib.loads(default.one("ConfigMap")["data"]["server.toml"])["drain_timeout_s"]
    sleep = container(default)["lifecycle"]["preStop"]["exec"]["command"]
    assert sleep[0] == "sleep"
    assert spec["terminationGracePeriodSeconds"] > int(sleep[1]) + drain_s


def test_pod_runs_unprivileged_with_a_read_only_root(default: chart.Rendered) -> None:
    spec = pod_spec(default)
    psc, csc = spec["securityContext"], container(default)["securityContext"]
    assert psc["runAsNonRoot"] is True and psc["runAsUser"] == 10001 != 0
    assert psc["seccompProfile"] == {"type": "RuntimeDefault"}
    assert csc["readOnlyRootFilesystem"] is True
    assert csc["allowPrivilegeEscalation"] is False
    assert csc["capabilities"]["drop"] == ["ALL"]
    assert spec["automountServiceAccountToken"] is False
    assert mounts(default)["tmp"] == "/tmp" and volumes(default)["tmp"]["emptyDir"] == {"sizeLimit": "1Gi"}
    assert spec["serviceAccountName"] == default.one("ServiceAccount")["metadata"]["name"]


def test_model_defaults_to_the_bundled_oracle_and_mounts_a_volume_when_given(
    default: chart.Rendered, renderer: Path
) -> None:
    assert args_map(default)["--model"] == "/models/oracle"
    assert "models" not in volumes(default)
    pvc = {"persistentVolumeClaim": {"claimName": "abp-models", "readOnly": True}}
    r = chart.render(renderer, overrides=chart.with_required({"model": {"volume": pvc, "path": "/models/dit-v3"}}))
    assert volumes(r)["models"] == {"name": "models", **pvc}
    [m] = [x for x in container(r)["volumeMounts"] if x["name"] == "models"]
    assert m == {"name": "models", "mountPath": "/models", "readOnly": True}
    assert args_map(r)["--model"] == "/models/dit-v3"


@pytest.mark.parametrize("variant", ["default", "mtls"])
def test_notes_show_a_client_command_with_known_flags(variant: str, request: pytest.FixtureRequest) -> None:
    r: chart.Rendered = request.getfixturevalue(variant)
    [line] = [x for x in r.notes.splitlines() if "abp-client run" in x]
    words = line.split()
    assert words[words.index("run") + 1 :][0] == "--server"
    assert {w for w in words if w.startswith("--")} <= contract.client_run_flags()
    # `kubectl run abp-loadtest ... -- \` then the load tester's own flags on the next line.
    lines = r.notes.splitlines()
    [run] = [i for i, x in enumerate(lines) if "run abp-loadtest" in x]
    assert "--image=<abp-loadtest image>" in lines[run]
    flags = {w for w in lines[run + 1].split() if w.startswith("--")}
    assert "--server" in flags and flags <= contract.client_loadtest_flags()


def test_long_release_names_are_cut_to_dns_labels(renderer: Path) -> None:
    long_name = "a" * 70
    r = chart.render(renderer, overrides=chart.with_required({"fullnameOverride": long_name + "-"}))
    for d in r.docs:
        assert len(d["metadata"]["name"]) <= 63 and DNS_LABEL.match(d["metadata"]["name"])


def test_hpa_off_restores_the_replica_count(renderer: Path) -> None:
    r = chart.render(renderer, overrides=chart.with_required({"autoscaling": {"enabled": False}, "replicaCount": 5}))
    assert r.by_kind("HorizontalPodAutoscaler") == []
    assert r.one("Deployment")["spec"]["replicas"] == 5
