#!/usr/bin/env bash
# Live cage editing and animation on CUDA (nerfstudio, gsplat and cagegs_ns installed).
#
#   benchmarks/gpu/edit.sh OUT_DIR [--sizes "100000 1000000"]
#
# Steps (each writes into OUT_DIR; a failed step is logged and the others still run):
#   1. bench_edit.py: one edit update (new cage -> Gaussians) at 100k and 1M Gaussians, eager,
#      graphed and float64 reference paths, plus the one-off precomputation (edit_cuda.json);
#   2. the editing, animation and viewer tests on CUDA: the edit core on both devices, the CUDA
#      video of ns-cage-animate, and the browser test of the viewer, which on CUDA also checks
#      that the rendered image changes (skipped where Chromium is missing) (pytest_edit.txt).
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "${1:?usage: edit.sh OUT_DIR [--sizes \"100000 1000000\"]}" && cd "$1" && pwd)
shift
SIZES="100000 1000000"
while [ $# -gt 0 ]; do
  case "$1" in
    --sizes) SIZES=$2; shift 2 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done
PY=${PYTHON:-python3}
LOG=$OUT_DIR/edit_log.txt
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
: > "$LOG"
step() {  # name command...
  local name=$1
  shift
  echo "== $name: $*" | tee -a "$LOG"
  "$@" >> "$LOG" 2>&1
  echo "$name exit $?" | tee -a "$LOG"
}
# shellcheck disable=SC2086
step bench_edit "$PY" benchmarks/bench_edit.py --device cuda --sizes $SIZES --out "$OUT_DIR/edit_cuda.json"
step tests "$PY" -m pytest -q -p no:cacheprovider tests/test_edit.py tests/test_animate.py \
  tests/test_viewer_browser.py --basetemp "$OUT_DIR/pytest_tmp" -s
grep -E "passed|failed|screenshots" "$LOG" > "$OUT_DIR/pytest_edit.txt" || true
tail -n 20 "$LOG"
