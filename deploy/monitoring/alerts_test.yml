# promtool test rules deploy/monitoring/alerts_test.yml
rule_files:
  - alerts.yml
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      - series: 'up{job="adawam", instance="a"}'
        values: "1 1 0 0 0 0"
      - series: 'adawam_queue_depth{job="adawam", instance="a"}'
        values: "30x10"
      - series: 'adawam_queue_depth{job="adawam", instance="b"}'
        values: "10x10"
      - series: 'adawam_ready{job="adawam", instance="b"}'
        values: "0x10"
      - series: 'adawam_store_ops_total{job="adawam", instance="a", op="put", outcome="error"}'
        values: "0 5 10 15 20 25 30"
    alert_rule_test:
      - eval_time: 5m
        alertname: AdaWamReplicaDown
        exp_alerts:
          - exp_labels: { severity: critical, job: adawam, instance: a }
            exp_annotations:
              summary: "AdaWAM replica a is not answering scrapes"
              description: "Robots whose sessions hash to it are retried on another replica (and load their sessions from Redis when configured)."
      - eval_time: 6m
        alertname: AdaWamQueueBacklog
        exp_alerts:
          - exp_labels: { severity: warning, job: adawam }
            exp_annotations:
              summary: "Scheduler queues average 20 waiting requests"
              description: "Sustained backlog: the autoscaler is at its maximum, or cannot get GPUs."
      - eval_time: 3m
        alertname: AdaWamQueueBacklog
        exp_alerts: []
      - eval_time: 6m
        alertname: AdaWamNotReady
        exp_alerts:
          - exp_labels: { severity: warning, job: adawam, instance: b }
            exp_annotations:
              summary: "AdaWAM replica b has not been ready for 5 minutes"
              description: "It is loading, warming up or draining; /readyz answers 503."
      - eval_time: 6m
        alertname: AdaWamSessionStoreErrors
        exp_alerts:
          - exp_labels: { severity: critical, instance: a }
            exp_annotations:
              summary: "AdaWAM replica a cannot reach the Redis session store"
              description: "Steps answer 503 and leave sessions unchanged until Redis is back."
