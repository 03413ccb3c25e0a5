"""Static checks of the Dockerfiles and .dockerignore. No Docker engine runs here, so the images are
not built; these checks hold the files to the binaries, paths, versions and ports of the sources."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest

import contract
import dockerfile

REPO = contract.REPO
SERVER = REPO / "deploy" / "docker" / "server.Dockerfile"
CLIENT = REPO / "deploy" / "docker" / "client.Dockerfile"
LOADTEST = REPO / "deploy" / "docker" / "loadtest.Dockerfile"
IGNORE = REPO / ".dockerignore"
UID = "10001"
# onnxruntime-gpu 1.31.1 asks for nvidia-cuda-runtime~=13.0 and nvidia-cudnn-cu13~=9.0 (wheel metadata),
# and its CUDA provider links libcublas.so.13 / libcudart.so.13.
ORT_GPU_CUDA_MAJOR = "13"


@pytest.fixture(scope="module")
def server() -> dockerfile.Dockerfile:
    return dockerfile.parse(SERVER)


@pytest.fixture(scope="module")
def client() -> dockerfile.Dockerfile:
    return dockerfile.parse(CLIENT)


def env(stage: dockerfile.Stage, df: dockerfile.Dockerfile) -> dict[str, str]:
    out = {}
    for ins in stage.all("ENV"):
        for w in ins.words():
            k, _, v = w.partition("=")
            out[k] = df.expand(v)
    return out


def copies(stage: dockerfile.Stage) -> list[tuple[str | None, list[str], str]]:
    """(from stage or None for the context, sources, destination) of each COPY."""
    out = []
    for ins in stage.all("COPY"):
        words = [w for w in ins.rest.split() if not w.startswith("--")]
        out.append((ins.flags().get("from"), words[:-1], words[-1]))
    return out


def run_text(stage: dockerfile.Stage, df: dockerfile.Dockerfile) -> str:
    return df.expand(" ".join(i.rest for i in stage.all("RUN")))


def test_server_stages_and_default_target(server: dockerfile.Dockerfile) -> None:
    assert [s.name for s in server.stages] == ["builder", "ort-gpu", "ort-cpu", "health-probe", "cpu", "gpu"]
    # `docker build` without --target builds the last stage: the CUDA image.
    assert server.stages[-1].name == "gpu"


@pytest.mark.parametrize(
    ("path", "package"), [(SERVER, "abp-server"), (CLIENT, "abp-client"), (LOADTEST, "abp-loadtest")]
)
def test_builder_is_the_official_rust_image_at_the_workspace_msrv(path: Path, package: str) -> None:
    df = dockerfile.parse(path)
    builder = df.stage("builder")
    msrv = contract.workspace()["workspace"]["package"]["rust-version"]
    assert df.expand(builder.base) == f"rust:{msrv}-bookworm"
    member = {"abp-server": "server", "abp-client": "client", "abp-loadtest": "loadtest"}[package]
    assert contract.package_name(member) == package
    assert f"cargo build --release --locked -p {package} --bin {package}" in run_text(builder, df)
    assert f"install -D -m 0755 target/release/{package} /out/{package}" in run_text(builder, df)
    assert copies(builder) == [(None, ["."], ".")]


@pytest.mark.parametrize("member", ["server", "client", "loadtest"])
def test_the_built_binaries_exist_in_their_crates(member: str) -> None:
    assert contract.has_default_bin(member)


def test_gpu_runtime_is_cuda_cudnn_with_the_gpu_wheels_libraries(server: dockerfile.Dockerfile) -> None:
    gpu = server.stage("gpu")
    base = server.expand(gpu.base)
    m = re.fullmatch(r"nvidia/cuda:(\d+)\.(\d+)\.(\d+)-cudnn-runtime-ubuntu(\d+\.\d+)", base)
    assert m, base
    assert m.group(1) == ORT_GPU_CUDA_MAJOR
    ort = server.stage("ort-gpu")
    version = contract.makefile_ort_version()
    assert version == contract.runtime_ort_version() == server.args["ORT_VERSION"]
    text = run_text(ort, server)
    assert f"onnxruntime-gpu=={version} --hash=sha256:{server.args['ORT_GPU_SHA256']}" in text
    assert "--require-hashes" in text and "--no-deps" in text
    for lib in (f"libonnxruntime.so.{version}", "libonnxruntime_providers_cuda.so", "libonnxruntime_providers_shared.so"):
        assert f"test -f /ort/lib/{lib}" in text, lib
    assert ("ort-gpu", ["/ort/lib/"], "/opt/onnxruntime/lib/") in copies(gpu)
    assert "cp /whl/onnxruntime/capi/libonnxruntime*.so* /ort/lib/" in text
    assert env(gpu, server)["ORT_DYLIB_PATH"] == f"/opt/onnxruntime/lib/libonnxruntime.so.{version}"
    assert env(gpu, server)["NVIDIA_DRIVER_CAPABILITIES"] == "compute,utility"
    # A read-only root (the chart's default) leaves /tmp as the only place CUDA can keep its JIT cache.
    assert env(gpu, server)["CUDA_CACHE_PATH"].startswith("/tmp/")


def test_cpu_runtime_uses_the_cpu_wheel_that_make_ort_uses(server: dockerfile.Dockerfile) -> None:
    cpu = server.stage("cpu")
    version = contract.makefile_ort_version()
    text = run_text(server.stage("ort-cpu"), server)
    sha = server.args["ORT_CPU_SHA256"]
    assert f"onnxruntime=={version} --hash=sha256:{sha}" in text
    assert ("ort-cpu", ["/ort/lib/"], "/opt/onnxruntime/lib/") in copies(cpu)
    # Every library the wheel ships under capi/, as `make ort` unpacks them.
    assert "cp /whl/onnxruntime/capi/libonnxruntime*.so* /ort/lib/" in text
    assert env(cpu, server)["ORT_DYLIB_PATH"] == f"/opt/onnxruntime/lib/libonnxruntime.so.{version}"
    # The pinned hash is the one of the wheel `make ort` downloaded, when it is here.
    wheel = REPO / ".cache" / "wheels" / f"onnxruntime-{version}-cp311-cp311-manylinux_2_28_x86_64.whl"
    if wheel.is_file():
        assert hashlib.sha256(wheel.read_bytes()).hexdigest() == sha


@pytest.mark.parametrize("stage", ["cpu", "gpu"])
def test_server_runtime_stage(server: dockerfile.Dockerfile, stage: str) -> None:
    s = server.stage(stage)
    cps = copies(s)
    assert ("builder", ["/out/abp-server"], "/usr/local/bin/abp-server") in cps
    assert ("health-probe", ["/out/grpc-health-probe"], "/usr/local/bin/grpc_health_probe") in cps
    assert (None, ["models/oracle"], "/models/oracle") in cps
    # Every --from names an earlier stage.
    names = [x.name for x in server.stages]
    for src, _, _ in cps:
        if src is not None:
            assert names.index(src) < names.index(stage), src
    [user] = s.all("USER")
    assert user.rest == f"{UID}:{UID}"
    assert f"--uid {UID}" in run_text(s, server)
    grpc, metrics = contract.server_default_ports()
    [expose] = s.all("EXPOSE")
    assert expose.words() == [str(grpc), str(metrics)]
    [entry] = s.all("ENTRYPOINT")
    assert entry.words() == ["/usr/local/bin/abp-server"]
    [cmd] = s.all("CMD")
    args = cmd.words()
    assert contract.flags_in(args) <= contract.server_flags()
    assert "--listen" in args and args[args.index("--listen") + 1] == f"0.0.0.0:{grpc}"
    assert args[args.index("--metrics") + 1] == f"0.0.0.0:{metrics}"
    assert args[args.index("--device") + 1] == stage.replace("gpu", "cuda")
    assert args[args.index("--model") + 1] == "/models/oracle"
    [health] = s.all("HEALTHCHECK")
    probe = health.rest
    assert "CMD grpc_health_probe -addr=127.0.0.1:${ABP_GRPC_PORT}" in probe
    assert f"-service={contract.policy_service_name()}" in probe
    assert env(s, server)["ABP_GRPC_PORT"] == str(grpc)


def test_health_probe_is_pinned(server: dockerfile.Dockerfile) -> None:
    hp = server.stage("health-probe")
    assert re.fullmatch(r"v\d+\.\d+\.\d+", server.args["GRPC_HEALTH_PROBE_VERSION"])
    assert (
        f"github.com/grpc-ecosystem/grpc-health-probe@{server.args['GRPC_HEALTH_PROBE_VERSION']}"
        in run_text(hp, server)
    )
    assert "CGO_ENABLED=0 GOBIN=/out" in run_text(hp, server)


@pytest.mark.parametrize(("path", "binary"), [(CLIENT, "abp-client"), (LOADTEST, "abp-loadtest")])
def test_client_side_images_are_slim_debian_with_one_binary_and_no_onnx_runtime(path: Path, binary: str) -> None:
    df = dockerfile.parse(path)
    assert [s.name for s in df.stages] == ["builder", "runtime"]
    rt = df.stage("runtime")
    assert re.fullmatch(r"debian:\w+-slim", df.expand(rt.base))
    assert "onnxruntime" not in path.read_text().split("FROM ${RUNTIME_IMAGE}")[1]
    assert copies(rt) == [("builder", [f"/out/{binary}"], f"/usr/local/bin/{binary}")]
    [user] = rt.all("USER")
    assert user.rest == f"{UID}:{UID}"
    [entry] = rt.all("ENTRYPOINT")
    assert entry.words() == [f"/usr/local/bin/{binary}"]
    [workdir] = rt.all("WORKDIR")
    # The working directory exists and belongs to the user (created in RUN, not by WORKDIR as root).
    assert f"install -d -o {UID} -g {UID} -m 0750 {workdir.rest}" in run_text(rt, df)


def test_dockerignore_keeps_the_workspace_and_drops_the_heavy_paths() -> None:
    patterns = dockerfile.dockerignore_patterns(IGNORE)
    for heavy in ("target", ".git", ".cache", "train/.venv", "target/release/abp-server", "x/__pycache__"):
        assert dockerfile.ignored(heavy, patterns), heavy
    # cargo needs every workspace member's sources, the lockfile, and the COPYed model.
    members = contract.workspace()["workspace"]["members"]
    assert members  # the check below must not pass on an empty list
    for keep in ["Cargo.toml", "Cargo.lock", "models/oracle/policy.json", *members]:
        assert (REPO / keep).exists(), keep
        assert not dockerfile.ignored(keep, patterns), keep
    for src in (REPO / m for m in members):
        for f in src.rglob("*.rs"):
            assert not dockerfile.ignored(str(f.relative_to(REPO)), patterns), f


def test_context_copies_name_existing_paths(server: dockerfile.Dockerfile) -> None:
    for s in server.stages:
        for src, paths, _ in copies(s):
            if src is None:
                for p in paths:
                    assert (REPO / p).exists(), p

