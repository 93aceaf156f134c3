#!/usr/bin/env bash
# Speed of the command as a user sees it (CUDA by default; nerfstudio, gsplat and cagegs_ns
# installed, ns-cage-deform on PATH or beside the interpreter).
#
#   benchmarks/gpu/speed.sh OUT_DIR [--device cpu] [--small]
#
# Steps (each writes its JSON into OUT_DIR; a failed step is logged and the others still run):
#   1. bench_cli.py: the real command in a fresh process at 200k and 1M Gaussians (--load-ply and
#      --load-config, the run written), interpreter + imports + each stage + the write, with an
#      import-time profile (cli.json);
#   2. bench_warm.py: the same 200k job (the run written) three times in one process through the
#      library API (cold, then warm; warm.json);
#   3. bench_cold_start.py: a fresh process phase by phase (CUDA context, kernel load, template fit,
#      first MVC, network, optimiser, first steps, graph capture, first deformation; cold_start.json);
#   4. bench_paper.py: the paper's settings against ours at 200k, fresh process each (paper.json).
# --small runs 10k / 20k Gaussians with short learning, to check the script on a CPU first.
# Inputs and outputs of the runs go to a temporary folder (WORK, removed at the end); OUT_DIR gets
# the JSON files and speed_log.txt only.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "${1:?usage: speed.sh OUT_DIR [--device cpu] [--small]}" && cd "$1" && pwd)
shift
DEVICE=cuda
SMALL=0
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --small) SMALL=1; shift ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done
PY=${PYTHON:-python3}
WORK=${WORK:-$(mktemp -d /tmp/cagegs_speed_XXXXXX)}
LOG=$OUT_DIR/speed_log.txt
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
if [ "$SMALL" = 1 ]; then
  SIZES="10000 20000"; N=10000
  EXTRA="--learn.num-steps 30 --learn.refine-steps 10"
  COLD_STEPS="--steps 30 --refine-steps 10"
else
  SIZES="200000 1000000"; N=200000
  EXTRA=""
  COLD_STEPS=""
fi
FAILED=""
step() {  # name, command...
  local name=$1; shift
  echo "== $name: $*" | tee -a "$LOG"
  if ! "$@" 2>&1 | tee -a "$LOG"; then
    echo "== $name FAILED" | tee -a "$LOG"
    FAILED="$FAILED $name"
  fi
}
echo "== speed.sh device=$DEVICE small=$SMALL work=$WORK $(date -u +%FT%TZ) load $(cat /proc/loadavg 2>/dev/null)" | tee "$LOG"
[ "$DEVICE" = cuda ] && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee -a "$LOG"

step cli $PY benchmarks/bench_cli.py --device "$DEVICE" --n $SIZES --cases ply config --importtime \
  --extra "$EXTRA" --work-dir "$WORK/cli" --out "$OUT_DIR/cli.json"
CONFIG=$(cat "$WORK/cli/config_$N.txt" 2>/dev/null || true)
if [ -n "$CONFIG" ]; then
  # shellcheck disable=SC2086
  step warm $PY benchmarks/bench_warm.py --device "$DEVICE" --config "$CONFIG" --target "$WORK/cli/target.obj" \
    $COLD_STEPS --out "$OUT_DIR/warm.json"
else
  echo "== warm skipped: no run was made by the cli step" | tee -a "$LOG"; FAILED="$FAILED warm"
fi
# shellcheck disable=SC2086
step cold_start $PY benchmarks/bench_cold_start.py --device "$DEVICE" --n $N $COLD_STEPS \
  --out "$OUT_DIR/cold_start.json"
step paper $PY benchmarks/bench_paper.py --device "$DEVICE" --n $N --extra "$EXTRA" \
  --work-dir "$WORK/paper" --out "$OUT_DIR/paper.json"

rm -rf "$WORK"
echo "== done $(date -u +%FT%TZ); failed:${FAILED:- none}" | tee -a "$LOG"
[ -z "$FAILED" ]
