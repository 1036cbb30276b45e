description: >-
  VILTA without the following reward (w/o FR, the "Ablation study results" table) — reward_beta set to 0; at x2, the ratio of
  the paper's ablations (they are compared with its x2 row).
env:
  reward_beta: 0.0
scheduler:
  ratio: 2
