# abp-server chart values. Every key the templates read is listed here (the chart renders with
# missingkey=error in `make deploy-check`, so a typo in a template fails the check).

nameOverride: ""
fullnameOverride: ""

# Replicas when the HorizontalPodAutoscaler is off (with it on, the HPA owns the count).
replicaCount: 2

image:
  repository: registry.example.com/abpolicy/abp-server
  # Defaults to the chart's appVersion. Build with deploy/docker/server.Dockerfile (default target: CUDA).
  tag: ""
  pullPolicy: IfNotPresent
imagePullSecrets: []

# Command-line flags of abp-server (flags win over the config file below).
server:
  # cuda: one GPU per pod (see gpu below); cpu: no GPU request, ONNX Runtime's CPU provider.
  device: cuda
  grpcPort: 50051
  metricsPort: 9464
  # Cross-robot batching: largest batch and the wait for more requests after a batch's first.
  maxBatch: 16
  maxWaitMs: 2
  # Denoising steps K; 0 keeps the model package's default (policy.json sampler.steps).
  steps: 0
  logFilter: "info,ort=warn"
  # Extra flags appended verbatim.
  extraArgs: []

# Keys of the TOML file passed with --config (server/src/config.rs, FileConfig).
config:
  # Worker threads, each with its own ONNX Runtime session pair.
  workers: 2
  # Requests that may wait before RESOURCE_EXHAUSTED (max_batch * workers * 4 is the server's default).
  queueCapacity: 128
  # ONNX Runtime intra-op threads per session.
  intraThreads: 2
  # Register TensorRT ahead of CUDA. The image has no TensorRT libraries: leave false.
  tensorrt: false
  deviceId: 0
  # Seconds to finish in-flight requests after SIGTERM (health goes NOT_SERVING first).
  drainTimeoutS: 30

# Model package (policy.json, encoder.onnx, velocity.onnx). The image bundles models/oracle under /models;
# set volume to mount real packages over /models (read-only), e.g.
#   volume: {persistentVolumeClaim: {claimName: abp-models, readOnly: true}}
model:
  path: /models/oracle
  mountPath: /models
  volume: {}

gpu:
  # Extended resource of the NVIDIA device plugin; requested only when server.device is cuda.
  resourceName: nvidia.com/gpu
  count: 1

resources:
  requests:
    cpu: "4"
    memory: 8Gi
  limits:
    memory: 8Gi

# Transport security. Off means the server runs with --plaintext (it logs a warning): only for a trusted
# network. secretName: a kubernetes.io/tls Secret (tls.crt, tls.key) that also carries the CA that signed
# it under caKey (cert-manager writes ca.crt), which the exec health probe uses to verify the server.
tls:
  enabled: false
  secretName: ""
  caKey: ca.crt
  # Name the probe verifies in the server certificate (default: the release's full name).
  serverName: ""
  # Mutual TLS: clients must present a certificate signed by the CA in this Secret.
  clientCA:
    enabled: false
    secretName: ""
    key: ca.crt

# Bearer tokens (one per line in the Secret's key), on by default: the chart does not render until
# existingSecret or tokens is given. Prefer existingSecret; tokens here are written into a Secret by the
# chart, so they also sit in the release history. enabled: false lets any peer that reaches the Service call
# (only for a trusted network; the server warns at start-up).
auth:
  enabled: true
  existingSecret: ""
  key: tokens
  tokens: []

# Per-client limits (a client is a token, else a TLS identity, else a peer address), sized for one robot:
# its StreamPredict plus a few unary calls, at 30 Hz with room for bursts.
limits:
  maxStreamsPerClient: 4
  maxRequestsPerSecondPerClient: 120
  maxMessageBytes: 16777216

service:
  # ClusterIP for robots inside the cluster; LoadBalancer (or NodePort) for robots outside it.
  type: ClusterIP
  annotations: {}
  # The headless Service gives one DNS record per ready pod: clients given its name spread sessions
  # over the replicas themselves (gRPC streams are long-lived, so connection-level balancing by a
  # ClusterIP pins each robot to whichever pod it met first).
  headless: true

# Prometheus: scrape annotations on the pods (kubernetes-pods job) for /metrics on the metrics port.
metrics:
  scrape: true
  path: /metrics

# Scale on the mean queue wait per pod, a custom metric that the Prometheus adapter derives from the
# abp_queue_wait_seconds histogram (rule: deploy/helm/prometheus-adapter-values.yaml).
autoscaling:
  enabled: true
  minReplicas: 2
  maxReplicas: 8
  metricName: abp_queue_wait_seconds_mean
  # Quantity per pod: 5m = 5 ms of mean queue wait.
  targetAverageValue: 5m
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120

podDisruptionBudget:
  enabled: true
  # Set one of them; minAvailable wins when set. maxUnavailable 1 lets a node drain with one replica.
  minAvailable: ""
  maxUnavailable: 1

probes:
  # Start-up covers loading the package and building the CUDA sessions.
  startup:
    periodSeconds: 5
    timeoutSeconds: 3
    failureThreshold: 36
  liveness:
    periodSeconds: 10
    timeoutSeconds: 3
    failureThreshold: 3
  readiness:
    periodSeconds: 5
    timeoutSeconds: 3
    failureThreshold: 2

# SIGTERM handling: a preStop sleep lets endpoint removal reach the clients first, then the server drains
# for up to config.drainTimeoutS; the grace period must cover both.
preStopSleepSeconds: 5
terminationGracePeriodSeconds: 45

serviceAccount:
  create: true
  name: ""
  annotations: {}

# Writable /tmp (the root filesystem is read-only); CUDA keeps its JIT cache there.
tmpSizeLimit: 1Gi

podAnnotations: {}
podLabels: {}

podSecurityContext:
  runAsNonRoot: true
  runAsUser: 10001
  runAsGroup: 10001
  fsGroup: 10001
  seccompProfile:
    type: RuntimeDefault

securityContext:
  allowPrivilegeEscalation: false
  readOnlyRootFilesystem: true
  privileged: false
  capabilities:
    drop:
      - ALL

nodeSelector: {}
tolerations:
  - key: nvidia.com/gpu
    operator: Exists
    effect: NoSchedule
affinity: {}
# Spread replicas over nodes when it can (one GPU node failing takes out as few replicas as possible).
spreadAcrossNodes: true
priorityClassName: ""
