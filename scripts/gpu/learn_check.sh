#!/usr/bin/env bash
# Short GPU check of the fused Jacobian kernel and the CUDA-graphed cage learning, for the device
# tool (not run by CI). Carry: .whl. Writes $OUT/results/{pytest_cuda_learn.txt,learn_modes_cuda.json};
# the most important checks come first, so a call cut short still brings them back.
cd "$(dirname "$0")/../.."
mkdir -p $OUT/results
source scripts/gpu/env.sh > $OUT/env_log.txt 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/results/gpu.txt
python3 -m pytest -q -p no:cacheprovider tests/test_cage_learn.py -k "graph_learning or (rate_schedule and cuda)" \
  > $OUT/results/pytest_cuda_learn.txt 2>&1
tail -n 2 $OUT/results/pytest_cuda_learn.txt
python3 -m pytest -q -p no:cacheprovider -m cuda tests/test_native.py tests/test_jacobian.py \
  >> $OUT/results/pytest_cuda_learn.txt 2>&1
tail -n 2 $OUT/results/pytest_cuda_learn.txt
python3 benchmarks/bench_learn_modes.py --device cuda --repeats ${REPEATS:-1} --out $OUT/results/learn_modes_cuda.json 2>&1 | tail -5
