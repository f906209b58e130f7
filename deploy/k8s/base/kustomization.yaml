# AdaWAM Serve: one GPU per replica, sessions in memory. The overlays add
# what a deployment needs around it (overlays/scale-out: Redis, Envoy,
# autoscaling). Render with `kubectl kustomize deploy/k8s/overlays/<name>`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: adawam-serve
resources:
  - serviceaccount.yaml
  - model-pvc.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
images:
  - name: adawam-serve
    newName: adawam-serve
    newTag: "0.1.0"
