#!/usr/bin/env bash
# The GPU path in five minutes (one H100, 16 cores): bev and vector learner updates/s on CUDA in
# fp32 and bf16, then `make train DEVICE=cuda OBS=bev` with 8 actors for 3 minutes; every figure in
# one JSON file (bench/gpu_check.json, or --out FILE). --dry-run: the same code on a CPU in seconds.
# benchmarks/gpu_check.py says what each figure is; on the GPU machine (no .venv there) it first
# installs .whl/ (benchmarks/gpu_wheels.sh). The procedure: docs/learning.md, "The GPU path".
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
if [[ ! -x $PY && -d .whl ]]; then
  # The GPU machine: its image's python3 holds torch (CUDA); what the image lacks comes as the
  # wheels of benchmarks/gpu_wheels.sh in .whl/ (that machine reaches no registry).
  site=${GPU_SITE:-/tmp/vilta-site}  # where the wheels go (a test puts them elsewhere)
  python3 -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target "$site" .whl/*.whl
  export PYTHONPATH=$site:$PWD${PYTHONPATH:+:$PYTHONPATH}
  PY=python3
fi
exec timeout --signal=INT --kill-after=60 "${GPU_CHECK_TIMEOUT_S:-300}" "$PY" -m benchmarks.gpu_check "$@"
