#!/usr/bin/env bash
# Before a GPU machine's call, here: the wheels of benchmarks/gpu_wheels.txt (what the machine's
# image lacks) for its Python into .whl/, which .git/info/exclude keeps out of git; the machine
# reaches no registry, so the call carries them and benchmarks/gpu_check.sh installs them there.
# It ends by saying how much of the tree would travel (the device tool takes 64 MiB at most).
# The whole procedure: docs/learning.md, "The GPU path".
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
exclude=$(git rev-parse --git-path info/exclude)
grep -qx '/.whl/' "$exclude" 2>/dev/null || echo '/.whl/' >>"$exclude"
rm -rf .whl && mkdir .whl
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 \
  manylinux1_x86_64 any; do platforms+=(--platform "$p"); done
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --implementation cp \
  --python-version "${GPU_PYTHON:-3.12}" "${platforms[@]}" -d .whl -r benchmarks/gpu_wheels.txt \
  2> >(grep -v "is ignored: it is neither" >&2)
wanted=$(grep -cv '^\(#\|$\)' benchmarks/gpu_wheels.txt)
got=$(find .whl -type f -name '*.whl' | wc -l)
[[ $got -eq $wanted ]] || { echo "gpu_wheels: $got wheels for $wanted requirements" >&2; exit 1; }
mib() { awk '{s += $1} END {printf "%.1f", s / 1048576}'; }
files() { git ls-files -z --cached --others --exclude-standard "$@" | xargs -0 du -b 2>/dev/null | mib; }
tree=$(files) reports=$(files reports) wheels=$(du -b .whl/*.whl | mib)
travels=$(awk -v t="$tree" -v r="$reports" -v w="$wheels" 'BEGIN {printf "%.1f", t - r + w}')
echo "gpu_wheels: $got wheels, $wheels MiB, in .whl/. The tree is $tree MiB, $reports MiB of it reports/:"
echo "  with reports/ moved aside and .whl carried, $travels MiB travels (64 MiB at most)"
