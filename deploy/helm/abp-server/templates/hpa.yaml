{{- if .Values.autoscaling.enabled }}
# Scales on the mean queue wait per pod (requests waiting for a batch slot): the first sign that the
# GPUs are saturated, before round trips grow past the robots' trajectory horizon. The Pods metric is
# served by the Prometheus adapter (see deploy/helm/prometheus-adapter-values.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: {{ include "abp-server.fullname" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: {{ include "abp-server.fullname" . }}
  minReplicas: {{ .Values.autoscaling.minReplicas }}
  maxReplicas: {{ .Values.autoscaling.maxReplicas }}
  metrics:
    - type: Pods
      pods:
        metric:
          name: {{ required "autoscaling.metricName is required" .Values.autoscaling.metricName }}
        target:
          type: AverageValue
          averageValue: {{ .Values.autoscaling.targetAverageValue | quote }}
  {{- with .Values.autoscaling.behavior }}
  behavior:
    {{- toYaml . | nindent 4 }}
  {{- end }}
{{- end }}
