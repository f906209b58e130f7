# Alert rules for AdaWAM Serve. Checked by `promtool check rules` and
# unit-tested by `promtool test rules alerts_test.yml`.
groups:
  - name: adawam
    rules:
      - alert: AdaWamReplicaDown
        expr: up{job=~"adawam.*"} == 0
        for: 1m
        labels: { severity: critical }
        annotations:
          summary: "AdaWAM replica {{ $labels.instance }} is not answering scrapes"
          description: "Robots whose sessions hash to it are retried on another replica (and load their sessions from Redis when configured)."

      - alert: AdaWamNotReady
        expr: adawam_ready == 0
        for: 5m
        labels: { severity: warning }
        annotations:
          summary: "AdaWAM replica {{ $labels.instance }} has not been ready for 5 minutes"
          description: "It is loading, warming up or draining; /readyz answers 503."

      - alert: AdaWamQueueBacklog
        expr: avg by (job) (adawam_queue_depth) > 16
        for: 5m
        labels: { severity: warning }
        annotations:
          summary: "Scheduler queues average {{ $value }} waiting requests"
          description: "Sustained backlog: the autoscaler is at its maximum, or cannot get GPUs."

      - alert: AdaWamActLatencyHigh
        expr: |
          histogram_quantile(0.99,
            sum by (le, job) (rate(adawam_request_duration_seconds_bucket{method="Act"}[5m]))
          ) > 0.25
        for: 5m
        labels: { severity: warning }
        annotations:
          summary: "p99 Act latency is {{ $value | humanizeDuration }}"
          description: "Robots wait longer for chunks than a 4 Hz control loop allows."

      - alert: AdaWamRejecting
        expr: |
          sum by (job) (rate(adawam_requests_total{outcome="RESOURCE_EXHAUSTED"}[5m]))
            / sum by (job) (rate(adawam_requests_total[5m])) > 0.05
        for: 5m
        labels: { severity: warning }
        annotations:
          summary: "{{ $value | humanizePercentage }} of requests are refused for capacity"
          description: "Queue full or session limit reached (429 / RESOURCE_EXHAUSTED)."

      - alert: AdaWamInternalErrors
        expr: sum by (instance) (rate(adawam_requests_total{outcome="INTERNAL"}[5m])) > 0
        for: 2m
        labels: { severity: critical }
        annotations:
          summary: "AdaWAM replica {{ $labels.instance }} answers INTERNAL errors"
          description: "See its logs (JSON, with session_id) for the failing module."

      - alert: AdaWamSessionStoreErrors
        expr: sum by (instance) (rate(adawam_store_ops_total{outcome="error"}[5m])) > 0
        for: 1m
        labels: { severity: critical }
        annotations:
          summary: "AdaWAM replica {{ $labels.instance }} cannot reach the Redis session store"
          description: "Steps answer 503 and leave sessions unchanged until Redis is back."

      - alert: AdaWamSessionConflicts
        expr: sum by (job) (rate(adawam_store_ops_total{op="put",outcome="conflict"}[10m])) > 0.1
        for: 10m
        labels: { severity: warning }
        annotations:
          summary: "Sessions are being stepped on two replicas at once"
          description: "Session affinity is not holding: check that clients send x-session-id and that requests go through the Envoy front proxy."
