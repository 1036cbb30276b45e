# Swarm mode: the overlay that `python -m services.up.swarm` merges over docker-compose.yml before it
# renders the stack file (docs/deploy.md, "Docker Swarm"; `make swarm-up`). Only what Swarm needs
# beyond the compose file:
#
# - the services that write runs/ (learner, editor) and those the actors dial (router, scheduler)
#   stay on the manager node, where ./runs is; the actors go wherever there is room;
# - an actor gets time to flush its chunks and announce them when `docker service scale` removes
#   it (SIGTERM, then SIGKILL after the grace period).

x-on-manager: &on-manager
  placement:
    constraints: ["node.role == manager"]

services:
  router:
    deploy: *on-manager
  editor:
    deploy: *on-manager
  scheduler:
    deploy: *on-manager
  learner:
    deploy: *on-manager
  actor:
    stop_grace_period: 60s
