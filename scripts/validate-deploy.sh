#!/usr/bin/env bash
# Validates everything under deploy/ with the real tools, offline:
#   * kustomize (kubectl's) renders each overlay, and kubernetes-validate
#     checks the result against the Kubernetes schemas, strictly (unknown
#     fields are errors), for the oldest and newest versions we support;
#   * the Deployment's termination grace covers its preStop and the
#     server's drain (ADAWAM_SHUTDOWN_GRACE_SECS);
#   * promtool checks the Prometheus config and alert rules, and runs the
#     rules' unit tests;
#   * Envoy validates its config (envoy --mode validate);
#   * hadolint lints the Dockerfile.
# scripts/test.sh runs it; run it alone after editing deploy/.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

for overlay in deploy/k8s/overlays/*/; do
  name="$(basename "$overlay")"
  kubectl kustomize "$overlay" > "$out/$name.yaml"
  for version in 1.31.0 1.37.0; do
    kubernetes-validate --strict --quiet -k "$version" "$out/$name.yaml"
  done
  python - "$out/$name.yaml" <<'PY'
import sys, yaml
for doc in yaml.safe_load_all(open(sys.argv[1])):
    if not doc or doc.get("kind") != "Deployment" or doc["metadata"]["name"] != "adawam":
        continue
    spec = doc["spec"]["template"]["spec"]
    c = spec["containers"][0]
    env = {e["name"]: e.get("value") for e in c.get("env", [])}
    grace = int(env.get("ADAWAM_SHUTDOWN_GRACE_SECS", 30))
    pre = c.get("lifecycle", {}).get("preStop", {}).get("sleep", {}).get("seconds", 0)
    total = spec["terminationGracePeriodSeconds"]
    if total < pre + grace + 5:
        sys.exit(f"{sys.argv[1]}: terminationGracePeriodSeconds {total} < preStop {pre} + "
                 f"ADAWAM_SHUTDOWN_GRACE_SECS {grace} + 5: in-flight steps would be killed")
    for probe, path in [("livenessProbe", "/healthz"), ("readinessProbe", "/readyz")]:
        got = c[probe]["httpGet"]["path"]
        if got != path:
            sys.exit(f"{sys.argv[1]}: {probe} checks {got}, expected {path}")
PY
  echo "deploy: overlay $name: valid for Kubernetes 1.31 and 1.37"
done

promtool check config deploy/monitoring/prometheus.yml >/dev/null
promtool check rules deploy/monitoring/alerts.yml >/dev/null
(cd deploy/monitoring && promtool test rules alerts_test.yml >/dev/null)
python -c 'import json, sys; json.load(open(sys.argv[1]))' deploy/monitoring/grafana/adawam-dashboard.json
echo "deploy: prometheus config, alert rules and their tests pass"

envoy --mode validate -c deploy/k8s/components/envoy/envoy.yaml --log-level error >/dev/null
echo "deploy: envoy config valid"

hadolint --config deploy/docker/hadolint.yaml deploy/docker/Dockerfile
echo "deploy: Dockerfile lint clean"
