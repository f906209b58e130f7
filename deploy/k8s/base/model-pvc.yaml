# The model directory (config.json, model.safetensors, tokenizer.json),
# mounted read-only at /models by every replica. Fill it once, e.g. with
# `kubectl cp` from a helper pod, or replace this claim by your own volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: adawam-model
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 20Gi
