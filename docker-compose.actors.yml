# Actors on another machine: they join the router of the main host (docker-compose.yml with the
# production overlay docker-compose.prod.yml) as the Zenoh user vilta-actor, whose ACL
# (deploy/zenoh/router.json5) lets them do exactly the actor loop. docs/deploy.md, "Beyond one machine", shows the topology.
#
#   # on each actor machine, with the image (docker load / a registry: VILTA_IMAGE) and in .env or exported:
#   ZENOH_CONNECT=tcp/<main-host>:7447 ZENOH_ACTOR_PASSWORD=<actor password> \
#     docker compose -f docker-compose.actors.yml up -d --scale actor=8
#
# The actor service is the one of docker-compose.yml (tests/services/test_compose.py keeps them equal)
# without its dependencies on the main host's services: an actor waits for the router itself
# (retrying), runs T_base when no editor answers in time, and holds its chunks while no learner lives.
# The same file runs without Docker too: python -m services.up -f docker-compose.actors.yml.

name: vilta-actors

services:
  actor:
    image: ${VILTA_IMAGE:-vilta:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX_URL: ${TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}
        PIP_FIND_LINKS: ${PIP_FIND_LINKS:-}
      network: ${BUILD_NETWORK:-default}
    init: true
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: "3"
    command: ["python", "-m", "actors"]
    deploy:
      replicas: ${ACTORS:-2}
    environment:
      VILTA_UID: ${UID:-}
      VILTA_GID: ${GID:-}
      LOG_LEVEL: ${LOG_LEVEL:-INFO}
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
      # The main host's router: its address as this machine reaches it (its published port).
      ZENOH_CONNECT: ${ZENOH_CONNECT:?set ZENOH_CONNECT to the main host's router, e.g. tcp/10.0.0.5:7447}
      ZENOH_USER: vilta-actor
      ZENOH_PASSWORD: ${ZENOH_ACTOR_PASSWORD:?set ZENOH_ACTOR_PASSWORD (the vilta-actor password of the main host's router)}
    extra_hosts:
      # The Docker host itself, for a router published on this same machine (the two-project test).
      - "host.docker.internal:host-gateway"
    restart: on-failure
