# A worker-only host: its own Zenoh router, linked to the learner's router on another machine, and
# actors and NMPC demonstration workers on it. The learner's host runs compose.yaml (or the Kubernetes
# manifests in deploy/k8s) with its router reachable from here (HGCR_ROUTER_BIND=0.0.0.0 there).
#   HGCR_LEARNER_ROUTER=tcp/10.0.0.5:7447 docker compose -f compose.worker.yaml up --scale actor=4
# HGCR_RUN and HGCR_TASK must be the learner's. docs/deploy.md walks through it.
name: hgcr-worker

x-env: &env
  ZENOH_CONNECT: tcp/zenoh:7447
  HGCR_RUN: ${HGCR_RUN:-compose}
  HGCR_TASK: ${HGCR_TASK:-diagonal-fold}
  HGCR_MODE: ${HGCR_MODE:-simple}
  HGCR_ENGINE: ${HGCR_ENGINE:-pybullet}   # the cloth's physics of actors and NMPC workers: pybullet or mujoco
  RUST_LOG: warn
  HGCR_JSON: "1"            # each service's summary at its exit as one JSON line (docker compose logs)
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"

x-service: &service
  image: hgcr:latest
  pull_policy: never
  restart: on-failure       # a worker that lost its router comes back
  depends_on:
    zenoh:
      condition: service_healthy

services:
  zenoh:                    # this host's router: links to the learner's, retrying while it is away
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--connect", "${HGCR_LEARNER_ROUTER:?set HGCR_LEARNER_ROUTER to the learner host's router, e.g. tcp/10.0.0.5:7447}",
              "--no-multicast-scouting", "--rest-http-port", "127.0.0.1:8000"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 2s
      timeout: 2s
      retries: 30
      start_period: 3s

  actor:
    <<: *service
    build: .
    command: ["actor"]
    environment:
      <<: *env
      HGCR_POLICY: learned
      HGCR_TEST_EVERY: "5"
    deploy:
      mode: replicated      # the spec's default, written out: podman-compose scales only with it
      replicas: 2

  nmpc_demo:
    <<: *service
    command: ["nmpc-demo"]
    environment:
      <<: *env
      HGCR_EPISODES: "10"
