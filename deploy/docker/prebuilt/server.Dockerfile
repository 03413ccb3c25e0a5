# abp-server runtime image from binaries already built on the host (`make images`, scripts/images.sh):
# no Rust, wheel or Go stage, so it builds with no registry and no network. The build context is a
# temporary directory that scripts/images.sh fills with exactly what this file copies:
#   abp-server, libonnxruntime.so.<ORT_VERSION>, abp-health, models/oracle/
# BASE is a Debian bookworm image: `debian:bookworm-slim` where a registry is reachable, else the
# `abp-base:bookworm` image scripts/images.sh makes from Debian's packages (mmdebstrap, docker import).
# The source-built images are ../server.Dockerfile (`cpu`, `gpu`); this one is CPU only, like `cpu`.
ARG BASE=debian:bookworm-slim
FROM ${BASE} AS runtime
ARG ORT_VERSION=1.31.1
ARG VERSION=0.0.0
ARG REVISION=unknown
LABEL org.opencontainers.image.title="abp-server" \
      org.opencontainers.image.description="ABPolicy policy server (gRPC), CPU, ONNX Runtime ${ORT_VERSION}" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.abpolicy.onnxruntime="${ORT_VERSION}"
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp
COPY libonnxruntime.so.${ORT_VERSION} /opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION}
COPY abp-health /usr/local/bin/abp-health
COPY abp-server /usr/local/bin/abp-server
# The oracle package ships in the image for smoke tests; real packages are mounted over /models.
COPY models/oracle /models/oracle
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION} \
    RUST_LOG=info,ort=warn \
    ABP_METRICS_PORT=9464
USER 10001:10001
EXPOSE 50051 9464
# No grpc_health_probe here (it is built from a Go module, and no module proxy is reachable offline):
# abp-health asks the metrics endpoint for a 200 with bash alone. gRPC health is checked from outside.
HEALTHCHECK --interval=5s --timeout=3s --start-period=30s --retries=3 CMD ["/usr/local/bin/abp-health"]
ENTRYPOINT ["/usr/local/bin/abp-server"]
CMD ["--model", "/models/oracle", "--device", "cpu", "--listen", "0.0.0.0:50051", "--metrics", "0.0.0.0:9464", "--plaintext"]
