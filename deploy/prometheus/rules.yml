# Recording and alerting rules for an ABPolicy fleet: abp-server replicas scraped by the job
# `abp-server`, robot PCs running abp-client by the job `abp-client` (prometheus.yml here shows both
# jobs). Load with `rule_files: [rules.yml]`; `make deploy-check` runs `promtool check rules` on this
# file and evaluates every expression against a real Prometheus scraping a real server and client.
# Thresholds are starting points: tune them to the robots' trajectory horizon (README "What an
# operator watches").
groups:
  - name: abp.recording
    interval: 30s
    rules:
      # p99 of the wait for a batch slot, per server job: the first figure to rise when the GPUs
      # saturate, before round trips outgrow the robots' horizon.
      - record: job:abp_queue_wait_seconds:p99_rate5m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(abp_queue_wait_seconds_bucket[5m])))
      # Requests per second the servers receive.
      - record: job:abp_requests:rate5m
        expr: sum by (job) (rate(abp_requests_total[5m]))
      # Refused or failed requests per second, by gRPC code (resource_exhausted: queue full or a
      # per-client limit; unauthenticated; invalid_argument: client and model disagree).
      - record: job_code:abp_errors:rate5m
        expr: sum by (job, code) (rate(abp_errors_total[5m]))
      # Share of requests refused or failed; 0, not NaN, on an idle fleet.
      - record: job:abp_errors:ratio_rate5m
        expr: >-
          sum by (job) (rate(abp_errors_total[5m]))
          / clamp_min(sum by (job) (rate(abp_requests_total[5m])), 1e-9)
      # Requests, calls and connections refused before they became requests (authentication,
      # per-client limits, decoding, memory budget), by reason.
      - record: job_reason:abp_rejected:rate5m
        expr: sum by (job, reason) (rate(abp_rejected_total[5m]))
      # Share of each robot's control ticks that held the arm because its plan ran out.
      - record: instance:abp_client_starved_ticks:ratio_rate5m
        expr: >-
          sum by (job, instance) (rate(abp_client_held_ticks_total{reason="starved"}[5m]))
          / clamp_min(sum by (job, instance) (rate(abp_client_ticks_total[5m])), 1e-9)
      # p99 round trip each robot sees, request sent to response received.
      - record: instance:abp_client_round_trip_seconds:p99_rate5m
        expr: histogram_quantile(0.99, sum by (job, instance, le) (rate(abp_client_round_trip_seconds_bucket[5m])))
      # Server replicas answering their scrape.
      - record: job:abp_server_replicas_up:sum
        expr: sum by (job) (up{job="abp-server"})

  - name: abp.alerts
    rules:
      - alert: AbpClientStarvedTicks
        expr: instance:abp_client_starved_ticks:ratio_rate5m > 0.01
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Robot {{ $labels.instance }} holds the arm on {{ $value | humanizePercentage }} of its ticks"
          description: >-
            More than 1% of the control ticks found no plan and held the arm (abp_client_held_ticks_total
            {reason="starved"}). Responses come too late for the trajectory horizon: look at the round
            trip (abp_client_round_trip_seconds), the server's queue wait and the link
            (abp_client_link_up, abp_client_reconnects_total).
      - alert: AbpServerRefusingRequests
        expr: job:abp_errors:ratio_rate5m > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} refuses or fails {{ $value | humanizePercentage }} of its requests"
          description: >-
            More than 5% of the requests end in an error (abp_errors_total by code:
            resource_exhausted means a full queue or a per-client limit, unauthenticated a bad token,
            invalid_argument a client built for another model). See job_code:abp_errors:rate5m.
      - alert: AbpQueueWaitP99High
        expr: job:abp_queue_wait_seconds:p99_rate5m > 0.02
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} queue wait p99 is {{ $value | humanizeDuration }}"
          description: >-
            Requests wait more than 20 ms for a batch slot at the 99th percentile: the replicas are
            saturated. Add replicas (the HPA scales on the mean queue wait) or GPUs.
      - alert: AbpServerReplicaDown
        expr: up{job="abp-server"} == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "abp-server replica {{ $labels.instance }} does not answer its scrape"
          description: >-
            The replica is down or unreachable; robots on it fail over to the others (headless
            Service or a list of server URLs).
      - alert: AbpNoServerReplicas
        expr: sum(up{job="abp-server"}) == 0 or absent(up{job="abp-server"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "No abp-server replica answers"
          description: >-
            Every robot is on its own: the clients hold their arms once the last plan runs out.
