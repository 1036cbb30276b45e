description: >-
  VILTA with joint encounters (beyond the paper, which names one risky agent per encounter as its
  first limitation): `vilta-x2` with two risky agents planted, triggered and edited together in each
  challenging episode (for example the car ahead braking hard while a neighbour cuts in).
env:
  max_risky_agents: 2
scheduler:
  ratio: 2
