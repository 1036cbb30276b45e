description: >-
  `sac` with the learner's forward passes in bf16 (PRECISION=bf16; weights, Adam and losses stay fp32):
  the learning issue's fp32-against-bf16 comparison, same seeds and budget as `sac`.
scheduler:
  ratio: 0
learner:
  precision: bf16
