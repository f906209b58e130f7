# Scale replicas on the scheduler queue depth that each replica exports
# (adawam_queue_depth), through prometheus-adapter's custom metrics API.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - hpa.yaml
  - prometheus-adapter-rules.yaml
