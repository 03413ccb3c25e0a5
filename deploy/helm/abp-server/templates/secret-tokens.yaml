{{- if and .Values.auth.enabled (not .Values.auth.existingSecret) }}
{{- $tokens := "" }}
{{- range .Values.auth.tokens }}
{{- $tokens = printf "%s%s\n" $tokens . }}
{{- end }}
apiVersion: v1
kind: Secret
metadata:
  name: {{ include "abp-server.authSecretName" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
type: Opaque
data:
  # One bearer token per line.
  {{ .Values.auth.key }}: {{ required "auth.tokens or auth.existingSecret is required when auth.enabled (bearer tokens are on by default; auth.enabled=false serves without them, on a trusted network only)" $tokens | b64enc }}
{{- end }}
