# The front proxy: routes each session to one replica (see envoy.yaml).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - deployment.yaml
  - service.yaml
configMapGenerator:
  - name: adawam-envoy
    files:
      - envoy.yaml
