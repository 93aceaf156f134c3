#!/usr/bin/env bash
# Texture fidelity against exact ground truth (GPU; needs nerfstudio, gsplat and moderngl with EGL).
#
#   bash benchmarks/gpu/fidelity.sh OUT_DIR
#
#   1. renders each textured mesh (unlit, moderngl over EGL) from VIEWS views at SIZE² into a
#      nerfstudio dataset (benchmarks/gpu/fidelity.py dataset),
#   2. trains splatfacto on each (all at once, black background, frame kept) for ITERS steps, with
#      splatfacto's resolution schedule scaled to ITERS (full resolution from 40 % of the steps, as
#      its defaults do at 15,000) and densification until half of them; a run stops when its last
#      checkpoint is written, or after TRAIN_SECONDS (the latest checkpoint, saved every 1000 steps,
#      is then used and the shortfall reported),
#   3. deforms mesh and splat by each known cage map (an exact affine one among them) and compares
#      every method against the deformed mesh (benchmarks/gpu/fidelity.py evaluate); the result says
#      whether it bounds itself (no row above the ceiling by more than 1 dB, the affine row on it)
#      and whether each source converged (steps reached, full resolution, train-view ceiling).
# OUT_DIR receives fidelity_<gpu>_<SIZE>px.{json,md}, fidelity_<object>_<SIZE>px.png (error maps) and
# the log.
# Settings (environment): MESHES ("name=mesh-file-or-procedural:box ..."; default: the Cesium milk
# truck of DATA_DIR and the procedural box), DATA_DIR (folder with meshes/car/khronos_CesiumMilkTruck.glb,
# default data), WORK_DIR (datasets and runs, default /tmp/cagegs_fidelity; each setting has its own
# folders), VIEWS (150), SIZE (512), ITERS (15000), TRAIN_SECONDS (3600), TEST_VIEWS (24),
# RES_SCHEDULE (ITERS / 5; another value, e.g. splatfacto's 3000, is added to the file names),
# RASTERIZE_MODE (classic, splatfacto's default; antialiased trains and renders with Mip-Splatting's 2D
# filter, added to the file names), FINER_EDGE (0.015: the mesh refined again for the finer ground
# truth; 0 turns it off), EVAL_ARGS
# (more evaluate options, e.g. --grids for a picture grid per deformation), WHEELS (folder of
# moderngl and glcontext wheels installed when moderngl is missing; default .whl).
set -uo pipefail
[ $# -ge 1 ] || { echo "usage: $0 OUT_DIR" >&2; exit 2; }
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "$1" && cd "$1" && pwd)
W=${WORK_DIR:-/tmp/cagegs_fidelity}
D=${DATA_DIR:-data}
MESHES=${MESHES:-"truck=$D/meshes/car/khronos_CesiumMilkTruck.glb box=procedural:box"}
VIEWS=${VIEWS:-150} SIZE=${SIZE:-512} ITERS=${ITERS:-15000} TEST_VIEWS=${TEST_VIEWS:-24}
TRAIN_SECONDS=${TRAIN_SECONDS:-3600} FINER_EDGE=${FINER_EDGE:-0.015}
# splatfacto doubles the training resolution twice, every RES_SCHEDULE steps: full size from 2/5 of ITERS
RES_SCHEDULE=${RES_SCHEDULE:-$(( ITERS / 5 > 1 ? ITERS / 5 : 1 ))}
RASTERIZE_MODE=${RASTERIZE_MODE:-classic}
TAG=${VIEWS}v${SIZE}px
OUT_TAG=${SIZE}px
[ "$RES_SCHEDULE" -eq $(( ITERS / 5 > 1 ? ITERS / 5 : 1 )) ] || OUT_TAG=${SIZE}px_r$RES_SCHEDULE
RUN_SUFFIX=""
[ "$RASTERIZE_MODE" = classic ] || { OUT_TAG=${OUT_TAG}_$RASTERIZE_MODE; RUN_SUFFIX=_$RASTERIZE_MODE; }
LOG=$OUT_DIR/fidelity_log.txt
T0=$(date +%s)
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
mkdir -p "$W"
# moderngl from local wheels when it is missing (WHEELS, default .whl: a folder of moderngl and glcontext wheels)
if ! python3 -c "import moderngl" 2> /dev/null && ls "${WHEELS:-.whl}"/moderngl-*.whl > /dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --target "$W/pylib" "${WHEELS:-.whl}"/moderngl-*.whl \
    "${WHEELS:-.whl}"/glcontext-*.whl 2>&1 | tail -1 | tee -a "$LOG"
  export PYTHONPATH=$W/pylib${PYTHONPATH:+:$PYTHONPATH}
fi
python3 -c "import moderngl; c = moderngl.create_context(standalone=True, backend='egl'); print('EGL:', c.info['GL_RENDERER'])" 2>&1 | tail -1 | tee -a "$LOG"

for spec in $MESHES; do
  name=${spec%%=*} mesh=${spec#*=}
  [ -f "$W/data_${name}_$TAG/bench.json" ] && continue
  python3 benchmarks/gpu/fidelity.py dataset --mesh "$mesh" --out "$W/data_${name}_$TAG" --views "$VIEWS" --size "$SIZE" 2>&1 | tail -2 | tee -a "$LOG"
done
say "datasets"
# gsplat compiles its CUDA extension on first use (minutes): do it before any training clock starts
python3 - <<'PY' 2>&1 | tail -1 | tee -a "$LOG"
import time, torch
from gsplat import rasterization
t = time.time()
dev = torch.device("cuda")
k = torch.tensor([[[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]], device=dev)
rasterization(means=torch.tensor([[0.0, 0, 2]], device=dev), quats=torch.tensor([[1.0, 0, 0, 0]], device=dev),
              scales=torch.full((1, 3), 0.1, device=dev), opacities=torch.ones(1, device=dev),
              colors=torch.ones(1, 3, device=dev), viewmats=torch.eye(4, device=dev)[None], Ks=k, width=8, height=8)
torch.cuda.synchronize()
print(f"gsplat ready ({time.time() - t:.1f} s)")
PY
say "gsplat"

train() {  # name run-name: trains on $W/data_name_TAG into $W/runs/run-name/splatfacto/src
  local name=$1 rn=$2 t=$(date +%s)
  local run=$W/runs/$rn/splatfacto/src
  local final
  final=$(printf 'step-%09d.ckpt' $(( ITERS - 1 )))
  ns-train splatfacto --output-dir "$W/runs" --experiment-name "$rn" --timestamp src \
    --max-num-iterations "$ITERS" --steps-per-save 1000 --save-only-latest-checkpoint True \
    --vis tensorboard --logging.steps-per-log 500 --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    --pipeline.model.background-color black --pipeline.model.stop-split-at $(( ITERS / 2 )) \
    --pipeline.model.resolution-schedule "$RES_SCHEDULE" --pipeline.model.rasterize-mode "$RASTERIZE_MODE" \
    nerfstudio-data --data "$W/data_${name}_$TAG" --orientation-method none --center-method none \
    --auto-scale-poses False --eval-mode all > "$W/train_$rn.log" 2>&1 &
  local pid=$! timed_out=0 waited=0
  # a finished ns-train may not exit by itself: stop it once its last checkpoint is written
  while kill -0 "$pid" 2> /dev/null; do
    if [ -f "$run/nerfstudio_models/$final" ]; then
      waited=$(( waited + 1 )); [ $waited -ge 15 ] && { kill "$pid" 2> /dev/null; break; }
    elif [ $(( $(date +%s) - t )) -ge "$TRAIN_SECONDS" ]; then
      timed_out=1; kill "$pid" 2> /dev/null; break
    fi
    sleep 1
  done
  wait "$pid"
  local rc=$? dt=$(( $(date +%s) - t ))
  python3 - "$run" "$dt" "$rc" "$ITERS" "$timed_out" "$RES_SCHEDULE" <<'PY'
import json, pathlib, sys
run, dt, rc, iters, timed_out, sched = pathlib.Path(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1", int(sys.argv[6])
import torch
ck = sorted((run / "nerfstudio_models").glob("step-*.ckpt"))
while ck:  # a run stopped while writing leaves a truncated newest checkpoint: drop it
    try:
        torch.load(ck[-1], map_location="cpu", weights_only=False)
        break
    except Exception:
        ck.pop().unlink()
step = int(ck[-1].stem.split("-")[1]) + 1 if ck else 0
info = {"train_steps": step, "train_seconds": dt, "planned_steps": iters, "train_exit_code": rc,
        "stopped_by_time_limit": timed_out and step < iters, "resolution_schedule": sched,
        "full_resolution_step": 2 * sched, "stop_split_at": iters // 2,
        "steps_per_second": round(step / dt, 2) if dt else None}
(run / "train_info.json").write_text(json.dumps(info, indent=1))
print(run.parent.parent.name, info)
PY
}
names=() runs=()
for spec in $MESHES; do
  name=${spec%%=*}; rn=${name}_${TAG}_${ITERS}_r$RES_SCHEDULE$RUN_SUFFIX; names+=("$name"); runs+=("$rn")
  if ! ls "$W/runs/$rn/splatfacto/src/nerfstudio_models/"step-*.ckpt > /dev/null 2>&1; then train "$name" "$rn" >> "$LOG" 2>&1 & fi
done
wait
for rn in "${runs[@]}"; do tail -n 3 "$W/train_$rn.log" 2>/dev/null | tee -a "$LOG"; cat "$W/runs/$rn/splatfacto/src/train_info.json" 2>/dev/null | tr -d '\n' | tee -a "$LOG"; echo | tee -a "$LOG"; done
say "trained"

args=()
for i in "${!names[@]}"; do
  name=${names[$i]} rn=${runs[$i]}
  cfg=$W/runs/$rn/splatfacto/src/config.yml
  ls "$W/runs/$rn/splatfacto/src/nerfstudio_models/"step-*.ckpt > /dev/null 2>&1 && args+=(--data "$W/data_${name}_$TAG" --ceiling "$cfg" --name "$name")
done
[ ${#args[@]} -gt 0 ] || { say "no trained run: stopping"; exit 1; }
# shellcheck disable=SC2086
python3 benchmarks/gpu/fidelity.py evaluate "${args[@]}" --test-views "$TEST_VIEWS" --finer-edge "$FINER_EDGE" --tag "$OUT_TAG" --out "$OUT_DIR" ${EVAL_ARGS:-} 2>&1 | tee -a "$LOG"
say "done"
