#!/usr/bin/env bash
# Every GPU benchmark and test, in phases that can also be run one call at a time.
#
#   bash benchmarks/gpu/all.sh OUT_DIR [PHASE...]
#
# Phases (default: all of them, in this order); each writes into OUT_DIR/PHASE/ and appends
# "PHASE exit-code seconds" to OUT_DIR/phases.txt:
#   tests     the CUDA-marked tests (pytest -m cuda)                           ~2 min
#   fidelity  texture fidelity against exact ground truth (fidelity.sh)      ~10 min with 15k steps
#   e2e       the lego scene end to end: train, deform, render grids (e2e.sh)  ~6 min
#   speed     benchmarks/gpu/speed.sh          (when present)
#   edit      benchmarks/gpu/edit.sh           (when present)
#   scene     benchmarks/gpu/scene_capture.sh  (when present; on DATA_DIR/multiview/fruit_mattress)
# Needs nerfstudio, gsplat (and for fidelity moderngl with an EGL driver) installed; the data
# folder DATA_DIR (default: data) holds meshes/ and multiview/ as the phases' scripts describe.
set -uo pipefail
[ $# -ge 1 ] || { sed -n '2,17p' "$0"; exit 2; }
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "$1" && cd "$1" && pwd)
shift
PHASES=("$@")
[ ${#PHASES[@]} -gt 0 ] || PHASES=(tests fidelity e2e speed edit scene)
G=benchmarks/gpu
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT_DIR/gpu.txt"

run_phase() {  # name command...
  local name=$1 t=$(date +%s)
  shift
  mkdir -p "$OUT_DIR/$name"
  echo "== $name: $*"
  "$@"
  local rc=$?
  echo "$name $rc $(( $(date +%s) - t ))" | tee -a "$OUT_DIR/phases.txt"
}
optional() {  # name script [args...]: runs "script OUT_DIR/name args..." when the script exists
  local name=$1 script=$2
  shift 2
  if [ -f "$script" ]; then run_phase "$name" bash "$script" "$OUT_DIR/$name" "$@"; else echo "$name: $script not present, skipped" | tee -a "$OUT_DIR/phases.txt"; fi
}
for p in "${PHASES[@]}"; do
  case $p in
    tests) run_phase tests bash -c "python3 -m pytest -q -p no:cacheprovider -m cuda tests > '$OUT_DIR/tests/pytest_cuda.txt' 2>&1; rc=\$?; tail -n 3 '$OUT_DIR/tests/pytest_cuda.txt'; exit \$rc" ;;
    fidelity) run_phase fidelity bash $G/fidelity.sh "$OUT_DIR/fidelity" ;;
    e2e) run_phase e2e bash $G/e2e.sh "$OUT_DIR/e2e" ;;
    speed) optional speed $G/speed.sh ;;
    edit) optional edit $G/edit.sh ;;
    scene) optional scene $G/scene_capture.sh "${DATA_DIR:-data}/multiview/fruit_mattress" ;;
    *) echo "unknown phase $p (known: tests fidelity e2e speed edit scene)" | tee -a "$OUT_DIR/phases.txt" ;;
  esac
done
