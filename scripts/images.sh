#!/usr/bin/env bash
# Runtime container images from the binaries this build already made, and their check on a real engine.
#
#   scripts/images.sh build   # `make images`: abp-server:cpu, abp-client:latest, abp-loadtest:latest
#   scripts/images.sh check   # `make image-check`: server + sim client on a Docker network, drain on stop
#
# build: the base is $BASE when set; else debian:bookworm-slim if the engine has it or can pull it; else
# abp-base:bookworm, made once from Debian's packages (mmdebstrap --variant=minbase, docker import) and
# reused. Each image is built from deploy/docker/prebuilt/<name>.Dockerfile in a temporary context that
# holds only the files that image copies. The CUDA image (deploy/docker/server.Dockerfile, target gpu)
# compiles from source on registry images: it is built only when its base is reachable, else one line says so.
# check: see check() below. Every container, network and compose project it makes is removed on exit.
#
# Environment: BIN_DIR (target/release), ORT_LIB (the Makefile's ORT_DYLIB_PATH), PY (a Python with grpcio,
# train/.venv), DOCKER (docker), BASE, STRIP_DEBUG (1), CHECK_SECONDS (10), STOP_GRACE_S (40).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ORT_VERSION="$(sed -n 's/^ORT_VERSION *:= *//p' "$ROOT/Makefile")"
BIN_DIR="${BIN_DIR:-$ROOT/target/release}"
ORT_LIB="${ORT_LIB:-${ORT_DYLIB_PATH:-$ROOT/.cache/onnxruntime-$ORT_VERSION/libonnxruntime.so.$ORT_VERSION}}"
PY="${PY:-$ROOT/train/.venv/bin/python}"
DOCKER="${DOCKER:-docker}"
LOCAL_BASE=abp-base:bookworm
REGISTRY_BASE=debian:bookworm-slim
SERVER_IMAGE=abp-server:cpu
CLIENT_IMAGE=abp-client:latest
LOADTEST_IMAGE=abp-loadtest:latest
CHECK_SECONDS="${CHECK_SECONDS:-10}"
STOP_GRACE_S="${STOP_GRACE_S:-40}"

die() { echo "images: $*" >&2; exit 1; }

# engine: fails in one line unless a Docker engine answers.
engine() {
    "$DOCKER" info >/dev/null 2>&1 || die "no Docker engine answers on ${DOCKER_HOST:-/var/run/docker.sock}: start dockerd"
}

# mb IMAGE: the image's size in MB (10^6 bytes, as `docker images` prints it).
mb() { "$DOCKER" image inspect -f '{{.Size}}' "$1" | awk '{printf "%.1f", $1 / 1e6}'; }

# pullable IMAGE: true when the engine has IMAGE or pulls it within 60 s.
pullable() {
    "$DOCKER" image inspect "$1" >/dev/null 2>&1 && return 0
    timeout 60 "$DOCKER" pull -q "$1" >/dev/null 2>&1
}

# base_image: prints the base to build on (see the header), making abp-base:bookworm if it must.
base_image() {
    if [[ -n "${BASE:-}" ]]; then echo "$BASE"; return; fi
    if pullable "$REGISTRY_BASE"; then echo "$REGISTRY_BASE"; return; fi
    if ! "$DOCKER" image inspect "$LOCAL_BASE" >/dev/null 2>&1; then
        command -v mmdebstrap >/dev/null || die "no registry base and no mmdebstrap to make $LOCAL_BASE (apt-get install mmdebstrap)"
        local tar start
        tar="$(mktemp -d)/base.tar"
        start=$SECONDS
        echo "images: $REGISTRY_BASE is not reachable; making $LOCAL_BASE from Debian packages (mmdebstrap minbase)" >&2
        # No man pages, docs, locales: nothing in the images reads them.
        mmdebstrap --quiet --variant=minbase --mode=root \
            --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/doc/*' \
            --dpkgopt='path-exclude=/usr/share/locale/*' --dpkgopt='path-exclude=/usr/share/info/*' \
            bookworm "$tar" >&2 || die "mmdebstrap of Debian bookworm failed (is a Debian mirror reachable?)"
        "$DOCKER" import --change 'CMD ["/bin/bash"]' \
            --change 'LABEL org.opencontainers.image.description="Debian bookworm minbase, mmdebstrap"' \
            "$tar" "$LOCAL_BASE" >/dev/null || die "docker import of the base failed"
        rm -rf "$(dirname "$tar")"
        echo "images: $LOCAL_BASE made in $((SECONDS - start)) s, $(mb "$LOCAL_BASE") MB" >&2
    fi
    echo "$LOCAL_BASE"
}

# build_one NAME TAG BASE FILE...: builds deploy/docker/prebuilt/NAME.Dockerfile as TAG in a fresh
# context holding only FILEs (each a path; a directory under the repository keeps its relative path).
build_one() {
    local name="$1" tag="$2" base="$3" ctx start f old
    shift 3
    ctx="$(mktemp -d)"
    for f in "$@"; do
        if [[ -d "$f" ]]; then
            mkdir -p "$ctx/$(dirname "${f#"$ROOT"/}")" && cp -r "$f" "$ctx/${f#"$ROOT"/}"
        else
            cp "$f" "$ctx/"
        fi
    done
    # The release profile keeps debug info (debug = 1, for profiling): 80-110 MB a binary. The image gets a
    # copy without it (symbols stay, so backtraces still name functions); STRIP_DEBUG=0 keeps it.
    if [[ "${STRIP_DEBUG:-1}" == 1 ]]; then
        for f in "$ctx"/abp-server "$ctx"/abp-client "$ctx"/abp-loadtest; do
            [[ -x "$f" ]] || continue
            command -v strip >/dev/null || die "strip (binutils) is missing; install it or set STRIP_DEBUG=0"
            strip --strip-debug "$f" || die "strip --strip-debug of $(basename "$f") failed"
        done
    fi
    cp "$ROOT/deploy/docker/prebuilt/$name.Dockerfile" "$ctx/Dockerfile"
    old="$("$DOCKER" image inspect -f '{{.Id}}' "$tag" 2>/dev/null || true)"
    start=$SECONDS
    # The classic builder: BuildKit would fetch the dockerfile frontend or base metadata from a registry.
    # (Its deprecation notice goes to the log, which is shown only when the build fails.)
    DOCKER_BUILDKIT=0 "$DOCKER" build -q -t "$tag" --build-arg "BASE=$base" \
        --build-arg "VERSION=$VERSION" --build-arg "REVISION=$REVISION" --build-arg "ORT_VERSION=$ORT_VERSION" \
        "$ctx" >"$ctx.log" 2>&1 || { cat "$ctx.log" >&2; rm -rf "$ctx" "$ctx.log"; die "docker build of $tag failed"; }
    echo "images: $tag built in $((SECONDS - start)) s on $base: $(mb "$tag") MB (context $(du -sm "$ctx" | cut -f1) MB)"
    rm -rf "$ctx" "$ctx.log"
    # A rebuild leaves the previous image untagged: remove it (it stays if a container still uses it).
    if [[ -n "$old" && "$old" != "$("$DOCKER" image inspect -f '{{.Id}}' "$tag")" ]]; then
        "$DOCKER" rmi "$old" >/dev/null 2>&1 || true
    fi
}

build() {
    local b base cuda
    for b in abp-server abp-client abp-loadtest; do
        [[ -x "$BIN_DIR/$b" ]] || die "$BIN_DIR/$b is missing: build it first (cargo build --release -p $b) or set BIN_DIR"
    done
    [[ -f "$ORT_LIB" ]] || die "ONNX Runtime library $ORT_LIB is missing (make ort)"
    engine
    [[ "$(basename "$ORT_LIB")" == "libonnxruntime.so.$ORT_VERSION" ]] || die "$ORT_LIB is not libonnxruntime.so.$ORT_VERSION"
    VERSION="$("$BIN_DIR/abp-server" --version | awk '{print $2}')"
    REVISION="$(git -C "$ROOT" describe --always --dirty --abbrev=12 2>/dev/null || echo unknown)"
    base="$(base_image)"
    build_one server "$SERVER_IMAGE" "$base" "$BIN_DIR/abp-server" "$ORT_LIB" \
        "$ROOT/deploy/docker/prebuilt/abp-health" "$ROOT/models/oracle"
    build_one client "$CLIENT_IMAGE" "$base" "$BIN_DIR/abp-client"
    build_one loadtest "$LOADTEST_IMAGE" "$base" "$BIN_DIR/abp-loadtest"
    cuda="$(sed -n 's/^ARG CUDA_IMAGE=//p' "$ROOT/deploy/docker/server.Dockerfile")"
    if pullable "$cuda"; then
        DOCKER_BUILDKIT=1 "$DOCKER" build -q -f "$ROOT/deploy/docker/server.Dockerfile" --target gpu \
            -t abp-server:gpu "$ROOT" >/dev/null || die "docker build of abp-server:gpu failed"
        echo "images: abp-server:gpu built: $(mb abp-server:gpu) MB"
    else
        echo "images: abp-server:gpu not built: its base $cuda is not reachable from this engine"
    fi
}

# ---- check ------------------------------------------------------------------------------------------
RUN_ID="abp-imgcheck-$$"
NET="$RUN_ID-net"
SERVER="$RUN_ID-server"
WORK=""
cleanup() {
    local c
    for c in "$RUN_ID-client" "$RUN_ID-drain" "$SERVER"; do
        "$DOCKER" rm -f "$c" >/dev/null 2>&1 || true
    done
    "$DOCKER" network rm "$NET" >/dev/null 2>&1 || true
    if [[ -n "$WORK" ]]; then rm -rf "$WORK"; fi
}

# host_port CONTAINER_PORT: the 127.0.0.1 port the server's CONTAINER_PORT/tcp is published on.
host_port() { "$DOCKER" port "$SERVER" "$1/tcp" | sed -n '0,/^127\.0\.0\.1:/s/^127\.0\.0\.1://p'; }

# grpc_health ADDR SERVICE: prints the status grpc.health.v1.Health/Check answers (raw protobuf bytes,
# so only grpcio is needed: request field 1 = service name; response field 1 = status, 1 = SERVING).
grpc_health() {
    "$PY" - "$1" "$2" <<'PYEOF'
import sys
import grpc
addr, service = sys.argv[1], sys.argv[2].encode()
names = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}
with grpc.insecure_channel(addr) as ch:
    check = ch.unary_unary("/grpc.health.v1.Health/Check")
    reply = check(b"\x0a" + bytes([len(service)]) + service if service else b"", timeout=5)
print(names.get(reply[1], reply.hex()) if reply[:1] == b"\x08" else "UNKNOWN")
PYEOF
}

# report_field FILE KEY: one top-level number of a client report.
report_field() { "$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])' "$1" "$2"; }

# client_run NAME DURATION REPORT [docker run flags...]: the sim arm with replayed camera frames against
# the server by its name on the network, locked down as the server is.
client_args() {
    echo --network "$NET" --read-only --cap-drop ALL --security-opt no-new-privileges \
        -v "$WORK/cams:/cams:ro" -v "$WORK/reports:/var/lib/abp"
}
client_cmd() {
    echo run --server "http://$SERVER:50051" --robot sim --realtime-priority 0 \
        --camera front=replay:/cams/front --camera side=replay:/cams/side --duration "$1" --report "/var/lib/abp/$2"
}

# compose_note: deploy/compose.yaml needs Compose v2 (top-level `name`, secrets from `environment`,
# `depends_on.required`); Debian bookworm packages only Compose v1.29, which rejects the file. Says so.
compose_note() {
    if "$DOCKER" compose version >/dev/null 2>&1; then
        echo "check: compose NOT run: Compose v2 is here, but this script does not drive it yet"
    else
        echo "check: compose NOT run: no Compose v2 (bookworm has only docker-compose 1.29, which rejects deploy/compose.yaml)"
    fi
}

check() {
    local i state grpc_port metrics_port status ticks starved start stop_s code breaks
    engine
    for i in "$SERVER_IMAGE" "$CLIENT_IMAGE" "$LOADTEST_IMAGE"; do
        "$DOCKER" image inspect "$i" >/dev/null 2>&1 || die "image $i is missing: run make images first"
    done
    "$PY" -c 'import grpc' 2>/dev/null || die "$PY has no grpcio (make venv)"
    # The load tester's image starts, read-only, at the version of $BIN_DIR's binary (when that is there).
    i="$("$DOCKER" run --rm --read-only --cap-drop ALL "$LOADTEST_IMAGE" --version)" || die "the $LOADTEST_IMAGE container failed"
    [[ "$i" == "$("$BIN_DIR/abp-loadtest" --version 2>/dev/null || echo "$i")" ]] || die "$LOADTEST_IMAGE is '$i', $BIN_DIR/abp-loadtest is another version"
    echo "check: $LOADTEST_IMAGE runs read-only: $i"
    trap cleanup EXIT
    trap 'exit 130' INT TERM
    WORK="$(mktemp -d)"
    # The vision model sees two cameras; abp-client cannot render the simulator's, so it replays the
    # package's own parity frames (96x96 PNG) as its cameras, looped.
    mkdir -p "$WORK/cams/front" "$WORK/cams/side" "$WORK/reports"
    cp "$ROOT"/models/turntable-vision/parity_images/*.front.png "$WORK/cams/front/"
    cp "$ROOT"/models/turntable-vision/parity_images/*.side.png "$WORK/cams/side/"
    chmod -R a+rX "$WORK/cams" && chown 10001:10001 "$WORK/reports"

    "$DOCKER" network create "$NET" >/dev/null || die "docker network create $NET failed"
    "$DOCKER" run -d --name "$SERVER" --network "$NET" --read-only --tmpfs /tmp --cap-drop ALL \
        --security-opt no-new-privileges -p 127.0.0.1::50051 -p 127.0.0.1::9464 \
        -v "$ROOT/models/turntable-vision:/models/turntable-vision:ro" "$SERVER_IMAGE" \
        --model /models/turntable-vision --device cpu --listen 0.0.0.0:50051 --metrics 0.0.0.0:9464 \
        --plaintext >/dev/null || die "docker run of the server failed"
    for ((i = 0; i < 120; i++)); do
        state="$("$DOCKER" inspect -f '{{.State.Status}} {{.State.Health.Status}}' "$SERVER")"
        [[ "$state" == "running healthy" ]] && break
        [[ "$state" == running* ]] || { "$DOCKER" logs "$SERVER" >&2; die "server container is $state"; }
        sleep 0.5
    done
    [[ "$state" == "running healthy" ]] || { "$DOCKER" logs "$SERVER" >&2; die "server not healthy within 60 s ($state)"; }
    [[ "$("$DOCKER" inspect -f '{{.HostConfig.ReadonlyRootfs}} {{.Config.User}}' "$SERVER")" == "true 10001:10001" ]] \
        || die "the server container is not read-only as uid 10001"
    echo "check: server healthy (its HEALTHCHECK) after $(awk "BEGIN{print $i*0.5}") s, read-only root, uid 10001"

    grpc_port="$(host_port 50051)" metrics_port="$(host_port 9464)"
    [[ -n "$grpc_port" && -n "$metrics_port" ]] || die "server ports are not published on 127.0.0.1"
    # To a file first: `curl | grep -q` under pipefail fails whenever grep stops reading early.
    curl -fsS -o "$WORK/metrics.txt" "http://127.0.0.1:$metrics_port/metrics" \
        || die "GET /metrics on 127.0.0.1:$metrics_port failed"
    grep -q '^abp_build_info{binary="abp-server"' "$WORK/metrics.txt" \
        || die "/metrics on 127.0.0.1:$metrics_port does not answer abp_build_info"
    for i in "" abpolicy.v1.PolicyService; do
        status="$(grpc_health "127.0.0.1:$grpc_port" "$i")" || die "gRPC health of '$i' on 127.0.0.1:$grpc_port failed"
        [[ "$status" == SERVING ]] || die "gRPC health of '$i' is $status, not SERVING"
    done
    echo "check: from the host: /metrics on 127.0.0.1:$metrics_port, gRPC health SERVING on 127.0.0.1:$grpc_port"

    # shellcheck disable=SC2046 # word splitting of the flag lists is meant
    "$DOCKER" run --rm --name "$RUN_ID-client" $(client_args) "$CLIENT_IMAGE" $(client_cmd "$CHECK_SECONDS" run.json) \
        >"$WORK/client.log" 2>&1 || { cat "$WORK/client.log" >&2; die "the client container failed"; }
    ticks="$(report_field "$WORK/reports/run.json" ticks)"
    starved="$(report_field "$WORK/reports/run.json" starved_ticks)"
    echo "check: client ${CHECK_SECONDS} s over network $NET: $ticks ticks, $starved starved," \
        "round trip p50 $("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["round_trip_ms"]["p50"])' "$WORK/reports/run.json") ms"
    [[ "$starved" == 0 ]] || die "the client starved $starved ticks"
    (( ticks >= CHECK_SECONDS * 30 - 3 )) || die "the client ran $ticks ticks, not about $((CHECK_SECONDS * 30))"

    # Drain: a client streams while the server is stopped; the server must end within the grace period
    # with exit status 0, and the client must see its stream end.
    # shellcheck disable=SC2046
    "$DOCKER" run -d --name "$RUN_ID-drain" $(client_args) "$CLIENT_IMAGE" $(client_cmd 8 drain.json) >/dev/null \
        || die "docker run of the draining client failed"
    sleep 3
    start="$(date +%s.%N)"
    "$DOCKER" stop -t "$STOP_GRACE_S" "$SERVER" >/dev/null || die "docker stop of the server failed"
    stop_s="$(awk "BEGIN{printf \"%.2f\", $(date +%s.%N) - $start}")"
    code="$("$DOCKER" inspect -f '{{.State.ExitCode}}' "$SERVER")"
    "$DOCKER" logs "$SERVER" >"$WORK/server.log" 2>&1
    echo "check: docker stop: server exited $code after $stop_s s (grace $STOP_GRACE_S s); log: $(grep -c 'draining' "$WORK/server.log") drain line(s)"
    [[ "$code" == 0 ]] || { tail -20 "$WORK/server.log" >&2; die "the server exited $code on docker stop"; }
    awk "BEGIN{exit !($stop_s < $STOP_GRACE_S)}" || die "the server took $stop_s s, the whole grace period (killed)"
    grep -q 'draining' "$WORK/server.log" || die "the server log has no drain line"
    code="$("$DOCKER" wait "$RUN_ID-drain")"
    "$DOCKER" logs "$RUN_ID-drain" >"$WORK/drain.log" 2>&1
    [[ -f "$WORK/reports/drain.json" ]] || { tail -20 "$WORK/drain.log" >&2; die "the draining client wrote no report (exit $code)"; }
    breaks="$(report_field "$WORK/reports/drain.json" stream_breaks)"
    echo "check: the client saw the drain: exit $code, stream breaks $breaks, reconnects $(report_field "$WORK/reports/drain.json" reconnects)," \
        "connect failures $(report_field "$WORK/reports/drain.json" connect_failures)"
    (( breaks >= 1 )) || { tail -20 "$WORK/drain.log" >&2; die "the client saw no stream break when the server drained"; }
    echo "check: the client's first line on it: $(grep -m 1 -iE 'break|unavailable|drain' "$WORK/drain.log" | cut -c1-200)"
    compose_note
    echo "check: images passed"
}

case "${1:-}" in
    build) build ;;
    check) check ;;
    *) echo "usage: scripts/images.sh build|check" >&2; exit 2 ;;
esac
