# A single Redis with an append-only file, for the shared session store.
# For production use a managed or replicated Redis and point
# ADAWAM_REDIS_URL at it instead of including this component.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - redis.yaml
patches:
  - target:
      kind: Deployment
      name: adawam
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: ADAWAM_REDIS_URL
          value: redis://adawam-redis:6379/0
