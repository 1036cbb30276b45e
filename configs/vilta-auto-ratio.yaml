description: >-
  vilta-x2 with the adaptive ratio only (R moves between x1 and x16 from the ego's recent outcomes,
  starting at x2, services/adaptive_ratio.py); the risky agent is placed by the table's fixed weights.
scheduler:
  ratio: 2
  adaptive_ratio: true
