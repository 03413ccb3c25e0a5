# `promtool test rules rules_test.yml` (run by `make deploy-check`): each alert of rules.yml on synthetic
# series, pending before its `for`, firing after it with its labels and rendered annotations, and silent
# on the healthy series beside it. The live evaluation against a real server and client is
# deploy/tests/test_prometheus.py.
rule_files:
  - rules.yml
evaluation_interval: 30s
tests:
  - interval: 30s
    input_series:
      # Two robots at 30 Hz (900 ticks per 30 s); robot-1 holds the arm on 18 of them (2%), robot-2 on none.
      - series: 'abp_client_ticks_total{job="abp-client",instance="robot-1:9465"}'
        values: '0+900x30'
      - series: 'abp_client_held_ticks_total{job="abp-client",instance="robot-1:9465",reason="starved"}'
        values: '0+18x30'
      - series: 'abp_client_ticks_total{job="abp-client",instance="robot-2:9465"}'
        values: '0+900x30'
      - series: 'abp_client_held_ticks_total{job="abp-client",instance="robot-2:9465",reason="starved"}'
        values: '0x30'
      # Two replicas; abp-server-1 stops answering at 2m.
      - series: 'up{job="abp-server",instance="abp-server-0:9464"}'
        values: '1x30'
      - series: 'up{job="abp-server",instance="abp-server-1:9464"}'
        values: '1 1 1 1 0x26'
      # 100 requests/s, 10 of them refused with resource_exhausted.
      - series: 'abp_requests_total{job="abp-server",instance="abp-server-0:9464",method="stream_predict"}'
        values: '0+3000x30'
      - series: 'abp_errors_total{job="abp-server",instance="abp-server-0:9464",method="stream_predict",code="resource_exhausted"}'
        values: '0+300x30'
      # Every request waits between 10 and 50 ms for its batch: p99 = 10 + 0.99 * 40 = 49.6 ms.
      - series: 'abp_queue_wait_seconds_bucket{job="abp-server",instance="abp-server-0:9464",le="0.01"}'
        values: '0x30'
      - series: 'abp_queue_wait_seconds_bucket{job="abp-server",instance="abp-server-0:9464",le="0.05"}'
        values: '0+3000x30'
      - series: 'abp_queue_wait_seconds_bucket{job="abp-server",instance="abp-server-0:9464",le="+Inf"}'
        values: '0+3000x30'
    promql_expr_test:
      - expr: instance:abp_client_starved_ticks:ratio_rate5m
        eval_time: 5m
        exp_samples:
          - labels: 'instance:abp_client_starved_ticks:ratio_rate5m{job="abp-client",instance="robot-1:9465"}'
            value: 0.02
          - labels: 'instance:abp_client_starved_ticks:ratio_rate5m{job="abp-client",instance="robot-2:9465"}'
            value: 0
      - expr: job:abp_errors:ratio_rate5m
        eval_time: 5m
        exp_samples:
          - labels: 'job:abp_errors:ratio_rate5m{job="abp-server"}'
            value: 0.1
      # In microseconds, rounded: the interpolation's last bit is float noise.
      - expr: round(job:abp_queue_wait_seconds:p99_rate5m * 1e6)
        eval_time: 5m
        exp_samples:
          - labels: '{job="abp-server"}'
            value: 49600
      - expr: job:abp_server_replicas_up:sum
        eval_time: 5m
        exp_samples:
          - labels: 'job:abp_server_replicas_up:sum{job="abp-server"}'
            value: 1
    alert_rule_test:
      - eval_time: 1m
        alertname: AbpClientStarvedTicks
        exp_alerts: []
      - eval_time: 5m
        alertname: AbpClientStarvedTicks
        exp_alerts:
          - exp_labels: {severity: warning, job: abp-client, instance: "robot-1:9465"}
            exp_annotations:
              summary: "Robot robot-1:9465 holds the arm on 2% of its ticks"
              description: >-
                More than 1% of the control ticks found no plan and held the arm (abp_client_held_ticks_total
                {reason="starved"}). Responses come too late for the trajectory horizon: look at the round
                trip (abp_client_round_trip_seconds), the server's queue wait and the link
                (abp_client_link_up, abp_client_reconnects_total).
      - eval_time: 2m30s
        alertname: AbpServerReplicaDown
        exp_alerts: []
      - eval_time: 4m
        alertname: AbpServerReplicaDown
        exp_alerts:
          - exp_labels: {severity: warning, job: abp-server, instance: "abp-server-1:9464"}
            exp_annotations:
              summary: "abp-server replica abp-server-1:9464 does not answer its scrape"
              description: >-
                The replica is down or unreachable; robots on it fail over to the others (headless
                Service or a list of server URLs).
      - eval_time: 4m
        alertname: AbpNoServerReplicas
        exp_alerts: []
      - eval_time: 4m
        alertname: AbpServerRefusingRequests
        exp_alerts: []
      - eval_time: 8m
        alertname: AbpServerRefusingRequests
        exp_alerts:
          - exp_labels: {severity: warning, job: abp-server}
            exp_annotations:
              summary: "abp-server refuses or fails 10% of its requests"
              description: >-
                More than 5% of the requests end in an error (abp_errors_total by code:
                resource_exhausted means a full queue or a per-client limit, unauthenticated a bad token,
                invalid_argument a client built for another model). See job_code:abp_errors:rate5m.
      - eval_time: 4m
        alertname: AbpQueueWaitP99High
        exp_alerts: []
      - eval_time: 8m
        alertname: AbpQueueWaitP99High
        exp_alerts:
          - exp_labels: {severity: warning, job: abp-server}
            exp_annotations:
              summary: "abp-server queue wait p99 is 49.6ms"
              description: >-
                Requests wait more than 20 ms for a batch slot at the 99th percentile: the replicas are
                saturated. Add replicas (the HPA scales on the mean queue wait) or GPUs.
  # No replica is scraped at all (the scrape job lost its targets): `absent` fires.
  - interval: 30s
    input_series:
      - series: 'abp_client_ticks_total{job="abp-client",instance="robot-1:9465"}'
        values: '0+900x10'
    alert_rule_test:
      - eval_time: 30s
        alertname: AbpNoServerReplicas
        exp_alerts: []
      - eval_time: 2m
        alertname: AbpNoServerReplicas
        exp_alerts:
          - exp_labels: {severity: critical, job: abp-server}
            exp_annotations:
              summary: "No abp-server replica answers"
              description: >-
                Every robot is on its own: the clients hold their arms once the last plan runs out.
