description: >-
  VILTA as in the paper's main table (Tab. main) and the x2 row of Tab. ablation — one challenging
  episode per 2 normal ones, the paper's "default 1:2 scenario alternation ratio".
scheduler:
  ratio: 2
