"""The fused kernel's GPU build on a host with no GPU: Triton compile time, registers,
spills and the main loop's instruction mix, for sm_90 (H100/H200).

    python tools/triton_offline.py --controllers pid,drsmc [--batch 1600] [--chunk 256]

Needs, besides the project: the CUDA plugin of the installed jaxlib on PYTHONPATH
(pip install --no-deps --target DIR jax-cuda12-plugin==V jax-cuda12-pjrt==V, V =
jaxlib's version; it registers Triton's compiler with no GPU present) and, for the
register and instruction figures, ptxas (pip nvidia-cuda-nvcc-cu12) and nvdisasm (pip
nvidia-cuda-nvdisasm), found on PATH or given with --ptxas / --nvdisasm. Run with
JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 (no CUDA runtime here). A proxy for the device's
build: there (jax 0.11.2) the lowering only serializes the Triton module and XLA's GPU
compiler runs its own Triton at compile time; the passes are Triton's in both, their
versions may differ. This host is also slower than the device's CPU.
"""
import argparse
import collections
import os
import re
import shutil
import subprocess
import tempfile
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np


def _capture_triton():
    """Route the Pallas lowering through jaxlib's Triton compile (as jaxlib > 0.10.2 does)
    and keep each kernel's PTX and compile time."""
    from jax._src.lib import triton
    from jax._src.pallas.triton import pallas_call_registration as reg
    jax.devices()  # plugins register their compilers as the backends start
    if not triton.has_compilation_handler("CUDA"):
        raise SystemExit("error: no Triton compiler for CUDA: put jax-cuda12-plugin (jaxlib's version) on "
                         "PYTHONPATH and set JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1")
    reg.jaxlib_version = (0, 11, 0)  # jax 0.10.2's branch that compiles at lowering
    got = []
    compile_ = triton.compile

    def timed(platform, module, arch, **kw):
        t0 = time.perf_counter()
        r = compile_(platform, module, arch, **kw)
        got.append((r.asm, time.perf_counter() - t0))
        return r
    reg.triton.compile = timed
    return got


def _loop_mix(sass: str):
    """Instructions of the longest backward branch (the step loop) by opcode."""
    ins, labels = [], {}
    for line in sass.splitlines():
        m = re.match(r"\s*(\.L_x_\d+):", line)
        if m:
            labels[m.group(1)] = len(ins)
            continue
        m = re.match(r"\s*/\*[0-9a-f]{4,}\*/\s+(.*?);", line)
        if m:
            ins.append(m.group(1))
    best = (0, 0, 0)
    for i, s in enumerate(ins):
        m = re.search(r"BRA\s+`?\(?(\.L_x_\d+)", s)
        if m and labels.get(m.group(1), i) < i and i - labels[m.group(1)] > best[0]:
            best = (i - labels[m.group(1)], labels[m.group(1)], i)
    body = ins[best[1]:best[2] + 1]
    ops = collections.Counter(re.sub(r"^@!?U?P\w+\s+", "", s).split()[0].split(".")[0] for s in body)
    # as executed: the paired calls' loop (scalarize.sharing: a backward branch inside the step
    # loop over 256 instructions or more) twice; libdevice's short loops (the sines' cold
    # large-argument path) once, as all the code is
    run = list(body)
    for i in range(len(body) - 2, -1, -1):
        m = re.search(r"BRA\s+`?\(?(\.L_x_\d+)", body[i])
        t = labels.get(m.group(1)) if m else None
        if t is not None and best[1] < t <= best[1] + i - 256:
            a = t - best[1]
            run[a:a] = run[a:i + 1]
    return len(ins), best[0], ops, run


# Assumed dependent-issue latencies [cycles] for the estimate below (Hopper, order of magnitude):
# fixed-latency ALU 4, the special-function unit 18, local / global loads from L1 32 / 40.
LATENCY = {"MUFU": 18, "LDL": 32, "LDG": 40, "LDS": 24, "I2F": 12, "F2I": 12, "F2F": 12, "DMUL": 16, "DADD": 16,
           "DFMA": 16, "S2R": 20, "SHFL": 24}
NO_DEST = ("STL", "STG", "STS", "BRA", "EXIT", "BSYNC", "BSSY", "NOP", "RED", "ATOM")


def _issue_estimate(body, iters: int = 3) -> int:
    """Cycles a loop iteration (`body` as executed) takes for ONE warp issuing in order, one instruction a cycle,
    each waiting for its operands (register and predicate dependencies, LATENCY above): the
    latency-bound floor of a step where a multiprocessor holds one warp (the GA's 1600
    rollouts). Instruction fetch, bank conflicts and the scheduler's own stalls are not in it."""
    ready = collections.defaultdict(int)
    t, per = 0, 0
    for _ in range(iters):  # the last iteration sees the loop-carried registers' timing
        t0 = t
        for text in body:
            text = re.sub(r"\(\*.*?\*\)", "", text)
            m = re.match(r"@!?(U?P\w+)\s+(.*)", text)
            pred, text = (m.group(1), m.group(2)) if m else (None, text)
            op, _, rest = text.partition(" ")
            base = op.split(".")[0]
            args = [a.strip() for a in rest.split(",")] if rest.strip() else []
            regs = lambda a: re.findall(r"\b(U?R\d+|U?P\d+)\b", a)  # noqa: E731
            if base in NO_DEST or not args:
                dests, srcs = [], [r for a in args for r in regs(a)]
            else:
                n_dst = 2 if base in ("FSETP", "ISETP", "DSETP", "PLOP3", "LOP3") and len(args) > 1 \
                    and re.match(r"!?U?P", args[1]) else 1
                dests = [r for a in args[:n_dst] for r in regs(a)]
                srcs = [r for a in args[n_dst:] for r in regs(a)]
            srcs += [pred] if pred else []
            start = max([t + 1] + [ready[r] for r in srcs])
            for d in dests:
                ready[d] = start + LATENCY.get(base, 4)
                if op.endswith(".64") and d[0] == "R":
                    ready[f"R{int(d[1:]) + 1}"] = start + LATENCY.get(base, 4)
            t = start
        per = t - t0
    return per


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", default="pid,drsmc")
    ap.add_argument("--batch", type=int, default=1600)
    ap.add_argument("--horizon", type=int, default=2000)
    ap.add_argument("--block", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=None, help="values per memory access (fused.CHUNK)")
    ap.add_argument("--ptxas", default=shutil.which("ptxas"))
    ap.add_argument("--nvdisasm", default=shutil.which("nvdisasm"))
    ap.add_argument("--keep", default=None, help="folder to keep the PTX and SASS in")
    ap.add_argument("--hw-math", action="store_true",
                    help="the GPU's sin.approx / cos.approx in place of libdevice's (fused.HW_MATH; "
                    "without it libdevice's, whatever the default)")
    ap.add_argument("--apart", action="store_true",
                    help="the plant's and the nominal model's dynamics as two pieces of code (fused.SHARE_CALLS off)")
    ap.add_argument("--pair", default=None, choices=("lanes", "loop"),
                    help="how paired calls run (fused.PAIR; default its own)")
    ap.add_argument("--fhan-apart", action="store_true", help="the TD's two fhan calls apart (td.SHARE_FHAN off)")
    ap.add_argument("--actuator", default="ideal", choices=("ideal", "mlp"),
                    help="mlp: an actuation network (actuation_net's shape, random weights) in the loop")
    ap.add_argument("--net-kernel", default=None, choices=("off", "loop"),
                    help="how the kernel runs the actuation network (fused.NET_KERNEL; default its own)")
    args = ap.parse_args()
    got = _capture_triton()
    from drsmc_jax import config as cfglib, controllers, fused, objectives, tune
    from drsmc_jax.plant import resolve_backend
    if args.chunk:
        fused.CHUNK = args.chunk
    fused.HW_MATH = args.hw_math
    fused.SHARE_CALLS = not args.apart  # whatever the batch ("auto" pairs below fused.SMALL_BATCH only)
    fused.PAIR = args.pair or fused.PAIR
    fused.NET_KERNEL = args.net_kernel or fused.NET_KERNEL
    from drsmc_jax import td
    td.SHARE_FHAN = not args.fhan_apart
    cfg = cfglib.load_config()
    arm0 = cfglib.arm_from_config(cfg)
    st = tune.settings_from_config(cfg)
    B, T = args.batch, args.horizon
    sc = tune.sample_scenarios(jax.random.PRNGKey(0), B, arm0, cfglib.q0_from_config(cfg, arm0), st.train, T * arm0.dt)
    red = objectives.law_reducer(arm0.dt, T, st.law_w, u_scale=np.asarray(arm0.rated_torque))
    arm = resolve_backend(arm0, "fused")
    act = None
    if args.actuator == "mlp":
        from drsmc_jax import actuation_net as an
        act = an.mlp_actuator(an.untrained(arm.nj, arm.joint_names, 1.0 / arm.dt), arm.rated_torque)
    out = args.keep or tempfile.mkdtemp()
    os.makedirs(out, exist_ok=True)
    print(f"sm_90, batch {B}, horizon {T}, block {args.block or 'default'}, chunk {fused.CHUNK}, "
          f"{'hardware' if args.hw_math else 'libdevice'} sin/cos, actuator {args.actuator}"
          f"{' (network: ' + fused.NET_KERNEL + ')' if args.actuator == 'mlp' else ''}, "
          f"dynamics {'apart' if args.apart else 'paired on ' + fused.PAIR}{', fhan apart' if args.fhan_apart else ''}, "
          f"jax {jax.__version__}")
    for name in args.controllers.split(","):
        c = controllers.make(name, arm)
        p = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), cfglib.default_gains(cfg, c, arm.nj, arm))
        run = jax.jit(fused.make_batched(arm, c, T, sensor=cfglib.sensor_from_config(cfg), reducer=red,
                                         actuator=act, mode="pallas", block=args.block))
        del got[:]
        t0 = time.perf_counter()
        run.trace(p, sc).lower(lowering_platforms=("cuda",))
        lower = time.perf_counter() - t0
        (ptx, sec), = got
        print(f"{name:<6} lowering {lower:6.1f} s, of which Triton -> PTX {sec:6.1f} s; PTX {len(ptx):,} chars")
        ptx_path = os.path.join(out, f"{name}.ptx")
        open(ptx_path, "w").write(ptx)
        if not args.ptxas:
            continue
        cubin = os.path.join(out, f"{name}.cubin")
        arch = re.search(r"\.target\s+(sm_\w+)", ptx).group(1)
        r = subprocess.run([args.ptxas, f"-arch={arch}", "-v", ptx_path, "-o", cubin], capture_output=True, text=True)
        info = " ".join(r.stderr.split())
        regs = re.search(r"Used (\d+) registers", info)
        spill = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", info)
        print(f"{name:<6} ptxas: {regs.group(1) if regs else '?'} registers, spill stores/loads "
              f"{spill.group(1) if spill else '?'}/{spill.group(2) if spill else '?'} bytes")
        if args.nvdisasm:
            sass = subprocess.run([args.nvdisasm, cubin], capture_output=True, text=True).stdout
            n, body, ops, loop_ins = _loop_mix(sass)
            top = ", ".join(f"{k} {v}" for k, v in ops.most_common(8))
            print(f"{name:<6} SASS: {n:,} instructions, step loop {body:,} = {body * 16 / 1024:.0f} KiB of code "
                  f"(static, cold paths included): "
                  f"local loads {ops['LDL']}, local stores {ops['STL']}, global loads {ops['LDG']}; {top}")
            cyc = _issue_estimate(loop_ins)
            print(f"{name:<6} in-order issue estimate for one warp ({len(loop_ins):,} instructions executed a step): "
                  f"{cyc:,} cycles a step = "
                  f"{cyc / 1.98e3:.2f} us at 1.98 GHz (dependencies only; no instruction fetch)")


if __name__ == "__main__":
    main()
