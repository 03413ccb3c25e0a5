apiVersion: v1
kind: Service
metadata:
  name: {{ include "abp-server.fullname" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
  {{- with .Values.service.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
spec:
  type: {{ .Values.service.type }}
  selector:
    {{- include "abp-server.selectorLabels" . | nindent 4 }}
  ports:
    - name: grpc
      port: {{ .Values.server.grpcPort }}
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: {{ .Values.server.metricsPort }}
      targetPort: metrics
      protocol: TCP
      appProtocol: http
