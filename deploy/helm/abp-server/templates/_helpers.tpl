{{/*
Names and labels. Helm truncates names to 63 characters (the DNS label limit).
*/}}
{{- define "abp-server.name" -}}
{{- default .Chart.Name .Values.nameOverride | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "abp-server.fullname" -}}
{{- if .Values.fullnameOverride }}
{{- .Values.fullnameOverride | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- $name := default .Chart.Name .Values.nameOverride }}
{{- if eq .Release.Name $name }}
{{- .Release.Name | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- printf "%s-%s" .Release.Name $name | trunc 63 | trimSuffix "-" }}
{{- end }}
{{- end }}
{{- end }}

{{/* The headless Service: one DNS A record per ready pod, for client-side balancing. */}}
{{- define "abp-server.headlessName" -}}
{{- printf "%s-headless" (include "abp-server.fullname" .) | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "abp-server.chart" -}}
{{- printf "%s-%s" .Chart.Name .Chart.Version | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "abp-server.selectorLabels" -}}
app.kubernetes.io/name: {{ include "abp-server.name" . }}
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end }}

{{- define "abp-server.labels" -}}
helm.sh/chart: {{ include "abp-server.chart" . }}
{{ include "abp-server.selectorLabels" . }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/component: policy-server
app.kubernetes.io/managed-by: {{ .Release.Service }}
{{- end }}

{{- define "abp-server.serviceAccountName" -}}
{{- if .Values.serviceAccount.create }}
{{- default (include "abp-server.fullname" .) .Values.serviceAccount.name }}
{{- else }}
{{- default "default" .Values.serviceAccount.name }}
{{- end }}
{{- end }}

{{- define "abp-server.image" -}}
{{- $repo := required "image.repository is required" .Values.image.repository }}
{{- printf "%s:%s" $repo (default .Chart.AppVersion .Values.image.tag) }}
{{- end }}

{{/* The Secret holding the bearer tokens: an existing one, or the one this chart creates. */}}
{{- define "abp-server.authSecretName" -}}
{{- if .Values.auth.existingSecret }}
{{- .Values.auth.existingSecret }}
{{- else }}
{{- printf "%s-tokens" (include "abp-server.fullname" .) | trunc 63 | trimSuffix "-" }}
{{- end }}
{{- end }}

{{/* Where the server's certificate Secret is mounted, and the client-CA Secret for mutual TLS. */}}
{{- define "abp-server.tlsDir" -}}/etc/abp/tls{{- end }}
{{- define "abp-server.clientCADir" -}}/etc/abp/client-ca{{- end }}
{{- define "abp-server.authDir" -}}/etc/abp/auth{{- end }}
{{- define "abp-server.configDir" -}}/etc/abp/config{{- end }}

{{/*
Shared arguments of grpc_health_probe when TLS is on: kubelet's native gRPC probe speaks plaintext only,
so with TLS the probes exec grpc_health_probe (in the image) with these flags. Under mutual TLS the probe
presents the server's own key pair, so that certificate needs the clientAuth usage as well.
*/}}
{{- define "abp-server.probeTLSArgs" -}}
- -tls
- -tls-ca-cert={{ include "abp-server.tlsDir" . }}/{{ .Values.tls.caKey }}
- -tls-server-name={{ default (include "abp-server.fullname" .) .Values.tls.serverName }}
{{- if .Values.tls.clientCA.enabled }}
- -tls-client-cert={{ include "abp-server.tlsDir" . }}/tls.crt
- -tls-client-key={{ include "abp-server.tlsDir" . }}/tls.key
{{- end }}
{{- end }}
