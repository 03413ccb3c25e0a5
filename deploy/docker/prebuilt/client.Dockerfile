# abp-client runtime image from the binary already built on the host (`make images`, scripts/images.sh).
# The build context is a temporary directory holding only `abp-client`. BASE as in server.Dockerfile here.
# The client runs no model, so the image carries no ONNX Runtime. Reports go to /var/lib/abp (mount it:
# the root filesystem is meant to run read-only).
ARG BASE=debian:bookworm-slim
FROM ${BASE} AS runtime
ARG VERSION=0.0.0
ARG REVISION=unknown
LABEL org.opencontainers.image.title="abp-client" \
      org.opencontainers.image.description="ABPolicy robot-side runtime (control loop, policy link, drivers)" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/abp
COPY abp-client /usr/local/bin/abp-client
ENV RUST_LOG=info
USER 10001:10001
WORKDIR /var/lib/abp
# The client is a process of its robot, not a service: liveness is its own exit status and report.
HEALTHCHECK NONE
ENTRYPOINT ["/usr/local/bin/abp-client"]
CMD ["--help"]
