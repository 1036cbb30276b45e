description: >-
  VILTA with one challenging episode per 8 normal ones (the paper's x8, its best ratio in the "Ablation study results" table;
  the same run as `vilta`, named for the ablation rows).
scheduler:
  ratio: 8
