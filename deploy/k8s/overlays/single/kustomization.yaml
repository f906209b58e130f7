# One machine, one GPU, one replica; sessions in memory. Clients connect to
# the `adawam` Service directly.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: adawam
resources:
  - namespace.yaml
  - ../../base
