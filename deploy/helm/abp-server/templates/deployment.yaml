apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "abp-server.fullname" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "abp-server.labels" . | nindent 4 }}
spec:
  {{- if not .Values.autoscaling.enabled }}
  replicas: {{ .Values.replicaCount }}
  {{- end }}
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      {{- include "abp-server.selectorLabels" . | nindent 6 }}
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A GPU node rarely has a spare GPU for a surge pod: replace one pod at a time instead.
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        {{- include "abp-server.labels" . | nindent 8 }}
        {{- with .Values.podLabels }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
      annotations:
        {{- if .Values.metrics.scrape }}
        prometheus.io/scrape: "true"
        prometheus.io/port: {{ .Values.server.metricsPort | quote }}
        prometheus.io/path: {{ .Values.metrics.path | quote }}
        {{- end }}
        {{- with .Values.podAnnotations }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
    spec:
      serviceAccountName: {{ include "abp-server.serviceAccountName" . }}
      automountServiceAccountToken: false
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- if .Values.priorityClassName }}
      priorityClassName: {{ .Values.priorityClassName }}
      {{- end }}
      terminationGracePeriodSeconds: {{ .Values.terminationGracePeriodSeconds }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: abp-server
          image: {{ include "abp-server.image" . | quote }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args:
            - --model={{ required "model.path is required" .Values.model.path }}
            - --config={{ include "abp-server.configDir" . }}/server.toml
            - --device={{ .Values.server.device }}
            - --listen=0.0.0.0:{{ .Values.server.grpcPort }}
            - --metrics=0.0.0.0:{{ .Values.server.metricsPort }}
            - --max-batch={{ .Values.server.maxBatch }}
            - --max-wait-ms={{ .Values.server.maxWaitMs }}
            {{- if .Values.server.steps }}
            - --steps={{ .Values.server.steps }}
            {{- end }}
            {{- if .Values.tls.enabled }}
            - --tls-cert={{ include "abp-server.tlsDir" . }}/tls.crt
            - --tls-key={{ include "abp-server.tlsDir" . }}/tls.key
            {{- if .Values.tls.clientCA.enabled }}
            - --tls-client-ca={{ include "abp-server.clientCADir" . }}/{{ .Values.tls.clientCA.key }}
            {{- end }}
            {{- else }}
            - --plaintext
            {{- end }}
            {{- if .Values.auth.enabled }}
            - --auth-tokens={{ include "abp-server.authDir" . }}/{{ .Values.auth.key }}
            {{- end }}
            - --max-streams-per-client={{ .Values.limits.maxStreamsPerClient }}
            - --max-requests-per-second-per-client={{ .Values.limits.maxRequestsPerSecondPerClient }}
            - --max-message-bytes={{ printf "%.0f" .Values.limits.maxMessageBytes }}
            {{- with .Values.server.extraArgs }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          env:
            - name: RUST_LOG
              value: {{ .Values.server.logFilter | quote }}
          ports:
            - name: grpc
              containerPort: {{ .Values.server.grpcPort }}
              protocol: TCP
            - name: metrics
              containerPort: {{ .Values.server.metricsPort }}
              protocol: TCP
          {{- if .Values.tls.enabled }}
          # kubelet's gRPC probe has no TLS: exec grpc_health_probe with the server's CA instead.
          startupProbe:
            exec:
              command:
                - grpc_health_probe
                - -addr=127.0.0.1:{{ .Values.server.grpcPort }}
                - -service=abpolicy.v1.PolicyService
                {{- include "abp-server.probeTLSArgs" . | nindent 16 }}
            {{- toYaml .Values.probes.startup | nindent 12 }}
          livenessProbe:
            exec:
              command:
                - grpc_health_probe
                - -addr=127.0.0.1:{{ .Values.server.grpcPort }}
                {{- include "abp-server.probeTLSArgs" . | nindent 16 }}
            {{- toYaml .Values.probes.liveness | nindent 12 }}
          readinessProbe:
            exec:
              command:
                - grpc_health_probe
                - -addr=127.0.0.1:{{ .Values.server.grpcPort }}
                - -service=abpolicy.v1.PolicyService
                {{- include "abp-server.probeTLSArgs" . | nindent 16 }}
            {{- toYaml .Values.probes.readiness | nindent 12 }}
          {{- else }}
          # Native gRPC probes on grpc.health.v1.Health: the policy service's status for start-up and
          # readiness (NOT_SERVING while draining), the server's overall status ("") for liveness.
          startupProbe:
            grpc:
              port: {{ .Values.server.grpcPort }}
              service: abpolicy.v1.PolicyService
            {{- toYaml .Values.probes.startup | nindent 12 }}
          livenessProbe:
            grpc:
              port: {{ .Values.server.grpcPort }}
              service: ""
            {{- toYaml .Values.probes.liveness | nindent 12 }}
          readinessProbe:
            grpc:
              port: {{ .Values.server.grpcPort }}
              service: abpolicy.v1.PolicyService
            {{- toYaml .Values.probes.readiness | nindent 12 }}
          {{- end }}
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "{{ .Values.preStopSleepSeconds }}"]
          resources:
            requests:
              {{- with .Values.resources.requests }}
              {{- toYaml . | nindent 14 }}
              {{- end }}
              {{- if eq .Values.server.device "cuda" }}
              {{ .Values.gpu.resourceName }}: {{ .Values.gpu.count }}
              {{- end }}
            limits:
              {{- with .Values.resources.limits }}
              {{- toYaml . | nindent 14 }}
              {{- end }}
              {{- if eq .Values.server.device "cuda" }}
              {{ .Values.gpu.resourceName }}: {{ .Values.gpu.count }}
              {{- end }}
          securityContext:
            {{- toYaml .Values.securityContext | nindent 12 }}
          volumeMounts:
            - name: config
              mountPath: {{ include "abp-server.configDir" . }}
              readOnly: true
            - name: tmp
              mountPath: /tmp
            {{- if .Values.model.volume }}
            - name: models
              mountPath: {{ .Values.model.mountPath }}
              readOnly: true
            {{- end }}
            {{- if .Values.tls.enabled }}
            - name: tls
              mountPath: {{ include "abp-server.tlsDir" . }}
              readOnly: true
            {{- if .Values.tls.clientCA.enabled }}
            - name: client-ca
              mountPath: {{ include "abp-server.clientCADir" . }}
              readOnly: true
            {{- end }}
            {{- end }}
            {{- if .Values.auth.enabled }}
            - name: auth
              mountPath: {{ include "abp-server.authDir" . }}
              readOnly: true
            {{- end }}
      volumes:
        - name: config
          configMap:
            name: {{ include "abp-server.fullname" . }}
        - name: tmp
          emptyDir:
            sizeLimit: {{ .Values.tmpSizeLimit }}
        {{- with .Values.model.volume }}
        - name: models
          {{- toYaml . | nindent 10 }}
        {{- end }}
        {{- if .Values.tls.enabled }}
        - name: tls
          secret:
            secretName: {{ required "tls.secretName is required when tls.enabled" .Values.tls.secretName }}
            defaultMode: 0440 # octal: owner and group (fsGroup) may read
        {{- if .Values.tls.clientCA.enabled }}
        - name: client-ca
          secret:
            secretName: {{ required "tls.clientCA.secretName is required when tls.clientCA.enabled" .Values.tls.clientCA.secretName }}
            defaultMode: 0440
        {{- end }}
        {{- end }}
        {{- if .Values.auth.enabled }}
        - name: auth
          secret:
            secretName: {{ include "abp-server.authSecretName" . }}
            defaultMode: 0440
        {{- end }}
      {{- if .Values.spreadAcrossNodes }}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              {{- include "abp-server.selectorLabels" . | nindent 14 }}
      {{- end }}
      {{- with .Values.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
