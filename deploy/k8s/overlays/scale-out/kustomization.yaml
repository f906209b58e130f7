# Several replicas (one GPU each) behind Envoy, with sessions in Redis so a
# replica that dies or scales away hands its sessions on; autoscaled on
# queue depth. Clients connect to the `adawam-gateway` Service.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: adawam
resources:
  - namespace.yaml
  - ../../base
components:
  - ../../components/redis
  - ../../components/envoy
  - ../../components/autoscaling
  - ../../components/api-keys
patches:
  - target:
      kind: Deployment
      name: adawam
    patch: |-
      - op: replace
        path: /spec/replicas
        value: 2
