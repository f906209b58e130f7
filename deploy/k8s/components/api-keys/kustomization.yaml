# API keys for every replica, from the Secret `adawam-api-keys` (its `keys`
# entry: one NAME:KEY per line; docs/security.md). Create it out of band,
# never in this repository:
#   kubectl -n adawam create secret generic adawam-api-keys \
#     --from-literal=keys="lab-a:$(openssl rand -hex 24)"
# Envoy passes `Authorization` through; probes and /metrics need no key.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      kind: Deployment
      name: adawam
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: ADAWAM_API_KEYS_FILE
          value: /etc/adawam/api-keys/keys
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: ADAWAM_MAX_SESSIONS_PER_KEY
          value: "1000"
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value:
          name: api-keys
          mountPath: /etc/adawam/api-keys
          readOnly: true
      - op: add
        path: /spec/template/spec/volumes/-
        value:
          name: api-keys
          secret:
            secretName: adawam-api-keys
            defaultMode: 0440  # root:fsGroup 10001, so the non-root server can read it
