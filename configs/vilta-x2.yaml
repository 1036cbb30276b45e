description: >-
  VILTA as in the paper's main table (the "Performance comparison with several baselines" table) and the x2 row of the "Ablation study results" table — one challenging
  episode per 2 normal ones, the paper's "default 1:2 scenario alternation ratio".
scheduler:
  ratio: 2
