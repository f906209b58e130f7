apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: adawam-redis
  labels:
    app.kubernetes.io/name: adawam-redis
spec:
  serviceName: adawam-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: adawam-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: adawam-redis
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.4
          # Sessions expire by TTL; evicting a live one would lose it, so no eviction.
          args: ["--appendonly", "yes", "--appendfsync", "everysec", "--maxmemory-policy", "noeviction"]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
---
apiVersion: v1
kind: Service
metadata:
  name: adawam-redis
  labels:
    app.kubernetes.io/name: adawam-redis
spec:
  selector:
    app.kubernetes.io/name: adawam-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
