#!/usr/bin/env bash
# Where a paper-budget pipeline's time goes on the device: train.pipeline run twice in one call,
# the second reading the first's compilation cache, every line time-stamped and every XLA compile
# logged with its duration (JAX_LOG_COMPILES):
#   COLD_LIMIT=300 WARM_LIMIT=200 bash tools/device_compiles.sh   (PIPE_CTRL, PIPE_ARGS; a limit of 0 skips the run)
# PIPE_AHEAD=0 runs it without the compiles ahead, PIPE_AHEAD=guard with the guard's alone
# (tune.api.AHEAD_STAGES off), PIPE_AHEAD=nocompare without the four-controller comparison's
# (train.pipeline.COMPARE_AHEAD off); PIPE_CACHE names the cache folder (a fresh one for each side of an
# A/B); PIPE_CTRL=all tunes the four controllers.
# CHECK_LIMIT=150 first times the DRSMC kernel with libdevice's and the GPU's own sines
# (tools/fused_check.py --hw-math; CHECK_ARGS=--share: with its dynamics paired and apart) beside
# the scans, batch 1600.
. "$(dirname "$0")/device_env.sh"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())"
if [ "${CHECK_LIMIT:-0}" != 0 ]; then
  echo "=== [t=${SECONDS}s] kernel check ${CHECK_ARGS:---hw-math}"
  timeout $CHECK_LIMIT python3 tools/fused_check.py --controllers ${CHECK_CTRLS:-drsmc} --batch 1600 --horizon 2000 \
    ${CHECK_ARGS:---hw-math} 2>&1 | grep -v Warning | tee "$OUT/fused_check.log"
fi
export DRSMC_COMPILE_CACHE=${PIPE_CACHE:-/tmp/xla-cache} JAX_LOG_COMPILES=1
tag=${PIPE_AHEAD:+_ahead$PIPE_AHEAD}  # in the runs' folder and log names, so the two sides of an A/B differ
pipe=(-m train.pipeline)  # PIPE_AHEAD=0: without the guard's compiles ahead (tune.api.PRECOMPILE off)
[ "${PIPE_AHEAD:-1}" = 0 ] && pipe=(-c "from drsmc_jax.tune import api; api.PRECOMPILE = False
from train import common, pipeline; common.entry(pipeline.main)")
# PIPE_AHEAD=nocompare: everything ahead but --controller all's comparison (train.pipeline.COMPARE_AHEAD)
[ "${PIPE_AHEAD:-1}" = nocompare ] && pipe=(-c "from train import common, pipeline; pipeline.COMPARE_AHEAD = False
common.entry(pipeline.main)")
# PIPE_AHEAD=guard: the guard's programs ahead but not the stages' fitness nor the next controller's
[ "${PIPE_AHEAD:-1}" = guard ] && pipe=(-c "from drsmc_jax.tune import api; api.AHEAD_STAGES = False
from train import common, pipeline; common.entry(pipeline.main)")
stamp() { python3 -u -c "
import sys, time
t0 = time.time()
for line in sys.stdin:
    print(f'{time.time() - t0:7.1f} {line}', end='', flush=True)"; }
for run in cold warm; do
  lim=COLD_LIMIT; [ $run = warm ] && lim=WARM_LIMIT
  [ "${!lim:-240}" = 0 ] && continue  # 0 skips the run
  echo "=== [t=${SECONDS}s] pipeline ${PIPE_CTRL:-drsmc}, $run cache ($DRSMC_COMPILE_CACHE), compiles ahead ${PIPE_AHEAD:-1}, limit ${!lim:-240}s"
  t0=$(date +%s.%N)
  timeout ${!lim:-240} python3 "${pipe[@]}" --controller ${PIPE_CTRL:-drsmc} --config configs/paper.toml \
    --no-progress ${PIPE_ARGS:-} --out /tmp/pipe_$run$tag 2>&1 | stamp | tee "$OUT/pipeline_$run$tag.log" \
    | grep -v "Finished tracing\|Finished jaxpr\|Compiling \|Persistent compilation cache hit" | cut -c1-220
  t1=$(date +%s.%N)
  echo "=== $run rc=${PIPESTATUS[0]} wall $(python3 -c "print(f'{$t1 - $t0:.1f}')") s" | tee -a "$OUT/pipeline_$run$tag.log"
done
du -sh "$DRSMC_COMPILE_CACHE"; ls "$DRSMC_COMPILE_CACHE" | wc -l
echo "=== [t=${SECONDS}s] done"
