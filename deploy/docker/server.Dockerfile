# syntax=docker/dockerfile:1.7
# abp-server container image (linux/amd64). Build from the repository root, which is the build context:
#
#   docker build -f deploy/docker/server.Dockerfile -t abp-server:gpu .              # CUDA (default target)
#   docker build -f deploy/docker/server.Dockerfile --target cpu -t abp-server:cpu . # CPU only, small
#
# Stages: `builder` compiles abp-server (release); `ort-gpu` / `ort-cpu` unpack the ONNX Runtime shared
# libraries from the official PyPI wheels, pinned by version and sha256 (the same way `make ort` does, no
# other download); `health-probe` builds grpc_health_probe (abp-server has no health-check subcommand) for
# the Docker HEALTHCHECK. `cpu` and `gpu` are the runtime images; `gpu` is last, so it is the default.
#
# The onnxruntime-gpu 1.31.1 wheel is built against CUDA 13 and cuDNN 9 (its metadata asks for
# nvidia-cuda-runtime~=13.0 and nvidia-cudnn-cu13~=9.0; libonnxruntime_providers_cuda.so needs
# libcublas.so.13 and libcudart.so.13), hence the CUDA 13 base: the host needs an NVIDIA driver >= 580.
# TensorRT is not in the image (libnvinfer is not part of the CUDA base), so keep `tensorrt = false`:
# the server refuses to start rather than fall back when TensorRT cannot be registered.

ARG RUST_IMAGE=rust:1.92-bookworm
ARG PYTHON_IMAGE=python:3.12-slim-bookworm
ARG GO_IMAGE=golang:1.26-bookworm
ARG CUDA_IMAGE=nvidia/cuda:13.0.2-cudnn-runtime-ubuntu24.04
ARG CPU_IMAGE=debian:bookworm-slim
ARG ORT_VERSION=1.31.1
ARG ORT_GPU_SHA256=e26c475fe361b2015f45b4b824bd13f0bb20204e59b62814e6f0acd5f3d491a6
ARG ORT_CPU_SHA256=5752bd508126ae7c49894d3b9d2e83f0c3d487319246d04c444b393308d7ad7f
ARG GRPC_HEALTH_PROBE_VERSION=v0.4.63

# ---- build abp-server ---------------------------------------------------------------------------------
FROM ${RUST_IMAGE} AS builder
WORKDIR /src
# The whole workspace: cargo needs every member's manifest even to build one package (.dockerignore
# keeps target/, .cache/, the venv and git out of the context).
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p abp-server --bin abp-server \
 && install -D -m 0755 target/release/abp-server /out/abp-server

# ---- ONNX Runtime libraries from the official wheels ----------------------------------------------------
# The wheel's onnxruntime/capi/ holds libonnxruntime.so.<version> and, for the GPU wheel, the provider
# libraries (providers_shared, providers_cuda, providers_tensorrt), which ONNX Runtime loads from the
# directory of libonnxruntime itself: keep them side by side.
FROM ${PYTHON_IMAGE} AS ort-gpu
ARG ORT_VERSION
ARG ORT_GPU_SHA256
RUN echo "onnxruntime-gpu==${ORT_VERSION} --hash=sha256:${ORT_GPU_SHA256}" > /tmp/ort.txt \
 && pip download --quiet --no-deps --require-hashes --only-binary=:all: \
      --implementation cp --python-version 3.11 --abi cp311 --platform manylinux_2_28_x86_64 \
      --dest /wheels -r /tmp/ort.txt \
 && python -m zipfile -e /wheels/onnxruntime_gpu-${ORT_VERSION}-*.whl /whl \
 && mkdir -p /ort/lib \
 && cp /whl/onnxruntime/capi/libonnxruntime*.so* /ort/lib/ \
 && ln -s libonnxruntime.so.${ORT_VERSION} /ort/lib/libonnxruntime.so.1 \
 && test -f /ort/lib/libonnxruntime.so.${ORT_VERSION} \
 && test -f /ort/lib/libonnxruntime_providers_cuda.so \
 && test -f /ort/lib/libonnxruntime_providers_shared.so

FROM ${PYTHON_IMAGE} AS ort-cpu
ARG ORT_VERSION
ARG ORT_CPU_SHA256
RUN echo "onnxruntime==${ORT_VERSION} --hash=sha256:${ORT_CPU_SHA256}" > /tmp/ort.txt \
 && pip download --quiet --no-deps --require-hashes --only-binary=:all: \
      --implementation cp --python-version 3.11 --abi cp311 --platform manylinux_2_28_x86_64 \
      --dest /wheels -r /tmp/ort.txt \
 && python -m zipfile -e /wheels/onnxruntime-${ORT_VERSION}-*.whl /whl \
 && mkdir -p /ort/lib \
 && cp /whl/onnxruntime/capi/libonnxruntime*.so* /ort/lib/ \
 && ln -s libonnxruntime.so.${ORT_VERSION} /ort/lib/libonnxruntime.so.1 \
 && test -f /ort/lib/libonnxruntime.so.${ORT_VERSION}

# ---- grpc_health_probe for the Docker HEALTHCHECK ------------------------------------------------------
# Built from the pinned module version; go.sum and the checksum database verify what is fetched.
FROM ${GO_IMAGE} AS health-probe
ARG GRPC_HEALTH_PROBE_VERSION
RUN CGO_ENABLED=0 GOBIN=/out go install \
      github.com/grpc-ecosystem/grpc-health-probe@${GRPC_HEALTH_PROBE_VERSION} \
 && /out/grpc-health-probe -h 2>&1 | grep -q -- -addr

# ---- runtime: CPU ---------------------------------------------------------------------------------------
FROM ${CPU_IMAGE} AS cpu
ARG ORT_VERSION
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp
COPY --from=ort-cpu /ort/lib/ /opt/onnxruntime/lib/
COPY --from=health-probe /out/grpc-health-probe /usr/local/bin/grpc_health_probe
COPY --from=builder /out/abp-server /usr/local/bin/abp-server
# The oracle package ships in the image for smoke tests; real packages are mounted over /models.
COPY models/oracle /models/oracle
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION} \
    RUST_LOG=info,ort=warn \
    ABP_GRPC_PORT=50051 \
    ABP_HEALTH_PROBE_ARGS=""
USER 10001:10001
EXPOSE 50051 9464
# With TLS on, put the probe's TLS flags in ABP_HEALTH_PROBE_ARGS
# (e.g. "-tls -tls-ca-cert /etc/abp/tls/ca.crt -tls-server-name abp-server").
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
  CMD grpc_health_probe -addr=127.0.0.1:${ABP_GRPC_PORT} -service=abpolicy.v1.PolicyService \
      -connect-timeout=2s -rpc-timeout=2s ${ABP_HEALTH_PROBE_ARGS}
ENTRYPOINT ["/usr/local/bin/abp-server"]
CMD ["--model", "/models/oracle", "--device", "cpu", "--listen", "0.0.0.0:50051", "--metrics", "0.0.0.0:9464", "--plaintext"]

# ---- runtime: CUDA (default) ----------------------------------------------------------------------------
FROM ${CUDA_IMAGE} AS gpu
ARG ORT_VERSION
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp
COPY --from=ort-gpu /ort/lib/ /opt/onnxruntime/lib/
COPY --from=health-probe /out/grpc-health-probe /usr/local/bin/grpc_health_probe
COPY --from=builder /out/abp-server /usr/local/bin/abp-server
COPY models/oracle /models/oracle
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION} \
    RUST_LOG=info,ort=warn \
    ABP_GRPC_PORT=50051 \
    ABP_HEALTH_PROBE_ARGS="" \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    CUDA_CACHE_PATH=/tmp/cuda-cache
# The root filesystem may be read-only (the Helm chart makes it so): CUDA's JIT cache goes to /tmp.
USER 10001:10001
EXPOSE 50051 9464
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
  CMD grpc_health_probe -addr=127.0.0.1:${ABP_GRPC_PORT} -service=abpolicy.v1.PolicyService \
      -connect-timeout=2s -rpc-timeout=2s ${ABP_HEALTH_PROBE_ARGS}
ENTRYPOINT ["/usr/local/bin/abp-server"]
CMD ["--model", "/models/oracle", "--device", "cuda", "--listen", "0.0.0.0:50051", "--metrics", "0.0.0.0:9464", "--plaintext"]
