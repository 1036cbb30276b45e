description: >-
  CAT-style baseline at the paper's default ratio (x2), the fair partner of vilta-x2: the paper pairs
  CAT with VILTA at its "default 1:2 scenario alternation ratio" and keeps all other conditions
  identical. The same resampling pick as configs/cat.yaml (executed by the LQR alone); `cat` (x8)
  stays the partner of `vilta` (x8).
env:
  postprocess_bspline: false
  postprocess_fusion: false
  postprocess_lqr: true
scheduler:
  ratio: 2
editor:
  backend: resample
