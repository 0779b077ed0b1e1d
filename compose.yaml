# The deployment: a pinned Zenoh router and one service per folder of services/.
# Every service is configured only through environment variables (ZENOH_*, HGCR_*).
#   docker compose up                                  # router, learner, 2 actors, demo worker, recorder
#   docker compose up --scale actor=8 --scale nmpc_demo=2
# Actors and demo workers take their worker id (and so their seed stream) from the container hostname.
name: hgcr

x-run: &run
  ZENOH_CONNECT: tcp/zenoh:7447
  HGCR_RUN: compose
  HGCR_TASK: diagonal-fold
  HGCR_MODE: simple

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"

  recorder:
    image: hgcr:latest
    build: .
    command: ["recorder"]
    environment:
      <<: *run
      HGCR_OUT: /data/logs
    volumes:
      - logs:/data/logs
    depends_on: [zenoh]
    stop_grace_period: 30s

  learner:
    image: hgcr:latest
    build: .
    command: ["learner"]
    environment:
      <<: *run
      HGCR_ALGO: "1"
      HGCR_CHECKPOINT_DIR: /data/checkpoints
      HGCR_CATCH_UP: '["/data/logs"]'   # what was sent while the learner was down, from the recorder's files
      HGCR_MIN_DEMOS: "20"
    volumes:
      - checkpoints:/data/checkpoints
      - logs:/data/logs:ro
    depends_on: [zenoh, recorder]
    stop_grace_period: 60s

  actor:
    image: hgcr:latest
    build: .
    command: ["actor"]
    environment:
      <<: *run
      HGCR_POLICY: learned
    depends_on: [learner]
    deploy:
      replicas: 2

  nmpc_demo:
    image: hgcr:latest
    build: .
    command: ["nmpc-demo"]
    environment:
      <<: *run
      HGCR_EPISODES: "50"   # kept NMPC episodes per worker; each worker has its own seed stream
    depends_on: [learner]
    restart: "no"

volumes:
  logs:
  checkpoints:
