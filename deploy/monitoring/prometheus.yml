# Prometheus scrape configuration for AdaWAM Serve.
# Checked by `promtool check config` (scripts/validate-deploy.sh).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  # Kubernetes: one target per ready replica, from the A records of the
  # headless Service `adawam-replicas` (deploy/k8s/base/service.yaml). DNS
  # discovery needs no API access, so Prometheus needs no RBAC for it.
  - job_name: adawam
    dns_sd_configs:
      - names: ["adawam-replicas.adawam.svc.cluster.local"]
        type: A
        port: 8080
        refresh_interval: 15s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        target_label: service
      # The namespace of the Service above; prometheus-adapter maps the
      # autoscaler's external metric to it (deploy/k8s/components/autoscaling).
      - target_label: namespace
        replacement: adawam

  # A single machine without Kubernetes: list the servers' HTTP ports.
  - job_name: adawam-static
    static_configs:
      - targets: ["127.0.0.1:8080"]
        labels:
          service: local
