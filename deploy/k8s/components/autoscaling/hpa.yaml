apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: adawam
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: adawam
  minReplicas: 2
  maxReplicas: 16
  metrics:
    # Requests waiting for the executors, summed over replicas and divided
    # by the replica count (AverageValue). A replica batches up to
    # --max-batch (32) rows per call, so a standing queue of 8 per replica
    # means new robots wait behind at least a quarter batch.
    - type: External
      external:
        metric:
          name: adawam_queue_depth
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Each replica that leaves moves its sessions (through Redis): go slowly.
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
