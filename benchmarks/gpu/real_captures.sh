#!/usr/bin/env bash
# The default command on models that ns-train really produces (CUDA; nerfstudio, gsplat and
# cagegs_ns installed, ns-train / ns-render / ns-cage-deform on PATH, ../shared beside the repo).
#
#   benchmarks/gpu/real_captures.sh OUT_DIR
#
# 1. ns-train splatfacto, ITERS steps (default 3000): the Blender lego and the fruit_mattress phone
#    capture (floaters and all);
# 2. ns-cage-deform with default flags (only the frames: --source-up z --target-up y) onto three
#    meshes (a side table, a chair, a mug) and one image (a chair's silhouette from training camera
#    CAMERA, default 12, drawn by real_captures.py silhouette); a result the guard refuses counts
#    as refused (exit code and message kept);
# 3. ns-render dataset of the train split of the source and of every deformed run;
# 4. per deformed run: the Gaussians outside the selection box compared bitwise with the source,
#    and the PSNR against the source render of the pixels whose rays miss the box;
# 5. ns-export gaussian-splat of every deformed run (its exit code and Gaussian count recorded);
# 6. contact sheets (8 training views; rows: source, then each target).
# CAPTURES (default "lego fruit") picks the captures, EXPORT (default: all) the targets exported; results of separate calls merge with
# `real_captures.py results ALL.json A/real_captures.json B/real_captures.json`.
# OUT_DIR gets: real_captures.json (for benchmarks/results), real_captures_lego.jpg,
# real_captures_fruit.jpg, real_captures_log.txt, real_captures_silhouettes.png.
set -u
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "${1:?usage: real_captures.sh OUT_DIR}" && cd "$1" && pwd)
ITERS=${ITERS:-3000}
CAMERA=${CAMERA:-12}
WORK=${WORK:-/tmp/real_captures}
DATA=${DATA:-../shared/data}
PY=${PYTHON:-python3}
LOG=$OUT_DIR/real_captures_log.txt
T0=$(date +%s)
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
run() { say "\$ $*"; "$@" >> "$LOG" 2>&1; local rc=$?; [ $rc -eq 0 ] || say "exit $rc: $1"; return $rc; }
mkdir -p "$WORK"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >> "$LOG" 2>&1
HELP=benchmarks/gpu/real_captures.py
MESHES=(
  "table=$DATA/meshes/table/gonzalez2018/Table4.obj"
  "chair=$DATA/meshes/chair/gonzalez2018/ChairNoArms1.obj"
  "mug=$DATA/meshes/mug/mujoco_mug.obj"
)
TRAIN_FLAGS=(--max-num-iterations "$ITERS" --steps-per-save "$ITERS" --save-only-latest-checkpoint True
  --vis tensorboard --viewer.quit-on-train-completion True
  --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000)
PARTS=()
for NAME in ${CAPTURES:-lego fruit}; do
  if [ "$NAME" = lego ]; then PARSER=(blender-data --data "$DATA/multiview/lego")
  else PARSER=(nerfstudio-data --data "$DATA/multiview/fruit_mattress"); fi
  SRC=$WORK/runs/$NAME/splatfacto/src/config.yml
  [ -f "$SRC" ] || run ns-train splatfacto --output-dir "$WORK/runs" --experiment-name "$NAME" --timestamp src \
    "${TRAIN_FLAGS[@]}" "${PARSER[@]}" || continue
  say "trained: $SRC"
  run ns-render dataset --load-config "$SRC" --output-path "$WORK/renders/$NAME/source" --split train \
    --rendered-output-names rgb --image-format png
  SIL=$WORK/$NAME.chair_silhouette.png
  run $PY $HELP silhouette "$SRC" "$DATA/meshes/chair/gonzalez2018/ChairNoArms1.obj" "$CAMERA" "$SIL"
  ROWS=(--row "source=$WORK/renders/$NAME/source")
  TARGETS=("${MESHES[@]}" "silhouette=$SIL")
  for SPEC in "${TARGETS[@]}"; do
    LABEL=${SPEC%%=*}; TARGET=${SPEC#*=}
    EXTRA=(--target-up y)
    [ "$LABEL" = silhouette ] && EXTRA=(--target-camera "$CAMERA")
    DEF=$WORK/deformed/$NAME/cagegs/$LABEL
    DLOG=$WORK/$NAME.$LABEL.log
    say "\$ ns-cage-deform --load-config $SRC --target $TARGET ${EXTRA[*]} --source-up z"
    ns-cage-deform --load-config "$SRC" --target "$TARGET" "${EXTRA[@]}" --source-up z \
      --output-dir "$WORK/deformed" --experiment-name "$NAME" --timestamp "$LABEL" > "$DLOG" 2>&1
    RC=$?
    cat "$DLOG" >> "$LOG"
    PSNR=""
    if [ $RC -eq 0 ]; then
      run ns-render dataset --load-config "$DEF/config.yml" --output-path "$WORK/renders/$NAME/$LABEL" \
        --split train --rendered-output-names rgb --image-format png && {
        PSNR=$WORK/$NAME.$LABEL.psnr.json
        run $PY $HELP psnr "$WORK/renders/$NAME/source" "$WORK/renders/$NAME/$LABEL" "$SRC" \
          "$DEF/deform_report.json" "$PSNR"
        ROWS+=(--row "$LABEL=$WORK/renders/$NAME/$LABEL")
      }
      if [ -z "${EXPORT:-}" ] || [[ " $EXPORT " == *" $LABEL "* ]]; then
        run ns-export gaussian-splat --load-config "$DEF/config.yml" --output-dir "$WORK/export/$NAME/$LABEL"
        echo $? > "$WORK/$NAME.$LABEL.export_rc"
      fi
    else
      say "refused or failed ($RC): $LABEL"
      DEF=""
    fi
    run $PY $HELP part "$WORK/$NAME.$LABEL.part.json" "$NAME" "$LABEL" "$RC" "$SRC" "$DEF" "$PSNR" "$DLOG" \
      --export "$WORK/export/$NAME/$LABEL" --export-rc "$WORK/$NAME.$LABEL.export_rc"
    PARTS+=("$WORK/$NAME.$LABEL.part.json")
  done
  run $PY $HELP sheet "$OUT_DIR/real_captures_$NAME.jpg" --views 8 "${ROWS[@]}"
done
[ -f "$WORK/lego.chair_silhouette.png" ] && $PY - "$WORK" "$OUT_DIR/real_captures_silhouettes.png" <<'PY'
import sys
from pathlib import Path
from PIL import Image
ims = [Image.open(p) for p in sorted(Path(sys.argv[1]).glob("*.chair_silhouette.png"))]
h = min(im.height for im in ims)
ims = [im.resize((round(im.width * h / im.height), h)) for im in ims]
out = Image.new("RGBA", (sum(im.width for im in ims), h), (255, 255, 255, 255))
x = 0
for im in ims:
    out.alpha_composite(im, (x, 0))
    x += im.width
out.save(sys.argv[2])
PY
run $PY $HELP results "$OUT_DIR/real_captures.json" --iterations "$ITERS" "${PARTS[@]}"
say "done"
