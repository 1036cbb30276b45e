description: >-
  VILTA without post-processing (w/o PP, the "Ablation study results" table) — the VLM's waypoints driven as they come, no
  B-spline, fusion or LQR; at x2, the ratio of the paper's ablations (they are compared with its x2 row).
env:
  postprocess_bspline: false
  postprocess_fusion: false
  postprocess_lqr: false
scheduler:
  ratio: 2
