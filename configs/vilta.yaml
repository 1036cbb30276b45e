description: >-
  VILTA, the paper's method — the risky car's future edited by the configured backend (scripted by
  default), one challenging episode per 8 normal ones (x8: the paper's best ratio, the "Ablation study results" table, and
  `make train`'s RATIO default; the paper's main table used x2, see `vilta-x2`).
scheduler:
  ratio: 8
