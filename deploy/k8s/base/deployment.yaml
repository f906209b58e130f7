apiVersion: apps/v1
kind: Deployment
metadata:
  name: adawam
  labels:
    app.kubernetes.io/name: adawam
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: adawam
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: adawam
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: adawam
      # The drain: preStop (5 s, so endpoints drop this pod first), then
      # SIGTERM, then up to ADAWAM_SHUTDOWN_GRACE_SECS for in-flight steps,
      # then the executor's queue. scripts/validate-deploy.sh checks that
      # this grace covers preStop + ADAWAM_SHUTDOWN_GRACE_SECS + 5 s.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: adawam
          image: adawam-serve
          args: ["serve"]
          env:
            - name: ADAWAM_HOST
              value: "0.0.0.0"
            - name: ADAWAM_DEVICE
              value: cuda
            - name: ADAWAM_MODEL_DIR
              value: /models
            - name: ADAWAM_LOG_FORMAT
              value: json
            - name: ADAWAM_SHUTDOWN_GRACE_SECS
              value: "30"
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
            - name: openpi
              containerPort: 8000
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          startupProbe:
            # Loading weights and the warm-up: up to 10 minutes.
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 120
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
          lifecycle:
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: model
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: model
          persistentVolumeClaim:
            claimName: adawam-model
            readOnly: true
        - name: tmp
          emptyDir: {}
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
