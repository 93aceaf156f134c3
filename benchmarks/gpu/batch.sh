#!/usr/bin/env bash
# Jobs per minute of ns-cage-batch (one warm worker per GPU) against fresh ns-cage-deform
# processes, side by side (nerfstudio, gsplat and cagegs_ns installed; Ray for the ray side).
#
#   benchmarks/gpu/batch.sh OUT_DIR [--device cpu] [--small]
#
# bench_batch.py: 20 jobs of a 200k-Gaussian splatfacto run (fresh processes, then one
# ns-cage-batch command), then 5 of them through --backend ray on a local Ray instance when Ray is
# installed (batch.json); JOBS sets the count of 20. --small runs 4 jobs of 20k Gaussians at the
# preview preset, to check the script on a CPU first. OUT_DIR gets batch.json and batch_log.txt only.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "${1:?usage: batch.sh OUT_DIR [--device cpu] [--small]}" && cd "$1" && pwd)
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
LOG=$OUT_DIR/batch_log.txt
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
if [ "$SMALL" = 1 ]; then
  ARGS="--n 20000 --jobs 4 --preset preview --ray-jobs 2"
else
  ARGS="--n 200000 --jobs ${JOBS:-20} --preset default --ray-jobs 5"
fi
ORDER=fresh,warm
$PY -c "import ray" 2>/dev/null && ORDER=fresh,warm,ray
echo "== batch.sh device=$DEVICE small=$SMALL order=$ORDER $(date -u +%FT%TZ) load $(cat /proc/loadavg 2>/dev/null)" | tee "$LOG"
[ "$DEVICE" = cuda ] && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee -a "$LOG"
# shellcheck disable=SC2086
$PY benchmarks/bench_batch.py --device "$DEVICE" $ARGS --order "$ORDER" --out "$OUT_DIR/batch.json" 2>&1 | tee -a "$LOG"
rc=${PIPESTATUS[0]}
echo "== done $(date -u +%FT%TZ) rc=$rc" | tee -a "$LOG"
exit "$rc"
