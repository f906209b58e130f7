# The Service clients (or the Envoy front proxy) use.
apiVersion: v1
kind: Service
metadata:
  name: adawam
  labels:
    app.kubernetes.io/name: adawam
spec:
  selector:
    app.kubernetes.io/name: adawam
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: openpi
      port: 8000
      targetPort: openpi
---
# One DNS record per ready replica: Envoy resolves this name (STRICT_DNS)
# to build its consistent-hash ring over the replicas.
apiVersion: v1
kind: Service
metadata:
  name: adawam-replicas
  labels:
    app.kubernetes.io/name: adawam
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: adawam
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: openpi
      port: 8000
      targetPort: openpi
