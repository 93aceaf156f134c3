#!/usr/bin/env bash
# The lego scene end to end on a GPU (needs nerfstudio and gsplat installed).
#
#   bash benchmarks/gpu/e2e.sh OUT_DIR
#
#   1. trains splatfacto on the Blender lego scene (DATA_DIR/multiview/lego, ITERS steps),
#   2. makes a target by a known cage deformation of its Gaussians (known_target.py) and deforms the
#      run with that cage pair: ours (exact J + SH), the paper's sampled J, position-only, bbox
#      scaling, a cage learned from the target points, and a real truck mesh as target,
#   3. renders the same training cameras of each run with its own model into grids and a λ strip,
#   4. times end to end on the lego (bench_e2e.py) and fits silhouettes (silhouette.py).
# OUT_DIR receives the grids, the result JSONs and the runs' reports. Settings (environment):
# DATA_DIR (default data), WORK_DIR (runs; default /tmp/cagegs_e2e), ITERS (3000).
set -uo pipefail
[ $# -ge 1 ] || { echo "usage: $0 OUT_DIR" >&2; exit 2; }
cd "$(dirname "$0")/../.."
OUT_DIR=$(mkdir -p "$1" && cd "$1" && pwd)
D=${DATA_DIR:-data}
W=${WORK_DIR:-/tmp/cagegs_e2e}
RUNS=$W/runs
T0=$(date +%s)
LOG=$OUT_DIR/e2e_log.txt
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
mkdir -p "$W"

SRC=$RUNS/lego/splatfacto/src/config.yml
if ! ls "$RUNS/lego/splatfacto/src/nerfstudio_models/"step-*.ckpt > /dev/null 2>&1; then
  ITERS=${ITERS:-3000}
  ns-train splatfacto --output-dir "$RUNS" --experiment-name lego --timestamp src \
    --max-num-iterations "$ITERS" --steps-per-save "$ITERS" --save-only-latest-checkpoint True \
    --vis tensorboard --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    --pipeline.model.background-color white \
    blender-data --data "$D/multiview/lego" > "$W/train.log" 2>&1
  tail -n 3 "$W/train.log" | tee -a "$LOG"
fi
[ -f "$SRC" ] || { say "training failed (see $W/train.log)"; cp "$W/train.log" "$OUT_DIR/"; exit 1; }
say "trained"

K=$W/known
C=$RUNS/lego/cagegs
python3 benchmarks/gpu/known_target.py "$SRC" "$K" --up z --stretch 1.4 2>&1 | tee -a "$LOG"
dfm() { ns-cage-deform --load-config "$SRC" --output-dir "$RUNS" --experiment-name lego "$@" 2>&1 | tail -n 3 | tee -a "$LOG"; }
MAN=(--source-cage "$K/known_source_cage.obj" --deformed-cage "$K/known_deformed_cage.obj")
dfm "${MAN[@]}" --timestamp gt_ours
dfm "${MAN[@]}" --covariance keep --timestamp gt_pos
dfm "${MAN[@]}" --jacobian sampled --timestamp gt_sampled
dfm "${MAN[@]}" --mode bbox --timestamp gt_bbox
# The trained lego keeps opaque Gaussians scattered around the object (random-initialisation
# survivors): learn from the dense core and leave the scattered ones where they are.
L=(--source-filter density --outside keep --source-up z)
dfm "${L[@]}" --target "$K/known_target.npy" --timestamp learned
dfm "${L[@]}" --target "$D/meshes/car/libigl_truck_shrec09.obj" --target-up y --timestamp truck
say "deformed"

python3 benchmarks/gpu/render_grid.py "$OUT_DIR/grid_known_cage.png" --cams 2 17 42 \
  --run "source=$SRC" --run "position-only=$C/gt_pos/config.yml" --run "bbox scaling=$C/gt_bbox/config.yml" \
  --run "paper (sampled J)=$C/gt_sampled/config.yml" --run "ours (exact J + SH)=$C/gt_ours/config.yml" \
  --title "lego, known cage deformation (stretch 1.4 + bend + taper)" 2>&1 | tail -n 3 | tee -a "$LOG"
python3 benchmarks/gpu/render_grid.py "$OUT_DIR/grid_learned.png" --cams 2 42 \
  --run "source=$SRC" --run "learned → known target=$C/learned/config.yml" --run "learned → truck mesh=$C/truck/config.yml" \
  2>&1 | tail -n 3 | tee -a "$LOG"
python3 benchmarks/gpu/render_grid.py "$OUT_DIR/lambda_strip.png" --cams 17 \
  --run "ours=$C/gt_ours/config.yml" --lambdas -0.25 0 0.25 0.5 0.75 1 1.25 2>&1 | tail -n 9 | tee -a "$LOG"
say "rendered"

python3 benchmarks/bench_e2e.py --device cuda --config "$SRC" --target "$K/known_target.npy" --sampled \
  --out "$OUT_DIR/e2e_lego_cuda.json" 2>&1 | tail -n 4 | tee -a "$LOG"
python3 benchmarks/gpu/silhouette.py "$SRC" "$OUT_DIR/silhouette_cuda.json" --up z 2>&1 | tail -n 6 | tee -a "$LOG"
mkdir -p "$OUT_DIR/reports"
for r in "$C"/*/; do
  n=$(basename "$r")
  cp "$r/deform_report.json" "$OUT_DIR/reports/$n.json" 2>/dev/null
  cp "$r/deform_report.png" "$OUT_DIR/reports/$n.png" 2>/dev/null
done
say "done"
