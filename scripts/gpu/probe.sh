#!/usr/bin/env bash
# First GPU call: checks the wheel set, builds gsplat 1.4.0 against the machine's CUDA, smoke-tests
# rasterisation and nerfstudio imports, and brings the built extension back (xz) under $OUT.
cd "$(dirname "$0")/../.."
T0=$(date +%s)
source scripts/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/probe.txt
python3 -c "import torch, numpy, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda, 'numpy', numpy.__version__)" | tee -a $OUT/probe.txt
echo "install done after $(( $(date +%s) - T0 )) s" | tee -a $OUT/probe.txt
( time python3 -c "from gsplat.cuda._backend import _C; print('gsplat _C', _C)" ) 2>&1 | tail -5 | tee -a $OUT/probe.txt
python3 scripts/gpu/smoke.py 2>&1 | tee -a $OUT/probe.txt
( time python3 -c "import nerfstudio.models.splatfacto; print('nerfstudio splatfacto import ok')" ) 2>&1 | tail -4 | tee -a $OUT/probe.txt
ns-train --help 2>&1 | grep -E "cagegs|splatfacto" | head -5 | tee -a $OUT/probe.txt
SO=$(find ~/.cache/torch_extensions -name gsplat_cuda.so | head -1)
if [ -n "$SO" ]; then
  ls -la "$SO" | tee -a $OUT/probe.txt
  cp "$SO" /tmp/g.so && strip --strip-debug /tmp/g.so 2>/dev/null; xz -T16 -6 -c /tmp/g.so > $OUT/gsplat_cuda.so.xz
  ls -la $OUT/gsplat_cuda.so.xz | tee -a $OUT/probe.txt
fi
echo "total $(( $(date +%s) - T0 )) s" | tee -a $OUT/probe.txt
