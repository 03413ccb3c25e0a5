# syntax=docker/dockerfile:1.7
# abp-client container image: the edge client alone (the load generator is loadtest.Dockerfile).
# Build from the repository root, which is the build context:
#
#   docker build -f deploy/docker/client.Dockerfile -t abp-client .
#
# The client runs no model, so the image carries no ONNX Runtime: a slim Debian runtime with one binary.
# On a robot PC prefer the systemd unit (deploy/systemd/abp-client.service). If the client must run in a
# container against a real arm, it needs the host's network namespace (CAN interfaces are network devices
# of the host), a real-time priority limit and CAP_SYS_NICE:
#   docker run --network host --cap-add SYS_NICE --ulimit rtprio=80 --ulimit memlock=-1 abp-client \
#     run --server https://gpu-host:50051 --robot piper --can can0 --config /etc/abp/client.toml

ARG RUST_IMAGE=rust:1.92-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS builder
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p abp-client --bin abp-client \
 && install -D -m 0755 target/release/abp-client /out/abp-client

FROM ${RUNTIME_IMAGE} AS runtime
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/abp
COPY --from=builder /out/abp-client /usr/local/bin/abp-client
ENV RUST_LOG=info
USER 10001:10001
# Reports and CSV recordings go here (mount a volume to keep them).
WORKDIR /var/lib/abp
ENTRYPOINT ["/usr/local/bin/abp-client"]
CMD ["--help"]
