# syntax=docker/dockerfile:1.7
# abp-loadtest container image: many mock robots in one process against policy servers (throughput,
# latency, failover, capacity search). Build from the repository root, which is the build context:
#
#   docker build -f deploy/docker/loadtest.Dockerfile -t abp-loadtest .
#   docker run --rm abp-loadtest --server http://gpu-host:50051 --robots 64 --duration 30
#
# Like the client it runs no model, so the image carries no ONNX Runtime: a slim Debian runtime with one
# binary. It is a separate image so that the robot's image holds only the edge runtime.

ARG RUST_IMAGE=rust:1.92-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS builder
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p abp-loadtest --bin abp-loadtest \
 && install -D -m 0755 target/release/abp-loadtest /out/abp-loadtest

FROM ${RUNTIME_IMAGE} AS runtime
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/abp
COPY --from=builder /out/abp-loadtest /usr/local/bin/abp-loadtest
ENV RUST_LOG=info
USER 10001:10001
# The JSON report goes here (mount a volume to keep it).
WORKDIR /var/lib/abp
ENTRYPOINT ["/usr/local/bin/abp-loadtest"]
CMD ["--help"]
