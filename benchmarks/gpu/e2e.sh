#!/usr/bin/env bash
# GPU end to end (issue 6), for the device tool; not run by CI. Carry: .whl .gpudata
#   1. installs the wheels of ../shared/wheels (copied to .whl), builds (or loads) gsplat,
#   2. trains splatfacto on the lego Blender scene (.gpudata/lego),
#   3. makes a target by a KNOWN cage deformation of the lego's Gaussians, and deforms the run:
#      ours (exact J + SH), the paper's sampled J, position-only, learned cage, a real truck mesh,
#   4. renders the same training cameras of each run with its own model (gsplat) into grids,
#   5. times end to end, deformation stages, slider updates for 200k and 1M Gaussians.
# Stages leave markers in /tmp, so calling it again on a still-warm machine continues.
# Results go to $OUT (at most 8 files).
cd "$(dirname "$0")/../.."
T0=$(date +%s)
LOG=$OUT/e2e_log.txt
# Result files go straight under $OUT: a later device call copies the working tree again and would
# overwrite anything written into the tracked benchmarks/results/.
RES=$OUT/results; mkdir -p $RES
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a $LOG; }
if [ ! -d /tmp/site/nerfstudio ]; then source scripts/gpu/env.sh; else
  export PYTHONPATH=/tmp/site:$PWD PATH=/tmp/site/bin:$PATH MAX_JOBS=16 PYTHONUNBUFFERED=1 TORCH_HOME=/tmp/torch_home
  if [ -f /tmp/gsplat_prebuilt/gsplat_cuda.so ] && [ ! -f /tmp/site/gsplat/csrc.py ]; then source scripts/gpu/env.sh; fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $LOG
python3 -c "import torch, numpy; print('torch', torch.__version__, 'numpy', numpy.__version__)" | tee -a $LOG
say "env ready"

if [ ! -f /tmp/stage_gsplat.done ]; then
  python3 -c "from gsplat.cuda._backend import _C; assert _C is not None; print('gsplat', _C)" > /tmp/gsplat_build.log 2>&1 \
    && touch /tmp/stage_gsplat.done
  tail -3 /tmp/gsplat_build.log | tee -a $LOG
  if [ ! -f /tmp/stage_gsplat.done ] && [ -f .gpudata/alt/gsplat-1.5.3-py3-none-any.whl ]; then
    grep -m5 -i "error" /tmp/gsplat_build.log | tee -a $LOG
    say "gsplat 1.4.0 did not build; trying gsplat 1.5.3"
    rm -rf ~/.cache/torch_extensions
    python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/site .gpudata/alt/gsplat-1.5.3-py3-none-any.whl
    python3 -c "from gsplat.cuda._backend import _C; assert _C is not None; print('gsplat', _C)" > /tmp/gsplat_build.log 2>&1 \
      && touch /tmp/stage_gsplat.done
    tail -3 /tmp/gsplat_build.log | tee -a $LOG
  fi
  [ -f /tmp/stage_gsplat.done ] || { say "gsplat unavailable: stopping"; exit 1; }
  SO=$(find ~/.cache/torch_extensions -name gsplat_cuda.so 2>/dev/null | head -1)
  if [ -n "$SO" ]; then cp "$SO" /tmp/g.so; strip --strip-debug /tmp/g.so 2>/dev/null; xz -T16 -6 -c /tmp/g.so > $OUT/gsplat_cuda.so.xz; fi
  say "gsplat ready"
fi
[ -n "$STOP_AFTER_GSPLAT" ] && exit 0

# Benchmarks that need no trained run (BENCH_PART=procedural runs only these, on a quiet GPU).
bench_procedural() {
  [ -f /tmp/stage_bench_proc.done ] && return 0
  # The fused MVC-Jacobian kernel: its nvcc build (time, registers) from an empty cache.
  nvcc -O3 -std=c++14 -gencode=arch=compute_90,code=sm_90 -Xptxas -v -c cagegs_ns/ops/csrc/mvc_jacobian.cu \
    -o /tmp/mvcj.o 2>&1 | grep -i "registers\|spill" | head -4 | tee -a $LOG
  python3 -c "
import time, torch; from cagegs_ns.ops import native
t = time.perf_counter(); native.load('cuda'); print(f'native kernel built and loaded in {time.perf_counter() - t:.2f} s')
" 2>&1 | tail -3 | tee -a $LOG
  [ -z "$SLIDER_ONLY" ] && python3 benchmarks/bench_e2e.py --device cuda --n 200000 1000000 ${E2E_SAMPLED---sampled} --torch-exact --eager-learn \
    --out $RES/e2e_procedural_cuda.json 2>&1 | tail -8 | tee -a $LOG
  [ -z "$NO_SLIDER" ] && python3 benchmarks/bench_slider.py --device cuda --out $RES/slider_cuda.json 2>&1 | tail -7 | tee -a $LOG
  [ -z "$NO_BENCH_DEFORM" ] && python3 benchmarks/bench_deform.py --device cuda --sizes 200000 1000000 --schemes exact exact_torch sampled \
    --out $RES/deform_cuda.json 2>&1 | tail -12 | tee -a $LOG
  [ -n "$SCALE" ] && python3 benchmarks/bench_scale.py --device cuda --n $SCALE --out $RES/scale_${SCALE}_cuda.json 2>&1 | tail -6 | tee -a $LOG
  touch /tmp/stage_bench_proc.done
  say "benchmarked (procedural)"
}
[ "$BENCH_PART" = procedural ] && { bench_procedural; exit 0; }

RUNS=/tmp/runs
SRC=$RUNS/lego/splatfacto/src/config.yml
if [ ! -f /tmp/stage_train.done ]; then
  ITERS=${ITERS:-4000}
  ns-train splatfacto --output-dir $RUNS --experiment-name lego --timestamp src \
    --max-num-iterations $ITERS --steps-per-save $ITERS --save-only-latest-checkpoint True \
    --vis tensorboard --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    --pipeline.model.background-color white \
    blender-data --data .gpudata/lego > /tmp/train.log 2>&1
  tail -5 /tmp/train.log | tee -a $LOG
  ls $RUNS/lego/splatfacto/src/nerfstudio_models/ | tee -a $LOG && touch /tmp/stage_train.done
  say "trained"
fi

K=/tmp/known
if [ ! -f /tmp/stage_deform.done ]; then
  python3 scripts/gpu/known_target.py $SRC $K --up z --stretch 1.4 2>&1 | tee -a $LOG
  D="ns-cage-deform --load-config $SRC --output-dir $RUNS --experiment-name lego"
  MAN="--source-cage $K/known_source_cage.obj --deformed-cage $K/known_deformed_cage.obj"
  $D $MAN --timestamp gt_ours 2>&1 | tail -4 | tee -a $LOG
  $D $MAN --covariance keep --timestamp gt_pos 2>&1 | tail -2 | tee -a $LOG
  if [ -z "$QUICK" ]; then
  $D $MAN --jacobian sampled --timestamp gt_sampled 2>&1 | tail -2 | tee -a $LOG
  $D $MAN --mode bbox --timestamp gt_bbox 2>&1 | tail -2 | tee -a $LOG
  # The trained lego carries opaque Gaussians scattered around the object (random-init survivors):
  # learn from the dense core and leave the scattered ones where they are.
  L="--source-filter density --outside keep"
  $D $L --target $K/known_target.npy --source-up z --timestamp learned 2>&1 | tail -5 | tee -a $LOG
  $D $L --target .gpudata/meshes/libigl_truck_shrec09.obj --target-up y --source-up z --timestamp truck 2>&1 | tail -5 | tee -a $LOG
  fi
  touch /tmp/stage_deform.done
  say "deformed"
fi

C=$RUNS/lego/cagegs
if [ ! -f /tmp/stage_render.done ] && [ -n "$QUICK" ]; then
  python3 scripts/gpu/render_grid.py $OUT/grid_known_cage.png --cams 2 17 42 \
    --run "source=$SRC" --run "position-only=$C/gt_pos/config.yml" --run "ours (exact J + SH)=$C/gt_ours/config.yml" \
    --title "lego, known cage deformation (stretch 1.4 + bend + taper)" 2>&1 | tail -3 | tee -a $LOG
  python3 scripts/gpu/render_grid.py $OUT/lambda_strip.png --cams 17 \
    --run "ours=$C/gt_ours/config.yml" --lambdas 0 0.5 1 1.25 2>&1 | tail -6 | tee -a $LOG
  touch /tmp/stage_render.done /tmp/stage_bench.done
  say "rendered (quick)"
fi
if [ ! -f /tmp/stage_render.done ]; then
  python3 scripts/gpu/render_grid.py $OUT/grid_known_cage.png --cams 2 17 42 \
    --run "source=$SRC" --run "position-only=$C/gt_pos/config.yml" --run "bbox scaling=$C/gt_bbox/config.yml" \
    --run "paper (sampled J)=$C/gt_sampled/config.yml" --run "ours (exact J + SH)=$C/gt_ours/config.yml" \
    --title "lego, known cage deformation (stretch 1.4 + bend + taper)" 2>&1 | tail -3 | tee -a $LOG
  python3 scripts/gpu/render_grid.py $OUT/grid_learned.png --cams 2 42 \
    --run "source=$SRC" --run "learned → known target=$C/learned/config.yml" --run "learned → truck mesh=$C/truck/config.yml" \
    2>&1 | tail -3 | tee -a $LOG
  python3 scripts/gpu/render_grid.py $OUT/lambda_strip.png --cams 17 \
    --run "ours=$C/gt_ours/config.yml" --lambdas -0.25 0 0.25 0.5 0.75 1 1.25 2>&1 | tail -9 | tee -a $LOG
  touch /tmp/stage_render.done
  say "rendered"
fi

[ -n "$SKIP_BENCH" ] && { say "bench skipped (SKIP_BENCH)"; exit 0; }
PART=${BENCH_PART:-all}  # real: only the benchmarks on the trained lego; all: both
[ "$PART" != real ] && bench_procedural
[ "$PART" = procedural ] && exit 0
if [ ! -f /tmp/stage_bench.done ]; then
  python3 benchmarks/bench_e2e.py --device cuda --config $SRC --target $K/known_target.npy --sampled \
    --out $RES/e2e_lego_cuda.json 2>&1 | tail -4 | tee -a $LOG
  python3 scripts/gpu/silhouette.py $SRC $RES/silhouette_cuda.json --up z 2>&1 | tail -6 | tee -a $LOG
  touch /tmp/stage_bench.done
  say "benchmarked"
fi

# Reports of the runs and all result JSONs in one archive.
mkdir -p /tmp/bundle/reports
for r in $C/*/; do n=$(basename $r); cp $r/deform_report.json /tmp/bundle/reports/$n.json 2>/dev/null; cp $r/deform_report.png /tmp/bundle/reports/$n.png 2>/dev/null; done
cp /tmp/train.log /tmp/bundle/ 2>/dev/null
tar czf $OUT/results.tgz -C /tmp/bundle .
say "done"
