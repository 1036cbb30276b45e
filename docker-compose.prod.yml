# Production overlay: Zenoh user/password authentication and access control on the router.
#
#   docker compose -f docker-compose.yml -f docker-compose.prod.yml up -d
#
# Needs, in .env or the environment (see .env.example):
#   ZENOH_CREDENTIALS_FILE   a file of `user:password` lines, outside the repository, with the two
#                            users of deploy/zenoh/router.json5: vilta-service and vilta-actor
#   ZENOH_SERVICE_PASSWORD   vilta-service's password (editor, scheduler, learner, the healthcheck)
#   ZENOH_ACTOR_PASSWORD     vilta-actor's password (actors: transitions, edits, schedule, policy,
#                            control and their liveliness token, nothing more)
# The credentials file must be readable by the user the services run as (UID, see .env.example).
# Actors on other machines: docker-compose.actors.yml (ZENOH_CONNECT=tcp/<this host>:7447 and the
# actor password; docs/deploy.md, "Production profile"). Local runs (services.up, plain docker compose up) go without.

services:
  router:
    environment:
      ZENOH_CONFIG: /app/deploy/zenoh/router.json5
      # The healthcheck's own client session has to authenticate too.
      ZENOH_USER: vilta-service
      ZENOH_PASSWORD: ${ZENOH_SERVICE_PASSWORD:?set ZENOH_SERVICE_PASSWORD (see docker-compose.prod.yml)}
    secrets:
      - source: zenoh_credentials
        target: zenoh_credentials

  # Restart policies stay docker-compose.yml's on-failure: a crash restarts a service, the clean exit
  # at the end of a finished run (VILTA_EXIT_ON_STOP) does not (unless-stopped would restart the
  # editor after the run, dialling a router that has gone, and hold up `docker compose down`).
  editor:
    environment:
      ZENOH_USER: vilta-service
      ZENOH_PASSWORD: ${ZENOH_SERVICE_PASSWORD:?set ZENOH_SERVICE_PASSWORD (see docker-compose.prod.yml)}

  scheduler:
    environment:
      ZENOH_USER: vilta-service
      ZENOH_PASSWORD: ${ZENOH_SERVICE_PASSWORD:?set ZENOH_SERVICE_PASSWORD (see docker-compose.prod.yml)}

  learner:
    environment:
      ZENOH_USER: vilta-service
      ZENOH_PASSWORD: ${ZENOH_SERVICE_PASSWORD:?set ZENOH_SERVICE_PASSWORD (see docker-compose.prod.yml)}

  actor:
    environment:
      ZENOH_USER: vilta-actor
      ZENOH_PASSWORD: ${ZENOH_ACTOR_PASSWORD:?set ZENOH_ACTOR_PASSWORD (see docker-compose.prod.yml)}

secrets:
  zenoh_credentials:
    # Mounted at /run/secrets/zenoh_credentials, where deploy/zenoh/router.json5 reads it.
    file: ${ZENOH_CREDENTIALS_FILE:?set ZENOH_CREDENTIALS_FILE to a user:password file (see docker-compose.prod.yml)}
