description: >-
  vilta-x2 with learned threat selection only (a bandit over the maneuver table's threats, rewarded
  by the ego's avoidable failures, services/threat_bandit.py); the ratio stays x2.
scheduler:
  ratio: 2
  learned_threats: true
