apiVersion: v2
name: abp-server
description: ABPolicy policy server (gRPC, ONNX Runtime on NVIDIA GPUs) for robot arms, scaled out behind a Service.
type: application
version: 0.1.0
appVersion: "0.1.0"
# Native gRPC liveness/readiness probes are GA from Kubernetes 1.27.
kubeVersion: ">=1.27.0-0"
keywords:
  - robotics
  - grpc
  - onnxruntime
  - gpu
