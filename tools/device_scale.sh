#!/usr/bin/env bash
# Issue 4 + issue 7 figures on the lent device machine, in one call (mujoco wheels in .whl/):
#   bash tools/device_scale.sh
# GA seconds/generation at the paper budget; per-step latency of the closed loop at
# batch 400/1600/4096 with XLA's defaults vs command buffers that take in the while
# loop (+WHILE,+CONDITIONAL) vs none, and lax.scan unroll; jax.grad through 2000
# steps at batch 1600 (population 400 x 4 scenarios). Every step runs under a
# shared deadline so the call ends inside its 10 minutes with its logs.
. "$(dirname "$0")/device_env.sh"
J=/tmp/scale_json; rm -rf $J; mkdir -p $J
DEADLINE=$((SECONDS + ${BUDGET_S:-550}))
CB_WHILE="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
CB_OFF="--xla_gpu_enable_command_buffer="

step() {  # step LIMIT_S NAME XLA_FLAGS args...  (python3 -m train.bench args, JSON to $J/NAME.json)
  local lim=$1 name=$2 flags=$3; shift 3
  local left=$((DEADLINE - SECONDS))
  if [ $left -lt 25 ]; then echo "=== SKIP $name (no time left)"; return; fi
  [ $lim -gt $left ] && lim=$left
  echo "=== [t=${SECONDS}s] $name XLA_FLAGS='$flags' limit ${lim}s: train.bench $*"
  XLA_FLAGS="$flags" timeout $lim python3 -m train.bench --c-batch 64 --json $J/$name.json "$@"
  echo "=== [t=${SECONDS}s] $name rc=$?"
}

{
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
python3 -c "import jax, jaxlib, mujoco; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__, 'mujoco', mujoco.__version__, jax.devices())"
step 170 ga_default "" --ga --skip-loop --controller drsmc,pid --config configs/paper.toml
step 140 grad_drsmc "" --grad --skip-loop --controller drsmc --batches 1600 --horizon 2000 --config configs/paper.toml
step 70 pid_default "" --controller pid --batches 400,1600,4096
step 70 pid_cbwhile "$CB_WHILE" --controller pid --batches 400,1600,4096
step 60 pid_unroll4 "" --controller pid --batches 1600 --unroll 4
step 50 drsmc_default "" --controller drsmc --batches 1600
step 50 drsmc_cbwhile "$CB_WHILE" --controller drsmc --batches 1600
step 40 pid_cboff "$CB_OFF" --controller pid --batches 1600
step 80 grad_pid "" --grad --skip-loop --controller pid --batches 1600 --horizon 2000 --config configs/paper.toml
} 2>&1 | tee $OUT/scale.log

python3 - $J <<'PY' 2>&1 | tee $OUT/summary.txt
import json, pathlib, sys
rows = []
for f in sorted(pathlib.Path(sys.argv[1]).glob("*.json")):
    r = json.loads(f.read_text())
    for c in r.get("closed_loop", []):
        print(f"{f.stem:<16}{c['controller']:<8}b={c['batch']:<6}u={c['unroll']:<3}{c['steps_per_s']:>14,.0f} steps/s "
              f"{c['batch'] / c['steps_per_s'] * 1e6:8.1f} us/step  kernels/step {c.get('kernels_per_step')}  "
              f"compile {c['compile_s']:.1f}s")
    for name, g in r.get("ga", {}).items():
        print(f"{f.stem:<16}{name:<8}" + "  ".join(f"{t}: {g[t]['seconds_per_generation']:.3f} s/gen "
              f"{g[t]['candidate_evals_per_s']:,.0f} evals/s" for t in ("eso", "law") if t in g)
              + f"  pipeline estimate {g['pipeline_estimate_s']:.0f} s")
    for g in r.get("grad", []):
        print(f"{f.stem:<16}{g['controller']:<8}b={g['batch']:<6}" + "  ".join(
            f"{t}: {g[t]['steps_per_s']:,.0f} steps/s {g[t]['seconds']:.3f}s temp {(g[t]['temp_bytes'] or 0)/2**20:,.0f} MiB "
            f"peak {(g[t]['peak_bytes_in_use'] or 0)/2**20:,.0f} MiB" for t in ("forward", "grad")))
    if r.get("peak_bytes_in_use"):
        print(f"{f.stem:<16}process peak_bytes_in_use {r['peak_bytes_in_use'] / 2**20:,.0f} MiB")
PY
tar czf $OUT/scale_json.tar.gz -C $J .
