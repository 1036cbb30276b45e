description: >-
  VILTA in generate mode (w/o VLE) — the VLM writes the risky car's future from the scene without being
  given T_base (not in the prompt, not drawn in its picture); post-processing is B-spline + LQR, the
  sigmoid fusion is skipped (fusing with T_base would hand it back).
env:
  edit_mode: generate
scheduler:
  ratio: 2
