#!/usr/bin/env bash
# GA timing at the paper's budget on the device machine (with the mujoco wheels in .whl/):
#   bash tools/device_ga.sh
. "$(dirname "$0")/device_env.sh"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -m train.bench --ga --skip-loop --controller drsmc,pid --config configs/paper.toml \
  --json "$OUT/bench_ga_paper.json" 2>&1 | tee "$OUT/bench_ga_paper.log"
python3 -m train.bench --controller pid,drsmc --batches 32768 --actuator ideal,mlp \
  --json "$OUT/bench_mlp.json" 2>&1 | tee "$OUT/bench_mlp.log"
nvidia-smi --query-gpu=memory.used --format=csv
