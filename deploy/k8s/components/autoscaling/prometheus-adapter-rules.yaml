# Rules for prometheus-adapter (install it with its Helm chart and point
# `rules.existing` at this ConfigMap, or merge these rules into yours): they
# publish the replicas' summed adawam_queue_depth on the external metrics
# API, which the HorizontalPodAutoscaler divides by the replica count.
apiVersion: v1
kind: ConfigMap
metadata:
  name: adawam-prometheus-adapter-rules
data:
  config.yaml: |
    externalRules:
      - seriesQuery: 'adawam_queue_depth{namespace!=""}'
        resources:
          overrides:
            namespace: { resource: namespace }
        name:
          matches: "^adawam_queue_depth$"
          as: "adawam_queue_depth"
        metricsQuery: 'sum(max_over_time(adawam_queue_depth{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
