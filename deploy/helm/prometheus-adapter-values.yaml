# Values for the prometheus-community/prometheus-adapter chart that serve the HPA's Pods metric
# abp_queue_wait_seconds_mean (custom.metrics.k8s.io/v1beta1): the mean time a request waited for its batch
# over the last 2 minutes, per pod, from the server's abp_queue_wait_seconds histogram.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/helm/prometheus-adapter-values.yaml --set prometheus.url=http://prometheus-server.monitoring.svc
# Check it:  kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/robots/pods/*/abp_queue_wait_seconds_mean"
# Prometheus must attach namespace and pod labels to the scraped series (the usual kubernetes-pods job does).
# An idle pod reports 0 rather than NaN (clamp_min on the request rate), so the HPA can scale down.
rules:
  default: false
  custom:
    - seriesQuery: 'abp_queue_wait_seconds_count{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^abp_queue_wait_seconds_count$"
        as: "abp_queue_wait_seconds_mean"
      metricsQuery: >-
        sum(rate(abp_queue_wait_seconds_sum{<<.LabelMatchers>>}[2m])) by (<<.GroupBy>>)
        / clamp_min(sum(rate(abp_queue_wait_seconds_count{<<.LabelMatchers>>}[2m])) by (<<.GroupBy>>), 1e-9)
