#!/usr/bin/env bash
# Where the fused kernel's time goes on the device: for each batch, tools/fused_check.py --share
# times the DRSMC kernel with its calls apart, paired (on lanes, in a loop), and with the TD's
# apart (unprofiled, so its timings stand); then the same program runs again under Nsight Compute (Firecracker machines
# only), reading every launch of the kernel from the compilation cache the first run filled: its
# timings there are the profiler's, not the kernel's. The stall reasons say whether the warps wait
# on instruction fetch ("no instruction"), on spilled registers ("long scoreboard") or on math.
#   PROF_BATCHES="1600 32768" PROF_LIMIT=200 [PROF_TIMINGS=0] [PROF_ARGS="--blocks 256"] bash tools/device_profile.sh
# PROF_ARGS: more tools/fused_check.py arguments for both runs (--blocks 256: 8 warps a program, two a scheduler)
. "$(dirname "$0")/device_env.sh"
export DRSMC_COMPILE_CACHE=/tmp/xla-cache
stalls=$(printf 'smsp__average_warps_issue_stalled_%s_per_issue_active.ratio,' \
  no_instruction long_scoreboard short_scoreboard wait math_pipe_throttle not_selected selected \
  branch_resolving dispatch_stall lg_throttle mio_throttle imc_miss barrier membar drain sleeping misc)
name=$(python3 -c "from drsmc_jax import fused; print(fused.KERNEL_NAME)")
for B in ${PROF_BATCHES:-1600 32768}; do
  if [ "${PROF_TIMINGS:-1}" != 0 ]; then  # 0: the profiled run only (its kernels' Duration is ncu's)
    echo "=== [t=${SECONDS}s] batch $B: timings"
    timeout ${PROF_LIMIT:-200} python3 tools/fused_check.py --controllers drsmc --batch $B --horizon 2000 --share ${PROF_ARGS:-} \
      2>&1 | grep -v Warning | tee "$OUT/check_$B.log"
  fi
  echo "=== [t=${SECONDS}s] batch $B: counters (ncu)"
  for m in "--metrics ${stalls%,}" ""; do  # without the stall metrics if this ncu lacks one of them
    timeout ${PROF_LIMIT:-200} ncu --clock-control none --kernel-name "regex:$name" \
      --section SpeedOfLight --section LaunchStats --section Occupancy --section SchedulerStats \
      --section WarpStateStats --section InstructionStats --section MemoryWorkloadAnalysis $m \
      python3 tools/fused_check.py --controllers drsmc --batch $B --horizon 2000 --share ${PROF_ARGS:-} \
      > "$OUT/ncu_$B.txt" 2>&1
    rc=$?; echo "ncu rc=$rc"; [ $rc = 0 ] && break
    tail -n 5 "$OUT/ncu_$B.txt"
  done
  grep -E "^drsmc |^  $name|Registers Per|Local Memory|Duration|Executed Ipc Active|Issue Slots Busy|Warp Cycles Per Issued|Achieved Occupancy|No Eligible|Executed Instructions  |stalled_(no_instruction|long_scoreboard|wait|short_scoreboard|math_pipe|not_selected|selected|branch|dispatch|mio|lg)" \
    "$OUT/ncu_$B.txt" | cut -c1-160
done
echo "=== [t=${SECONDS}s] done"
