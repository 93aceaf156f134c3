#!/usr/bin/env bash
# One object of a real capture, deformed in its scene (CUDA; nerfstudio, gsplat and cagegs_ns
# installed, ns-train / ns-export / ns-cage-deform on PATH).
#
#   benchmarks/gpu/scene_capture.sh OUT_DIR [DATA]
#
# DATA defaults to ../shared/data/multiview/fruit_mattress (transforms.json + images/, no point
# cloud: splatfacto starts from random points). Steps:
#   1. ns-train splatfacto on DATA (nerfstudio-data reads transforms.json; ITERS steps, default
#      6000, a few minutes on one H100; images are used at their size, DOWNSCALE to change it);
#   2. the object's oriented box in the model's frame (scene_capture.py find-box: cameras' look-at
#      point, support plane, clusters above it; PICK=tallest|round|elongated|largest, default tallest = the
#      apple), or the box given as OBB_CENTER / OBB_ROTATION / OBB_SCALE ("x y z" each);
#   3. ns-cage-deform with that box: a learned cage onto a mug mesh (TARGET, default the mug of the
#      data folder DATA lies in: <data>/meshes/mug/mujoco_mug.obj, y up), and a manual edit
#      (the learned source cage squashed to 0.6 of its height and widened 1.25x about its base);
#   4. checks (outside-box Gaussians bitwise equal, support and base displacement), renders of
#      training cameras before/after with zooms on the contact region, ns-export of the mug run
#      (EXPORT_FULL=0 skips it) and of the deformed object alone (cropped by the box).
# OUT_DIR gets at most 8 files: scene_capture_log.txt, box.json, box.png (the box over the
# Gaussians, top and side), checks.json, renders_full.png, renders_zoom.png, reports.json (the
# deformations' reports and the ns-export counts), and object_export.ply (the deformed object
# cropped by ns-export's --obb, when it is under 16 MiB); when no box is found, find_box_failure.npz
# (the opaque centres near the cameras' look-at point) instead.
set -u
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "${1:?usage: scene_capture.sh OUT_DIR [DATA]}" && cd "$1" && pwd)
DATA=${2:-../shared/data/multiview/fruit_mattress}
ITERS=${ITERS:-6000}
PICK=${PICK:-tallest}
TARGET=${TARGET:-$(dirname "$(dirname "$DATA")")/meshes/mug/mujoco_mug.obj}  # DATA's data folder
WORK=${WORK:-/tmp/scene_capture}
LOG=$OUT_DIR/scene_capture_log.txt
T0=$(date +%s)
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
run() { say "\$ $*"; "$@" >> "$LOG" 2>&1; local rc=$?; [ $rc -eq 0 ] || say "exit $rc: $1"; return $rc; }
PY=${PYTHON:-python3}
mkdir -p "$WORK"
[ -f "$DATA/transforms.json" ] || { say "no transforms.json in $DATA"; exit 1; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >> "$LOG" 2>&1

# 1. train
SRC=${SRC:-$WORK/runs/capture/splatfacto/src/config.yml}  # SRC=config.yml: an already trained run
if [ ! -f "$SRC" ]; then
  DS=()
  [ -n "${DOWNSCALE:-}" ] && DS=(--downscale-factor "$DOWNSCALE")
  run ns-train splatfacto --output-dir "$WORK/runs" --experiment-name capture --timestamp src \
    --max-num-iterations "$ITERS" --steps-per-save "$ITERS" --save-only-latest-checkpoint True \
    --vis tensorboard --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    nerfstudio-data --data "$DATA" "${DS[@]}" || exit 1
fi
say "trained: $SRC"

# 2. the box
BOX=$OUT_DIR/box.json
if [ -n "${OBB_CENTER:-}" ]; then
  $PY - "$BOX" <<PY
import json, sys
c, r, s = ([float(v) for v in x.split()] for x in ("$OBB_CENTER", "$OBB_ROTATION", "$OBB_SCALE"))
json.dump({"center": c, "rotation": r, "scale": s, "given": True}, open(sys.argv[1], "w"), indent=2)
PY
else
  run $PY benchmarks/gpu/scene_capture.py find-box "$SRC" "$DATA" "$BOX" --pick "$PICK" --plot "$OUT_DIR/box.png" || exit 1
fi
read -r C R S < <($PY -c "
import json; b = json.load(open('$BOX'))
print(*(','.join(f'{v:.9g}' for v in b[k]) for k in ('center', 'rotation', 'scale')))")
OBB=(--obb-center ${C//,/ } --obb-rotation ${R//,/ } --obb-scale ${S//,/ })
say "box: ${OBB[*]}"

# 3. deform: a learned cage onto the mug, and the manual squash of its source cage
OUTRUNS=$WORK/deformed
run ns-cage-deform --load-config "$SRC" --target "$TARGET" "${OBB[@]}" \
  --output-dir "$OUTRUNS" --experiment-name capture --timestamp mug || exit 1
MUG=$OUTRUNS/capture/cagegs/mug/config.yml
if ! $PY -c "import json,sys; b=json.load(open('$BOX')); sys.exit(0 if 'support_plane' in b else 1)"; then
  # a given box: take the support plane the deformation found
  $PY - "$BOX" "$(dirname "$MUG")/deform_report.json" <<'PY'
import json, sys
box, rep = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
plane = rep["selection"]["support_plane"]
box["support_plane"] = plane
box["object_height"] = rep["selection"].get("object_height", 0.5 * box["scale"][2])
json.dump(box, open(sys.argv[1], "w"), indent=2)
PY
fi
run $PY benchmarks/gpu/scene_capture.py squash-cage "$(dirname "$MUG")/cage_source.obj" "$BOX" "$WORK/cage_squashed.obj"
run ns-cage-deform --load-config "$SRC" --source-cage "$(dirname "$MUG")/cage_source.obj" \
  --deformed-cage "$WORK/cage_squashed.obj" "${OBB[@]}" \
  --output-dir "$OUTRUNS" --experiment-name capture --timestamp squash || exit 1
SQUASH=$OUTRUNS/capture/cagegs/squash/config.yml
$PY - "$OUT_DIR/reports.json" "$(dirname "$MUG")/deform_report.json" "$(dirname "$SQUASH")/deform_report.json" <<'PY'
import json, sys
keep = ("selection", "timings", "learning", "deformation", "warnings", "num_gaussians")
out = {}
for label, path in zip(("mug", "squash"), sys.argv[2:]):
    rep = json.load(open(path))
    out[label] = {k: rep[k] for k in keep if k in rep}
    if "learning" in out[label]:
        out[label]["learning"].pop("losses", None)
json.dump(out, open(sys.argv[1], "w"), indent=2)
PY

# 4. checks, renders, exports (NO_GPU=1 stops after the checks: the CPU parts alone)
run $PY benchmarks/gpu/scene_capture.py check "$SRC" "$BOX" "$OUT_DIR/checks.json" --run "mug=$MUG" --run "squash=$SQUASH"
[ -n "${NO_GPU:-}" ] && { say "done (NO_GPU); files: $(ls "$OUT_DIR" | tr '\n' ' ')"; exit 0; }
run $PY benchmarks/gpu/scene_capture.py render "$BOX" "$OUT_DIR/renders" \
  --run "source=$SRC" --run "mug=$MUG" --run "squash=$SQUASH"
EXPORTS=()
FULL=("mug=$MUG")
[ "${EXPORT_FULL:-1}" = 1 ] || FULL=()  # EXPORT_FULL=0: only the object, cropped
for pair in "${FULL[@]}"; do  # the nerfstudio PLY writer is slow: one whole run
  label=${pair%%=*}; cfg=${pair#*=}
  run ns-export gaussian-splat --load-config "$cfg" --output-dir "$WORK/export_$label" && EXPORTS+=("$label=$WORK/export_$label/splat.ply")
done
# the deformed object alone, cropped by ns-export with the same box grown by half
read -r BIG < <($PY -c "
import json; b = json.load(open('$BOX')); print(' '.join(f'{1.5 * v:.9g}' for v in b['scale']))")
run ns-export gaussian-splat --load-config "$MUG" --output-dir "$WORK/export_object" \
  --obb-center ${C//,/ } --obb-rotation ${R//,/ } --obb-scale $BIG
PLY=$WORK/export_object/splat.ply
if [ -f "$PLY" ] && [ "$(stat -c %s "$PLY")" -lt 16000000 ]; then cp "$PLY" "$OUT_DIR/object_export.ply"; fi
$PY - "$OUT_DIR/reports.json" "${EXPORTS[@]}" "object=$PLY" <<'PY'
import json, os, sys
from plyfile import PlyData
reports = json.load(open(sys.argv[1]))
out = {}
for spec in sys.argv[2:]:
    label, path = spec.split("=", 1)
    if os.path.exists(path):
        ply = PlyData.read(path)
        out[label] = {"path": path, "bytes": os.path.getsize(path), "gaussians": ply["vertex"].count}
reports["ns_export"] = out
json.dump(reports, open(sys.argv[1], "w"), indent=2)
print(json.dumps(out))
PY
say "done; files: $(ls "$OUT_DIR" | tr '\n' ' ')"
