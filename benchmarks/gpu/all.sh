#!/usr/bin/env bash
# All GPU work of a session in one background job, for the device tool; not run by CI.
# Carry: .whl .gl .gpudata.  Call it again (same command) while the machine is warm: the first
# call starts the job in its own process session (it survives the call's end); every call then
# waits up to POLL seconds (default 540) and brings back what exists so far as $OUT/gpu.tgz.
#
# Order, chosen so the timings run on a quiet GPU:
#   1. wheels + gsplat build or the carried prebuilt extension (e2e.sh); the procedural benchmarks
#      (fused-kernel build, end to end 200k / 1M, slider, deformation stages; NO_BENCH_DEFORM=1
#      drops the stages, SCALE=N adds 10M) on a quiet GPU,
#   2. e2e.sh (lego: train → deform → render grids) beside fidelity.sh (truck: train → deform → eval)
#      and the CUDA-marked tests (pytest -m cuda),
#   3. the benchmarks that need the trained lego (end to end on it, silhouette fit).
# Knobs: ITERS (lego, 3000), FID_ITERS (3000), NO_FID (skip fidelity), NO_LEGO (skip 2.'s lego; then
# also set NO_REAL), NO_SLIDER (skip the slider benchmark), QUICK (e2e: ours and
# position-only only), SLIDER_ONLY (of the procedural benchmarks), E2E_SAMPLED ("" drops the paper's
# J from the procedural end to end), NO_REAL (skip 3.), NO_PYTEST, NO_BENCH_DEFORM,
# SCALE, POLL (540).
cd "$(dirname "$0")/../.."
J=/tmp/gpu_out
if [ ! -f /tmp/all.started ]; then
  mkdir -p $J && touch /tmp/all.started
  setsid nohup bash -c "
    export OUT=$J
    source scripts/gpu/env.sh > $J/env_log.txt 2>&1
    STOP_AFTER_GSPLAT=1 bash scripts/gpu/e2e.sh > $J/gsplat.txt 2>&1
    [ -f /tmp/stage_gsplat.done ] || { echo 'no gsplat' > /tmp/all.finished; exit 1; }
    BENCH_PART=procedural bash scripts/gpu/e2e.sh > $J/bench_proc.txt 2>&1
    [ -z \"\$NO_LEGO\" ] && SKIP_BENCH=1 ITERS=\${ITERS:-3000} bash scripts/gpu/e2e.sh > $J/e2e_run.txt 2>&1 &
    [ -z \"\$NO_FID\" ] && ITERS=\${FID_ITERS:-3000} bash scripts/gpu/fidelity.sh > $J/fid_run.txt 2>&1 &
    [ -z \"\$NO_PYTEST\" ] && python3 -m pytest -q -p no:cacheprovider -m cuda tests > $J/pytest_cuda.txt 2>&1 &
    wait
    [ -z \"\$NO_REAL\" ] && BENCH_PART=real bash scripts/gpu/e2e.sh > $J/bench_run.txt 2>&1
    echo ok > /tmp/all.finished
  " > /tmp/all.log 2>&1 < /dev/null &
fi
snapshot() {
  mkdir -p $J/now
  for r in /tmp/runs/lego/cagegs/*/ /tmp/fid/runs/fid/cagegs/*/; do [ -f $r/deform_report.json ] && cp $r/deform_report.json $J/now/$(basename $r).json; done
  tar czf $OUT/gpu.tgz.part -C $J . 2>/dev/null && mv $OUT/gpu.tgz.part $OUT/gpu.tgz
}
# Poll; a snapshot every minute, so a call cut at its limit still brings back what was done.
T0=$(date +%s)
while [ ! -f /tmp/all.finished ] && [ $(( $(date +%s) - T0 )) -lt ${POLL:-540} ]; do
  sleep 5; [ $(( ($(date +%s) - T0) % 60 )) -lt 5 ] && snapshot
done
echo "finished: $(cat /tmp/all.finished 2>/dev/null || echo no)"
tail -n 4 $J/*.txt 2>/dev/null
tail -n 3 /tmp/all.log /tmp/train.log /tmp/fid_train.log 2>/dev/null
snapshot
ls -la $J
