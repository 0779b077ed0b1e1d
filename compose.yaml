# The deployment, and the one place the topology is written: `hgcr up` plans its local processes from
# this file (services, environment, replicas, start order), so the two cannot drift.
#   docker compose up                                        # router, recorder, learner, 2 actors, NMPC demo worker, evaluator
#   docker compose up --scale actor=8 --scale nmpc_demo=2    # more workers
#   docker compose --profile oracle up --scale nmpc_demo=0   # scripted demonstrations instead of NMPC
#   docker compose --profile ui up                         # and the live page on http://127.0.0.1:8080
#   docker compose --profile validate up                   # and the validator: the best weights on the validation starts kept
#   HGCR_ROUTER_BIND=0.0.0.0 docker compose up               # let workers on other hosts reach the router
# Every hgcr service is configured only through environment variables (ZENOH_*, HGCR_*, RUST_LOG).
# Actors and demo workers take their worker id (and so their seed stream) from the container hostname.
name: hgcr

x-env: &env
  ZENOH_CONNECT: tcp/zenoh:7447
  HGCR_RUN: compose
  HGCR_TASK: diagonal-fold
  HGCR_MODE: simple
  HGCR_ENGINE: pybullet     # the cloth's physics of actors and NMPC workers, and the learner's: pybullet or mujoco (docs/sim.md)
  RUST_LOG: warn            # Zenoh's own log: a transport closed under load says so
  HGCR_JSON: "1"            # each service's summary at its exit as one JSON line (docker compose logs)
  OMP_NUM_THREADS: "1"      # one thread per process for torch and numpy: many processes share the cores
  MKL_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"

# a worker's stop: the episode in progress ends first; with the router gone one stop took 8 s,
# another over compose's default 10 s (a busy 2-core machine)
x-worker-grace: &worker_grace 30s

x-service: &service
  image: hgcr:latest        # built once, by the recorder's `build`
  pull_policy: never
  restart: on-failure       # a worker that lost its router or timed out waiting for weights comes back
  depends_on:
    zenoh:
      condition: service_healthy

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "127.0.0.1:8000"]
    ports:
      - "${HGCR_ROUTER_BIND:-127.0.0.1}:7447:7447"
    # the project's own router is the alternative where eclipse/zenoh cannot be pulled: the project's
    # image with command ["hgcr", "router", "--listen", "tcp/0.0.0.0:7447"] and the healthcheck
    # ["CMD", "hgcr", "ping", "--connect", "tcp/127.0.0.1:7447"] (docs/deploy.md)
    healthcheck:            # the admin space answers through the REST plugin once the router routes
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 2s
      timeout: 2s
      retries: 30
      start_period: 3s

  recorder:
    <<: *service
    build: .
    command: ["recorder"]
    environment:
      <<: *env
      HGCR_OUT: /data/logs
    volumes:
      - logs:/data/logs
    stop_grace_period: 30s

  learner:
    <<: *service
    command: ["learner"]
    environment:
      <<: *env
      HGCR_ALGO: "1"
      HGCR_CHECKPOINT_DIR: /data/checkpoints
      HGCR_CATCH_UP: '["/data/logs"]'   # what was sent while the learner was down, from the recorder's files
      HGCR_AWAIT_WORKERS: '["recorder"]'   # alive only once the log is: workers send only to a live learner
      HGCR_MIN_DEMOS: "10"   # demonstration transitions before H is fitted and the first weights go out
    volumes:
      - checkpoints:/data/checkpoints
      - logs:/data/logs:ro
    depends_on:
      zenoh:
        condition: service_healthy
      recorder:
        condition: service_started
    stop_grace_period: 60s

  actor:
    <<: *service
    command: ["actor"]
    environment:
      <<: *env
      HGCR_POLICY: learned
      HGCR_TEST_EVERY: "5"
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started
    deploy:
      mode: replicated      # the spec's default, written out: podman-compose scales only with it
      replicas: 2
    stop_grace_period: *worker_grace

  evaluator:                # the learner's policy from the held-out starts, live (docs/training.md)
    <<: *service
    command: ["evaluator"]
    environment:
      <<: *env
      HGCR_EVERY: "300"     # seconds between evaluations of the newest weights (50 starts each)
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started
    stop_grace_period: *worker_grace

  validator:                # profile `validate` (`hgcr up --validate`): the newest weights from the validation
    <<: *service            # starts, the best kept as checkpoints/validated.pt (docs/training.md)
    profiles: [validate]
    command: ["evaluator"]
    environment:
      <<: *env
      HGCR_SPLIT: validation
      HGCR_EVERY: "300"
      HGCR_KEEP: /data/checkpoints/validated.pt
    volumes:
      - checkpoints:/data/checkpoints
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started
    stop_grace_period: *worker_grace

  nmpc_demo:
    <<: *service
    command: ["nmpc-demo"]
    environment:
      <<: *env
      HGCR_EPISODES: "10"   # kept NMPC episodes per worker; each worker has its own seed stream
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started
    stop_grace_period: *worker_grace

  oracle_demo:              # scripted demonstrations (faster than NMPC, not the paper's)
    <<: *service
    profiles: [oracle]
    command: ["actor"]
    environment:
      <<: *env
      HGCR_POLICY: oracle
      HGCR_EPISODES: "10"
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started

  # Profile `ui` (docker compose --profile ui up, or `hgcr up --ui`): the run's live page on
  # http://127.0.0.1:8080 and its Foxglove bridge on ws://127.0.0.1:8765 (docs/ui.md).
    stop_grace_period: *worker_grace
  dashboard:
    <<: *service
    profiles: [ui]
    command: ["dashboard"]
    environment:
      <<: *env
      HGCR_HOST: 0.0.0.0      # inside the container; the ports below publish it on the host's loopback only
    ports:
      - "127.0.0.1:8080:8080"
      - "127.0.0.1:8765:8765"

  # Profile `real` (docker compose --profile real up): a robot cell on the same bus. As written it is
  # the dry run: the simulated UR5e (its overhead camera on the bus) folds with the learner's policy.
  # For a real cell (docs/real-robot.md): HGCR_DRIVER=ur5e with HGCR_UR_HOST / HGCR_RG2_HOST on the
  # gateway, HGCR_SOURCE=realsense with the camera pose file and the USB device on perception,
  # HGCR_RESET=operator on the robot actor, and every service on the cell's TLS router (`hgcr secure init`:
  # ZENOH_CONNECT=tls/…, ZENOH_USER, ZENOH_PASSWORD_FILE, ZENOH_TLS_ROOT_CA from a mounted secrets folder).
  robot_gateway:
    <<: *service
    profiles: [real]
    command: ["gateway"]
    environment:
      <<: *env
      HGCR_ROBOT: ur5e
      HGCR_DRIVER: sim
      HGCR_CAMERA: top
    stop_grace_period: 30s

  perception:
    <<: *service
    profiles: [real]
    command: ["perception"]
    environment:
      <<: *env
      HGCR_CAMERA: top
      HGCR_ROBOT: ur5e
      HGCR_SOURCE: bus
    # a RealSense: HGCR_SOURCE=realsense, HGCR_CAMERA_POSE=/data/cell/top.json, and
    # devices: ["/dev/bus/usb:/dev/bus/usb"]

  robot_actor:
    <<: *service
    profiles: [real]
    command: ["actor"]
    environment:
      <<: *env
      HGCR_ENV: robot
      HGCR_ROBOT: ur5e
      HGCR_CAMERA: top
      HGCR_RESET: sim
      HGCR_POLICY: learned
      HGCR_TEST_EVERY: "5"
    depends_on:
      zenoh:
        condition: service_healthy
      learner:
        condition: service_started
      robot_gateway:
        condition: service_started
      perception:
        condition: service_started
    stop_grace_period: *worker_grace

volumes:
  logs:
  checkpoints:
