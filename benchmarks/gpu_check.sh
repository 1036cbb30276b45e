#!/usr/bin/env bash
# The GPU path in five minutes (one H100, 16 cores): bev and vector learner updates/s on CUDA in
# fp32 and bf16, then `make train DEVICE=cuda OBS=bev` with 8 actors for 3 minutes; every figure in
# one JSON file (bench/gpu_check.json, or --out FILE). --dry-run: the same code on a CPU in seconds.
# benchmarks/gpu_check.py says what each figure is.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
exec timeout --signal=INT --kill-after=60 "${GPU_CHECK_TIMEOUT_S:-300}" "$PY" -m benchmarks.gpu_check "$@"
