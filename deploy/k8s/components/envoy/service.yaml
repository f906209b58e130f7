# What robots and evaluators connect to.
apiVersion: v1
kind: Service
metadata:
  name: adawam-gateway
  labels:
    app.kubernetes.io/name: adawam-envoy
spec:
  type: LoadBalancer
  selector:
    app.kubernetes.io/name: adawam-envoy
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
