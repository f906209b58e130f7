apiVersion: apps/v1
kind: Deployment
metadata:
  name: adawam-envoy
  labels:
    app.kubernetes.io/name: adawam-envoy
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: adawam-envoy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: adawam-envoy
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 101
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.40.0
          args: ["-c", "/etc/envoy/envoy.yaml", "--log-level", "warn"]
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
            - name: openpi
              containerPort: 8000
          readinessProbe:
            tcpSocket:
              port: http
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: adawam-envoy
