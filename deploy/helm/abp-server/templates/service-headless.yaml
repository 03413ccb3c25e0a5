{{- if .Values.service.headless }}
# One DNS A record per ready pod: abp-client given this name spreads its sessions over the replicas
# (tonic's balancing channel) and moves a session to another replica when one goes away.
apiVersion: v1
kind: Service
metadata:
  name: {{ include "abp-server.headlessName" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    {{- include "abp-server.selectorLabels" . | nindent 4 }}
  ports:
    - name: grpc
      port: {{ .Values.server.grpcPort }}
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
{{- end }}
