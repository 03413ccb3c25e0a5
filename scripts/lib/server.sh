# Sourced by scripts/demo.sh and scripts/paper.sh: build the release abp-server and abp-sim, start
# abp-server processes on loopback (port 0: the OS picks a free port, the server prints the one it bound
# once its gRPC health reports SERVING) and stop them all on exit.
#
#   source scripts/lib/server.sh
#   build_release demo                                 # checks ORT_DYLIB_PATH, cargo build --release
#   trap stop_servers EXIT
#   start_server models/turntable "$OUT/server.log"   # sets SERVER_ADDR (host:port)

# build_release NAME: refuses to go on without the ONNX Runtime library (`make NAME` provides it), then
# builds the release abp-server and abp-sim with $CARGO (default cargo) in the current directory.
build_release() {
    local name="$1"
    if [[ -z "${ORT_DYLIB_PATH:-}" || ! -f "${ORT_DYLIB_PATH}" ]]; then
        echo "$name: ORT_DYLIB_PATH must name the ONNX Runtime library (run through 'make $name')" >&2
        exit 1
    fi
    echo "$name: building abp-server and abp-sim (release)"
    "${CARGO:-cargo}" build --release --quiet -p abp-server -p abp-sim
}

# Bounded wait for each server: SERVER_STARTUP_POLLS x 0.1 s.
SERVER_STARTUP_POLLS=300
SERVER_GRPC_LINE="abp-server: grpc listening on "
SERVER_PIDS=()
SERVER_ADDR=""

stop_servers() {
    local pid
    for pid in "${SERVER_PIDS[@]}"; do
        if kill -0 "$pid" 2>/dev/null; then
            kill -TERM "$pid" 2>/dev/null || true
            wait "$pid" 2>/dev/null || true
        fi
    done
    SERVER_PIDS=()
}

# start_server MODEL_DIR LOG_FILE: starts target/release/abp-server on MODEL_DIR and waits until it
# serves; sets SERVER_ADDR. Exits the script with the server's log if it fails to start.
start_server() {
    local model="$1" log="$2" pid i
    # A server that requires an explicit transport choice gets --plaintext (loopback only).
    local transport=()
    if target/release/abp-server --help 2>/dev/null | grep -q -- '--plaintext'; then
        transport=(--plaintext)
    fi
    # The log exists before the server does, so the first poll below never races its creation.
    : >"$log"
    target/release/abp-server --model "$model" --listen 127.0.0.1:0 --metrics 127.0.0.1:0 "${transport[@]}" \
        >>"$log" 2>&1 &
    pid=$!
    SERVER_PIDS+=("$pid")
    SERVER_ADDR=""
    for ((i = 0; i < SERVER_STARTUP_POLLS; i++)); do
        SERVER_ADDR="$(sed -n "s/^${SERVER_GRPC_LINE}//p" "$log" | head -n 1)"
        [[ -n "$SERVER_ADDR" ]] && return 0
        if ! kill -0 "$pid" 2>/dev/null; then
            echo "abp-server on $model exited during start-up:" >&2
            cat "$log" >&2
            exit 1
        fi
        sleep 0.1
    done
    echo "abp-server on $model did not report SERVING within $((SERVER_STARTUP_POLLS / 10)) s:" >&2
    cat "$log" >&2
    exit 1
}
