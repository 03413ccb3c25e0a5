# Example Prometheus configuration for an ABPolicy fleet: the two jobs rules.yml and the Grafana
# dashboard expect, `abp-server` (each replica's metrics port, 9464 by default) and `abp-client` (each
# robot PC's `--metrics` address). Replace the targets, or use service discovery keeping these job
# names (in Kubernetes: a `kubernetes_sd_configs` job named abp-server on the pods' scrape
# annotations). `make deploy-check` runs a real Prometheus on this file, targets replaced by a live
# server and client on loopback.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files:
  - rules.yml
scrape_configs:
  - job_name: abp-server
    static_configs:
      - targets: ["abp-server-0:9464", "abp-server-1:9464"]
  - job_name: abp-client
    static_configs:
      - targets: ["robot-1:9465", "robot-2:9465"]
