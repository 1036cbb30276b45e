# VILTA: the whole training topology, one image for every service (docs/architecture.md "How a run starts and ends").
#
#   docker compose up --build                            # a finite run (STEPS), ends as `make train` does
#   docker compose up -d --build && docker compose wait --down-project learner   # detached: the learner's exit code
#   docker compose up --scale actor=4                    # more actors
#   .venv/bin/python -m services.up                      # the same file as local processes, no Docker (make train / make up)
#
# Settings reach the services through ${VAR:-default} interpolation from the shell or from `.env`
# (copy .env.example; never write a secret into this file). Ports are variables too, so tests and
# parallel runs on one host can pick free ones. Production (Zenoh auth + access control):
# docker-compose.prod.yml; actors on other machines: docker-compose.actors.yml; see docs/deploy.md.
#
# Runs on Docker Engine 20.10 (Debian stable) and current engines with Compose v2: no keys that need
# a newer engine (healthcheck start_interval needs Engine 25, so the intervals are short instead).

name: vilta

x-image: &image
  image: ${VILTA_IMAGE:-vilta:latest}
  # tini as PID 1: signals reach the service, zombies are reaped.
  init: true
  # The CPUs it may use; empty = any. `make train` pins the learner to cores of its own on a
  # CPU learner (LEARNER_CPUS, below) and the rest here (PIN_CPUS, proto/cpus.py).
  cpuset: ${WORKER_CPUS:-}
  # Bounded container logs (Docker's default json-file log grows without limit).
  logging:
    driver: json-file
    options:
      max-size: 10m
      max-file: "3"

# The entrypoint (deploy/entrypoint.py) runs each service as the host's user: UID/GID when exported or
# in .env (bash does not export UID), else the owner of ./runs, else the owner of this project, so
# checkpoints, edit logs and summaries are the user's files.
x-user: &user
  VILTA_UID: ${UID:-}
  VILTA_GID: ${GID:-}
  # How much every service logs (DEBUG, INFO, WARNING, ...; proto/logs.py).
  LOG_LEVEL: ${LOG_LEVEL:-INFO}

services:
  router:
    <<: *image
    # The one build (every service runs this image; compose builds it once, before starting any).
    build:
      context: .
      args:
        # Today's defaults; override for mirrors and offline machines (docs/deploy.md, "The image").
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        # Empty = pip's default index.
        TORCH_INDEX_URL: ${TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}
        PIP_FIND_LINKS: ${PIP_FIND_LINKS:-}
      # `host` where a wheel server or proxy listens on the build machine's loopback.
      network: ${BUILD_NETWORK:-default}
    command: ["python", "-m", "services.router"]
    environment:
      <<: *user
      ZENOH_LISTEN: tcp/0.0.0.0:${ZENOH_PORT:-7447}
      # Exit 0 on the learner's `stop` after a finished run: `docker compose up` ends with the run.
      VILTA_EXIT_ON_STOP: "1"
      # Where the healthcheck looks for the router (the router itself dials nobody).
      ZENOH_CONNECT: tcp/127.0.0.1:${ZENOH_PORT:-7447}
    ports:
      - "${ZENOH_PORT:-7447}:${ZENOH_PORT:-7447}"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "zenoh", "--quiet", "--timeout", "2"]
      interval: 2s
      timeout: 10s
      retries: 15
      # Generous: on a loaded machine a Python service takes minutes to import (failures in the
      # start period do not count; the first pass is healthy, however early).
      start_period: 60s
    restart: on-failure

  editor:
    <<: *image
    command: ["python", "-m", "editor_service", "--host", "0.0.0.0", "--port", "${EDITOR_PORT:-8080}"]
    environment:
      <<: *user
      # Empty = unset: the CONFIG's editor section, else the service's default (scripted).
      VILTA_EDITOR_BACKEND: ${BACKEND:-}
      CONFIG: ${CONFIG:-}
      VILTA_VLM_MODEL:
      VILTA_VLM_TEMPERATURE:
      VILTA_VLM_THINKING_BUDGET:
      VILTA_VLM_THINKING_LEVEL:
      VILTA_VLM_REASONING_EFFORT:
      VILTA_PRICE_INPUT_PER_MTOK:
      VILTA_PRICE_OUTPUT_PER_MTOK:
      GEMINI_API_KEY:
      OPENAI_API_KEY:
      VILTA_OPENAI_URL:
      VILTA_GEMINI_URL:
      VILTA_VLM_TIMEOUT_S:
      VILTA_VLM_CONCURRENCY:
      VILTA_VLM_RETRIES:
      VILTA_REPLAY_LOG:
      VILTA_KEEP_EDITS:
      VILTA_MAX_BODY_BYTES:
      VILTA_ZENOH_DRAIN_S:
      VILTA_API_TOKEN:
      # Empty = the run's own log, <RUNS_DIR>/<RUN_ID>/edits.jsonl; without RUN_ID the editor follows
      # the run the learner names (its liveliness token, proto/runs.py).
      VILTA_EDIT_LOG: ${VILTA_EDIT_LOG:-}
      RUN_ID:
      RUNS_DIR:
      ZENOH_CONNECT: tcp/router:${ZENOH_PORT:-7447}
      VILTA_EXIT_ON_STOP: "1"
    ports:
      - "${EDITOR_PORT:-8080}:${EDITOR_PORT:-8080}"
    volumes:
      - ./runs:/app/runs
      # Read-only, for its owner only: the entrypoint runs the service as the project's owner
      # when UID is not given and Docker has just created ./runs (as root).
      - ./docker-compose.yml:/app/deploy/project-owner:ro
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "http", "--quiet", "http://127.0.0.1:${EDITOR_PORT:-8080}/readyz"]
      interval: 2s
      timeout: 10s
      retries: 15
      start_period: 120s
    depends_on:
      router:
        condition: service_healthy
    restart: on-failure

  scheduler:
    <<: *image
    command: ["python", "-m", "services.scheduler"]
    environment:
      <<: *user
      # Empty = unset: the CONFIG's scheduler section, else the defaults (RATIO 8, MAPS town-a).
      RATIO: ${RATIO:-}
      SEED: ${SEED:-0}
      MAPS: ${MAPS:-}
      CONFIG: ${CONFIG:-}
      # Learned threat selection and the adaptive ratio (true/false; empty = the CONFIG's, else off:
      # CONFIG=vilta-auto turns both on).
      LEARNED_THREATS: ${LEARNED_THREATS:-}
      ADAPTIVE_RATIO: ${ADAPTIVE_RATIO:-}
      # Their tuning and the training starts' speed, unset unless given (services/scheduler.py
      # SchedulerSettings has every setting the scheduler reads; tests/services/test_compose.py holds
      # this list to it).
      THREAT_FLOOR:
      THREAT_TEMPERATURE:
      THREAT_DISCOUNT:
      RATIO_MIN:
      RATIO_MAX:
      RATIO_RC_MARGIN:
      RATIO_CRASH_TARGET:
      RATIO_WINDOW:
      RATIO_MIN_CHALLENGING:
      RATIO_DECIDE_EVERY:
      START_SPEED_MAX_KMH:
      # Learned threat selection's and the adaptive ratio's state, read back on RESUME.
      SCHEDULER_STATE: ${SCHEDULER_STATE:-${RUNS_DIR:-runs}/${RUN_ID:-local}/scheduler.json}
      RESUME:
      ZENOH_CONNECT: tcp/router:${ZENOH_PORT:-7447}
    volumes:
      - ./runs:/app/runs
      # Read-only, for its owner only: as the editor's and the learner's (the state file is the user's).
      - ./docker-compose.yml:/app/deploy/project-owner:ro
    depends_on:
      router:
        condition: service_started
    restart: on-failure

  learner:
    <<: *image
    command: ["python", "-m", "learner"]
    cpuset: ${LEARNER_CPUS:-}
    environment:
      <<: *user
      OBS: ${OBS:-vector}
      DEVICE: ${DEVICE:-auto}
      SEED: ${SEED:-0}
      CONFIG: ${CONFIG:-}
      # Unset unless given (the learner's own defaults apply): a bare key passes the variable through.
      # STEPS too, so `docker compose up` and `make train` run the learner's default budget (or the
      # CONFIG's), 0 = no limit.
      STEPS:
      PRECISION:
      LEARNING_STARTS:
      RESUME:
      RUN_ID:
      RUNS_DIR:
      TORCH_THREADS:
      PARALLEL_UPDATE:
      # SAC's and the learner loop's settings (docs/learning.md), unset unless given.
      LR:
      LR_END:
      LR_DECAY_STEPS:
      GAMMA:
      TAU:
      BUFFER_SIZE:
      BATCH_SIZE:
      TRAIN_EVERY:
      GRADIENT_STEPS:
      ALPHA_INIT:
      FEATURES:
      HIDDEN:
      MAX_POLICY_LAG:
      CHECKPOINT_EVERY:
      BROADCAST_EVERY_S:
      LOG_EVERY_S:
      DRAIN_GRACE_S:
      PROGRESS:
      ZENOH_CONNECT: tcp/router:${ZENOH_PORT:-7447}
    volumes:
      - ./runs:/app/runs
      # Read-only, for its owner only: the entrypoint runs the service as the project's owner
      # when UID is not given and Docker has just created ./runs (as root).
      - ./docker-compose.yml:/app/deploy/project-owner:ro
    depends_on:
      router:
        condition: service_healthy

  actor:
    <<: *image
    command: ["python", "-m", "actors"]
    deploy:
      replicas: ${ACTORS:-2}
    environment:
      <<: *user
      ENVS_PER_ACTOR: ${ENVS_PER_ACTOR:-2}
      OBS: ${OBS:-vector}
      CONFIG: ${CONFIG:-}
      SEED: ${SEED:-0}
      TORCH_THREADS: ${ACTOR_TORCH_THREADS:-1}
      EDIT_DEADLINE_S:
      ACTOR_NICE:
      CHUNK_STEPS:
      MAX_BUFFERED_CHUNKS:
      SCHEDULE_TIMEOUT_S:
      STATS_EVERY_S:
      ZENOH_CONNECT: tcp/router:${ZENOH_PORT:-7447}
    depends_on:
      router:
        condition: service_healthy
      scheduler:
        condition: service_started
      learner:
        condition: service_started
      editor:
        condition: service_healthy
    restart: on-failure
