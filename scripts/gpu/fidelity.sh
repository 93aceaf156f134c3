#!/usr/bin/env bash
# GPU texture-fidelity benchmark (issue 7), for the device tool; not run by CI. Carry: .whl .gl .gpudata
#   1. renders the textured CesiumMilkTruck (unlit, moderngl over EGL) from 100 views into a
#      nerfstudio dataset, in the mesh's normalised frame,
#   2. trains splatfacto on it (frame kept: no orientation, centring or scaling of the poses),
#   3. fits the 42-vertex cage around the splat and the mesh and deforms it by a known smooth map,
#   4. deforms the run with that cage pair: ours (exact J + SH), the paper's sampled J,
#      position-only, anisotropic bbox scaling,
#   5. applies the same MVC map to the mesh, renders deformed mesh and deformed splats from the
#      same held-out cameras: PSNR / PSNR on the object / SSIM / LPIPS (real weights only) / Chamfer,
#      with the undeformed splat against the undeformed mesh as the ceiling.
# Stages leave markers in /tmp, so calling it again on a still-warm machine continues.
# Results: $OUT/results/fidelity_cuda.{json,md,png} and the ns-cage-eval JSONs, with the log.
# Knobs (environment): MESH, TEXTURE, VIEWS (100), SIZE (400), ITERS (5000), TEST_VIEWS (24), BG (black).
cd "$(dirname "$0")/../.."
T0=$(date +%s)
OUT=${OUT:-/tmp/fid_out}; mkdir -p $OUT/results  # results straight under $OUT (see e2e.sh)
LOG=$OUT/fidelity_log.txt
say() { echo "[$(( $(date +%s) - T0 ))s] $*" | tee -a $LOG; }
# EGL loaders (see the device README); the NVIDIA vendor file when the image does not register it.
if [ -d .gl ] && [ ! -f /tmp/fid_gl.done ]; then for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig; touch /tmp/fid_gl.done; fi
NV_EGL=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f $NV_EGL ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$NV_EGL
if [ ! -d /tmp/site/nerfstudio ]; then source scripts/gpu/env.sh; else
  export PYTHONPATH=/tmp/site:$PWD PATH=/tmp/site/bin:$PATH MAX_JOBS=16 PYTHONUNBUFFERED=1 TORCH_HOME=/tmp/torch_home
  if [ -f /tmp/gsplat_prebuilt/gsplat_cuda.so ] && [ ! -f /tmp/site/gsplat/csrc.py ]; then source scripts/gpu/env.sh; fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $LOG
python3 -c "import moderngl; c = moderngl.create_context(standalone=True, backend='egl'); print('EGL:', c.info['GL_RENDERER'])" 2>&1 | tail -1 | tee -a $LOG
say "env ready"

MESH=${MESH:-.gpudata/meshes/khronos_CesiumMilkTruck.glb}
TEX=${TEXTURE:+--texture $TEXTURE}
F=/tmp/fid
RUNS=$F/runs
SRC=$RUNS/fid/splatfacto/src/config.yml
if [ ! -f /tmp/fid_stage_data.done ]; then
  python3 scripts/gpu/fidelity.py dataset --mesh $MESH $TEX --out $F/data --views ${VIEWS:-100} --size ${SIZE:-400} 2>&1 | tail -3 | tee -a $LOG
  [ -f $F/data/bench.json ] && touch /tmp/fid_stage_data.done
  say "dataset"
fi
[ -n "$FID_ONLY_DATA" ] && exit 0

if [ ! -f /tmp/fid_stage_train.done ]; then
  ITERS=${ITERS:-5000}
  ns-train splatfacto --output-dir $RUNS --experiment-name fid --timestamp src \
    --max-num-iterations $ITERS --steps-per-save $ITERS --save-only-latest-checkpoint True \
    --vis tensorboard --viewer.quit-on-train-completion True \
    --steps-per-eval-all-images 1000000 --steps-per-eval-batch 1000000 --steps-per-eval-image 1000000 \
    --pipeline.model.background-color random \
    nerfstudio-data --data $F/data --orientation-method none --center-method none --auto-scale-poses False \
    --eval-mode all > /tmp/fid_train.log 2>&1
  tail -5 /tmp/fid_train.log | tee -a $LOG
  ls $RUNS/fid/splatfacto/src/nerfstudio_models/ | tee -a $LOG && touch /tmp/fid_stage_train.done
  say "trained"
fi

K=$F/cages
if [ ! -f /tmp/fid_stage_deform.done ]; then
  python3 scripts/gpu/fidelity.py cages --data $F/data --config $SRC --out $K 2>&1 | tail -3 | tee -a $LOG
  D="ns-cage-deform --load-config $SRC --output-dir $RUNS --experiment-name fid --source-cage $K/source_cage.obj --deformed-cage $K/deformed_cage.obj"
  $D --timestamp ours 2>&1 | tail -3 | tee -a $LOG
  $D --jacobian sampled --timestamp sampled 2>&1 | tail -2 | tee -a $LOG
  $D --covariance keep --timestamp pos 2>&1 | tail -2 | tee -a $LOG
  $D --mode bbox --timestamp bbox 2>&1 | tail -2 | tee -a $LOG
  ls $RUNS/fid/cagegs/{ours,sampled,pos,bbox}/config.yml >/dev/null 2>&1 && touch /tmp/fid_stage_deform.done
  say "deformed"
fi

C=$RUNS/fid/cagegs
python3 scripts/gpu/fidelity.py evaluate --data $F/data --cages $K --ceiling $SRC \
  --test-views ${TEST_VIEWS:-24} --background ${BG:-black} \
  --row "ours (exact J + SH)=$C/ours/config.yml" --row "paper (sampled J)=$C/sampled/config.yml" \
  --row "position-only=$C/pos/config.yml" --row "bbox scaling=$C/bbox/config.yml" \
  --out-json $OUT/results/fidelity_cuda.json 2>&1 | tee -a $LOG
for r in ours sampled pos bbox; do
  ns-cage-eval --load-config $C/$r/config.yml --source-config $SRC --output-json $F/eval_$r.json > /dev/null 2>&1
done
python3 - <<'PY' 2>&1 | tee -a $LOG
import json, pathlib
for r in ("ours", "sampled", "pos", "bbox"):
    p = pathlib.Path(f"/tmp/fid/eval_{r}.json")
    if p.is_file():
        s = json.loads(p.read_text()).get("statistics", {})
        e = s.get("elongation", {}).get("p95")
        print(f"ns-cage-eval {r}: det J<=0 {s.get('det_nonpositive')}, outside {s.get('outside_count')}, elongation p95 {e}")
PY
cp $F/eval_*.json $OUT/results/ 2>/dev/null
say "done"
