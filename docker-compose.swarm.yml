# Swarm mode: the overlay that `python -m services.up.swarm` merges over docker-compose.yml before it
# renders the stack file (docs/deploy.md, "Docker Swarm"; `make swarm-up`). Only what Swarm needs
# beyond the compose file:
#
# - the services that write runs/ (learner, editor) and those the actors dial (router, scheduler)
#   stay on the manager node, where ./runs is; the actors go wherever there is room;
# - an actor gets time to flush its chunks and announce them when `docker service scale` removes
#   it (SIGTERM, then SIGKILL after the grace period);
# - the router and the editor are dialled at their task's own address (DNS round robin) and publish
#   their ports on the manager's own address (host mode), not through a virtual IP and the ingress
#   mesh: both are one replica on the manager, remote clients dial the manager as with compose, and
#   the stack then runs where the kernel has no IPVS (the virtual IPs' load balancer), as here.

x-on-manager: &on-manager
  placement:
    constraints: ["node.role == manager"]

services:
  router:
    deploy:
      <<: *on-manager
      endpoint_mode: dnsrr
    ports:
      - target: ${ZENOH_PORT:-7447}
        published: ${ZENOH_PORT:-7447}
        mode: host
  editor:
    deploy:
      <<: *on-manager
      endpoint_mode: dnsrr
    ports:
      - target: ${EDITOR_PORT:-8080}
        published: ${EDITOR_PORT:-8080}
        mode: host
  scheduler:
    deploy: *on-manager
  learner:
    deploy: *on-manager
  actor:
    stop_grace_period: 60s
