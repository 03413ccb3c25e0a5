apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "abp-server.fullname" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
data:
  # abp-server --config file; the Deployment's flags (model, device, addresses, batching) win over it.
  server.toml: |
    workers = {{ .Values.config.workers }}
    queue_capacity = {{ .Values.config.queueCapacity }}
    intra_threads = {{ .Values.config.intraThreads }}
    tensorrt = {{ .Values.config.tensorrt }}
    device_id = {{ .Values.config.deviceId }}
    drain_timeout_s = {{ .Values.config.drainTimeoutS }}
