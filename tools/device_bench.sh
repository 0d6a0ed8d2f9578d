#!/usr/bin/env bash
# GPU figures for BENCHMARKS.md, run on the lent device machine:
#   bash tools/device_bench.sh   (with the mujoco wheels in .whl/)
. "$(dirname "$0")/device_env.sh"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())"
python3 -m train.bench --controller pid,drsmc --batches 400,4096,32768,65536,131072 --c-batch 4096 \
  --json "$OUT/bench_pid_drsmc.json" 2>&1 | tee "$OUT/bench_pid_drsmc.log"
python3 -m train.bench --controller ladrc,smc --batches 4096,32768 --c-batch 4096 \
  --json "$OUT/bench_ladrc_smc.json" 2>&1 | tee "$OUT/bench_ladrc_smc.log"
