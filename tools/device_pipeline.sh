#!/usr/bin/env bash
# A real paper-budget tuning run of one controller, end to end, on the device machine
# (mujoco wheels in .whl/), after the actuation network in the loop at batch 32768:
#   PIPE_FLAGS='...' PIPE_LIMIT=420 bash tools/device_pipeline.sh
# train.pipeline --controller ${PIPE_CTRL:-drsmc} --config configs/paper.toml: ESO 400 +
# law 400 + joint fine-tune 133 generations of 400 candidates x 4 scenarios x 2000 steps.
# The run's folder comes back as $OUT/pipe.tar.gz (gains JSON, checkpoints).
. "$(dirname "$0")/device_env.sh"
{
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())"
if [ "${MLP_LIMIT:-0}" -gt 0 ]; then
  echo "=== [t=${SECONDS}s] actuation network in the loop, XLA_FLAGS='${MLP_FLAGS:-}'"
  XLA_FLAGS="${MLP_FLAGS:-}" timeout $MLP_LIMIT python3 -m train.bench --controller pid,drsmc --batches 32768 \
    --actuator ideal,mlp --c-batch 64 --json $OUT/bench_mlp.json
  echo "=== [t=${SECONDS}s] mlp rc=$?"
fi
} 2>&1 | tee $OUT/mlp.log
echo "=== [t=${SECONDS}s] pipeline ${PIPE_CTRL:-drsmc}, XLA_FLAGS='${PIPE_FLAGS:-}', limit ${PIPE_LIMIT:-420}s" | tee $OUT/pipeline.log
t0=$(date +%s.%N)
XLA_FLAGS="${PIPE_FLAGS:-}" timeout ${PIPE_LIMIT:-420} python3 -m train.pipeline --controller ${PIPE_CTRL:-drsmc} \
  --config ${PIPE_CONFIG:-configs/paper.toml} ${PIPE_ARGS:-} --out /tmp/pipe 2>&1 | tr '\r' '\n' | grep --line-buffered -v '^$' \
  | awk 'NR % 20 == 1 || !/GA (eso|law)/' | tee -a $OUT/pipeline.log
rc=$?
t1=$(date +%s.%N)
echo "=== pipeline rc=$rc wall $(python3 -c "print(f'{$t1 - $t0:.1f}')") s" | tee -a $OUT/pipeline.log
tar czf $OUT/pipe.tar.gz -C /tmp pipe 2>/dev/null
grep -E "candidate-evaluations/s|wrote|stopped|Error|error" $OUT/pipeline.log | tail -20
