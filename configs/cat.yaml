description: >-
  CAT-style baseline — the risky car's future resampled (many candidate futures, the one most likely to
  collide with the ego's path kept). Not DenseTNT: our candidates come from the map's lane paths and a
  CTRV grid. The pick is executed by the LQR alone (no B-spline, no fusion with T_base: those are
  VILTA's editing stages): replayed as they are, 35 of 38 picks in town-a scenes broke a motion limit
  (lane polylines have corners, CTRV candidates start turning at once); the LQR moves them <= 0.4 m (p90).
env:
  postprocess_bspline: false
  postprocess_fusion: false
  postprocess_lqr: true
scheduler:
  ratio: 8
editor:
  backend: resample
