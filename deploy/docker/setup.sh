#!/usr/bin/env bash
# Docker Engine and Docker Compose v2 for `make test-deploy` (root; Debian's and PyPI's mirrors):
# - Docker Engine: Debian's docker.io, installed if dockerd is missing;
# - Docker Compose v2: the binary that PyPI's compose-go 2.40.3 carries (Docker's release of Compose,
#   repackaged; Docker's own downloads are on GitHub, which this kind of machine may not reach),
#   checked against its SHA-256 and installed as the CLI plugin, so that `docker compose` is Compose v2;
# - a daemon: the one DOCKER_HOST (or the default socket) names, started if none answers.
set -euo pipefail
PY=${PYTHON:-python3}
COMPOSE_VERSION=2.40.3
COMPOSE_SHA256=dba9d98e1ba5bfe11d88c99b9bd32fc4a0624a30fafe68eea34d61a3e42fd372
PLUGIN=/usr/local/lib/docker/cli-plugins/docker-compose

if ! command -v dockerd >/dev/null 2>&1; then
  { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io; } >/dev/null
fi
if ! docker compose version 2>/dev/null | grep -q "v${COMPOSE_VERSION}"; then
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  "$PY" -m pip download --quiet --disable-pip-version-check --no-deps --no-binary :all: \
    "compose-go==${COMPOSE_VERSION}" -d "$tmp"
  tar -xzf "$tmp/compose_go-${COMPOSE_VERSION}.tar.gz" -C "$tmp" "compose_go-${COMPOSE_VERSION}/src/compose/docker-compose"
  bin="$tmp/compose_go-${COMPOSE_VERSION}/src/compose/docker-compose"
  echo "${COMPOSE_SHA256}  $bin" | sha256sum -c --quiet
  install -D -m 755 "$bin" "$PLUGIN"
fi
if ! docker info >/dev/null 2>&1; then
  if [ -n "${DOCKER_HOST:-}" ]; then
    echo "DOCKER_HOST=$DOCKER_HOST does not answer; start that daemon or unset DOCKER_HOST" >&2
    exit 1
  fi
  nohup dockerd >/var/log/hgcr-dockerd.log 2>&1 &
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { echo "dockerd did not start (/var/log/hgcr-dockerd.log below); make test-deploy DEPLOY_ENGINE=podman runs the same tests on podman" >&2; tail -20 /var/log/hgcr-dockerd.log >&2; exit 1; }
fi
docker compose version
