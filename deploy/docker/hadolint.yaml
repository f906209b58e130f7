# hadolint settings for deploy/docker/Dockerfile (scripts/validate-deploy.sh).
ignored:
  # The build stage's python3-venv comes from the pinned rust:*-bookworm
  # image's Debian release; the runtime image installs no packages.
  - DL3008
failure-threshold: info
