"""Static checks of the prebuilt-binary images (deploy/docker/prebuilt/, built by `make images` through
scripts/images.sh) and a behavioural test of their health-check script against hostile HTTP peers.
`make image-check` runs the images on a real engine; these checks run without one."""

from __future__ import annotations

import re
import socket
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest

import contract
import dockerfile

REPO = contract.REPO
PREBUILT = REPO / "deploy" / "docker" / "prebuilt"
SCRIPT = REPO / "scripts" / "images.sh"
HEALTH = PREBUILT / "abp-health"
UID = "10001"
BINARIES = {"server": "abp-server", "client": "abp-client", "loadtest": "abp-loadtest"}


def parse(name: str) -> tuple[dockerfile.Dockerfile, dockerfile.Stage]:
    df = dockerfile.parse(PREBUILT / f"{name}.Dockerfile")
    assert [s.name for s in df.stages] == ["runtime"]
    return df, df.stages[0]


def context_files(name: str) -> set[str]:
    """Basenames scripts/images.sh puts in NAME's build context (its `build_one NAME ...` call)."""
    text = re.sub(r"\\\n\s*", " ", SCRIPT.read_text(encoding="utf-8"))
    [call] = re.findall(rf"^\s*build_one {name} (.*)$", text, re.M)
    words = call.split()[2:]  # after TAG and BASE
    return {re.sub(r".*/", "", w.strip('"')) for w in words}


@pytest.mark.parametrize("name", sorted(BINARIES))
def test_prebuilt_image_is_debian_non_root_labelled(name: str) -> None:
    df, rt = parse(name)
    assert rt.base == "${BASE}"
    assert df.args["BASE"] == "debian:bookworm-slim"
    [user] = rt.all("USER")
    assert user.rest == f"{UID}:{UID}"
    [entry] = rt.all("ENTRYPOINT")
    assert entry.words() == [f"/usr/local/bin/{BINARIES[name]}"]
    labels = " ".join(i.rest for i in rt.all("LABEL"))
    assert f'org.opencontainers.image.title="{BINARIES[name]}"' in labels
    for key in ("version", "revision", "licenses"):
        assert f"org.opencontainers.image.{key}=" in labels
    assert 'licenses="' + contract.workspace()["workspace"]["package"]["license"] + '"' in labels


@pytest.mark.parametrize("name", sorted(BINARIES))
def test_every_copy_source_is_in_the_context_the_script_makes(name: str) -> None:
    df, rt = parse(name)
    sources = set()
    for ins in rt.all("COPY"):
        words = ins.rest.split()
        assert not ins.flags(), f"{name}: COPY with flags {ins.rest}"
        sources.update(re.sub(r"/.*", "", df.expand(w).replace("${ORT_VERSION}", contract.makefile_ort_version()))
                       for w in words[:-1])
    ort = f"libonnxruntime.so.{contract.makefile_ort_version()}"
    expected = {
        "server": {"abp-server", ort, "abp-health", "models"},
        "client": {"abp-client"},
        "loadtest": {"abp-loadtest"},
    }[name]
    assert sources == expected
    # The script's context for it: the same files (models/oracle keeps its relative path, the library is $ORT_LIB).
    script_files = context_files(name)
    if name == "server":
        assert script_files == {"abp-server", "$ORT_LIB", "abp-health", "oracle"}
    else:
        assert script_files == {BINARIES[name]}


def test_server_image_ort_ports_health_and_command() -> None:
    df, rt = parse("server")
    assert rt.all("ARG")[0].rest == f"ORT_VERSION={contract.makefile_ort_version()}"
    assert contract.makefile_ort_version() == contract.runtime_ort_version()
    envs = {}
    for ins in rt.all("ENV"):
        for w in ins.words():
            k, _, v = w.partition("=")
            envs[k] = v
    assert envs["ORT_DYLIB_PATH"] == "/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION}"
    grpc, metrics = contract.server_default_ports()
    assert envs["ABP_METRICS_PORT"] == str(metrics)
    [expose] = rt.all("EXPOSE")
    assert expose.rest.split() == [str(grpc), str(metrics)]
    [hc] = rt.all("HEALTHCHECK")
    assert hc.rest.endswith('CMD ["/usr/local/bin/abp-health"]')
    [cmd] = rt.all("CMD")
    words = cmd.words()
    assert set(contract.flags_in(words)) <= contract.server_flags()
    assert words[words.index("--listen") + 1] == f"0.0.0.0:{grpc}"
    assert words[words.index("--metrics") + 1] == f"0.0.0.0:{metrics}"
    assert (REPO / "models" / "oracle" / "policy.json").is_file()


def test_client_side_images_carry_no_onnx_runtime() -> None:
    for name in ("client", "loadtest"):
        assert "onnxruntime" not in (PREBUILT / f"{name}.Dockerfile").read_text(encoding="utf-8").lower()


# ---- abp-health against hostile peers ------------------------------------------------------------------


def serve_once(reply: bytes | None) -> Iterator[int]:
    """A one-connection TCP peer on 127.0.0.1: reads the request up to its blank line (as an HTTP server
    does; bash writes it a line at a time), then sends `reply` and hangs up (None: says nothing and holds
    the connection open for 5 s). Yields its port."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]

    def run() -> None:
        conn, _ = srv.accept()
        with conn:
            request = b""
            while b"\r\n\r\n" not in request and len(request) < 4096:
                chunk = conn.recv(4096)
                if not chunk:
                    break
                request += chunk
            if reply is None:
                time.sleep(5)
            else:
                conn.sendall(reply)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        yield port
    finally:
        srv.close()


def health(port: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(HEALTH)], env={"ABP_METRICS_PORT": str(port), "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=10, check=False,
    )


@pytest.mark.parametrize(
    ("reply", "code", "message"),
    [
        (b"HTTP/1.1 200 OK\r\ncontent-type: text/plain\r\n\r\nabp_build_info 1\n", 0, ""),
        (b"HTTP/1.0 200 OK\r\n\r\n", 0, ""),
        (b"HTTP/1.1 503 Service Unavailable\r\n\r\n", 1, "abp-health: /metrics answered 'HTTP/1.1 503 Service Unavailable'\n"),
        (b"SSH-2.0-OpenSSH_9.2\r\n", 1, "abp-health: /metrics answered 'SSH-2.0-OpenSSH_9.2'\n"),
        (b"HTTP/1.1 2000 OK\r\n\r\n", 1, "abp-health: /metrics answered 'HTTP/1.1 2000 OK'\n"),
        (b"", 1, None),
        (None, 1, None),
    ],
)
def test_health_script_accepts_only_a_200(reply: bytes | None, code: int, message: str | None) -> None:
    start = time.monotonic()
    for port in serve_once(reply):
        r = health(port)
    assert r.returncode == code, r.stdout + r.stderr
    if message is not None:
        assert r.stdout == message
    else:
        assert r.stdout.startswith("abp-health: no answer from 127.0.0.1:"), r.stdout
    assert time.monotonic() - start < 4.5  # the 2 s read bound, not the silent peer's 5 s


def test_health_script_fails_in_one_line_with_no_listener() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    r = health(port)
    assert r.returncode == 1
    assert r.stdout == f"abp-health: nothing listens on 127.0.0.1:{port}\n"
