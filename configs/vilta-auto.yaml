description: >-
  VILTA beyond the paper — vilta-x2 with both adaptive parts on: learned threat selection (a bandit
  over the maneuver table's threats, rewarded by the ego's avoidable failures, draws each challenging
  episode's risky agent and maneuver) and the adaptive ratio (the scheduler moves R between x1 and
  x16 from the ego's recent outcomes, starting at x2). services/threat_bandit.py,
  services/adaptive_ratio.py.
scheduler:
  ratio: 2
  learned_threats: true
  adaptive_ratio: true
