#!/usr/bin/env bash
# Texture fidelity against exact ground truth (GPU; needs nerfstudio, gsplat and moderngl with EGL).
#
#   bash benchmarks/gpu/fidelity.sh OUT_DIR
#
#   1. renders each textured mesh (unlit, moderngl over EGL) from VIEWS views at SIZE² into a
#      nerfstudio dataset (benchmarks/gpu/fidelity.py dataset),
#   2. trains splatfacto on each (all at once, black background, frame kept), ITERS steps or until
#      TRAIN_SECONDS have passed (the latest checkpoint, saved every 1000 steps, is then used),
#   3. deforms mesh and splat by each known cage map and compares every method against the deformed
#      mesh (benchmarks/gpu/fidelity.py evaluate).
# OUT_DIR receives fidelity_<gpu>.{json,md}, fidelity_<object>_<deformation>.png and the logs.
# Settings (environment): MESHES ("name=mesh-file-or-procedural:box ..."; default: the Cesium milk
# truck of DATA_DIR and the procedural box), DATA_DIR (folder with meshes/car/khronos_CesiumMilkTruck.glb,
# default data), WORK_DIR (datasets and runs, default /tmp/cagegs_fidelity), VIEWS (150), SIZE (512),
# ITERS (15000), TRAIN_SECONDS (3600; set it: a finished ns-train may not exit by itself), TEST_VIEWS
# (24), EVAL_ARGS (more evaluate options).
set -uo pipefail
[ $# -ge 1 ] || { echo "usage: $0 OUT_DIR" >&2; exit 2; }
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "$1" && cd "$1" && pwd)
W=${WORK_DIR:-/tmp/cagegs_fidelity}
D=${DATA_DIR:-data}
MESHES=${MESHES:-"truck=$D/meshes/car/khronos_CesiumMilkTruck.glb box=procedural:box"}
VIEWS=${VIEWS:-150} SIZE=${SIZE:-512} ITERS=${ITERS:-15000} TEST_VIEWS=${TEST_VIEWS:-24}
LOG=$OUT_DIR/fidelity_log.txt
T0=$(date +%s)
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
mkdir -p "$W"
python3 -c "import moderngl; c = moderngl.create_context(standalone=True, backend='egl'); print('EGL:', c.info['GL_RENDERER'])" 2>&1 | tail -1 | tee -a "$LOG"

for spec in $MESHES; do
  name=${spec%%=*} mesh=${spec#*=}
  [ -f "$W/data_$name/bench.json" ] && continue
  python3 benchmarks/gpu/fidelity.py dataset --mesh "$mesh" --out "$W/data_$name" --views "$VIEWS" --size "$SIZE" 2>&1 | tail -2 | tee -a "$LOG"
done
say "datasets"

train() {  # name: trains on $W/data_name into $W/runs/name/splatfacto/src
  local name=$1 t=$(date +%s)
  timeout "${TRAIN_SECONDS:-3600}" ns-train splatfacto --output-dir "$W/runs" --experiment-name "$name" --timestamp src \
    --max-num-iterations "$ITERS" --steps-per-save 1000 --save-only-latest-checkpoint True \
    --vis tensorboard --logging.steps-per-log 500 --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    --pipeline.model.background-color black --pipeline.model.stop-split-at $(( ITERS / 2 )) \
    nerfstudio-data --data "$W/data_$name" --orientation-method none --center-method none \
    --auto-scale-poses False --eval-mode all > "$W/train_$name.log" 2>&1
  local rc=$? dt=$(( $(date +%s) - t ))
  local run=$W/runs/$name/splatfacto/src
  python3 - "$run" "$dt" "$rc" "$ITERS" <<'PY'
import json, pathlib, sys
run, dt, rc, iters = pathlib.Path(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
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
        "stopped_by_time_limit": step < iters, "steps_per_second": round(step / dt, 2) if dt else None}
(run / "train_info.json").write_text(json.dumps(info, indent=1))
print(run.parent.parent.name, info)
PY
}
names=()
for spec in $MESHES; do
  name=${spec%%=*}; names+=("$name")
  if ! ls "$W/runs/$name/splatfacto/src/nerfstudio_models/"step-*.ckpt > /dev/null 2>&1; then train "$name" >> "$LOG" 2>&1 & fi
done
wait
for name in "${names[@]}"; do tail -n 3 "$W/train_$name.log" 2>/dev/null | tee -a "$LOG"; cat "$W/runs/$name/splatfacto/src/train_info.json" 2>/dev/null | tr -d '\n' | tee -a "$LOG"; echo | tee -a "$LOG"; done
say "trained"

args=()
for name in "${names[@]}"; do
  cfg=$W/runs/$name/splatfacto/src/config.yml
  ls "$W/runs/$name/splatfacto/src/nerfstudio_models/"step-*.ckpt > /dev/null 2>&1 && args+=(--data "$W/data_$name" --ceiling "$cfg" --name "$name")
done
[ ${#args[@]} -gt 0 ] || { say "no trained run: stopping"; exit 1; }
# shellcheck disable=SC2086
python3 benchmarks/gpu/fidelity.py evaluate "${args[@]}" --test-views "$TEST_VIEWS" --out "$OUT_DIR" ${EVAL_ARGS:-} 2>&1 | tee -a "$LOG"
say "done"
