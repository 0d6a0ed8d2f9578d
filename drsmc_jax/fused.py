"""The fused closed loop: a batch of rollouts in one loop whose body is straight-line
code over (batch,) vectors.

`scan` takes any body written for ONE rollout (here loop.py's own step: sensor,
controller, actuator, fused serial-chain plant, divergence guard, plus a reducer's
update or recorded fields), traces it once at one rollout's shapes and rewrites it per
element with `scalarize.py`: one source for the control math. Then
  - "pallas": one Pallas (Triton) kernel per batch, each program running a block of
    rollouts through all steps in an in-kernel loop (the GPU path: one launch for the
    whole rollout instead of tens of kernels per control step);
  - "xla": a `lax.scan` of that code (on the 2-core CPU slower than the vmapped scan of
    the fused plant step, BENCHMARKS.md: XLA splits it into about as many loops);
  - "interpret": the kernel in Pallas's interpreter (CPU tests of the GPU path);
  - "auto": "pallas" on a GPU, else "xla".
The sensor noise is drawn ahead with the sensor's own `draw` (the same numbers as the
scan), since the kernel cannot run the PRNG; init (the ESO's gains) and the reducer's
finalize run outside the loop as plain vmapped JAX.

`supported` says why a setup cannot take this path (the MJX plant step, an actuator
that is not fused); callers then use `loop.make_rollout` under `vmap`.
"""
from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import loop, scalarize

MODES = ("auto", "xla", "pallas", "interpret")
# actuators whose apply scalarizes (the network's MLP becomes sums of products with its
# weights folded in as constants)
FUSED_ACTUATORS = ("ideal", "mlp")


def supported(arm, actuator=None) -> str | None:
    """None if the fused loop applies to this arm and actuator, else why not."""
    if arm.backend != "fused":
        return f"the plant step is '{arm.backend}' (the fused loop needs the fused serial-chain step)"
    if actuator is not None and actuator.name not in FUSED_ACTUATORS:
        return f"actuator '{actuator.name}' is not fused (only {', '.join(FUSED_ACTUATORS)} are)"
    return None


def resolve_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"fused loop mode must be one of {MODES}, got {mode!r}")
    if mode == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "xla"
    return mode


def scan(body, fixed, carry, xs, length: int, *, mode: str = "auto", block: int | None = None,
         num_warps: int | None = None, hw_math: bool | str | None = None, share_calls: bool | str | None = None,
         net_kernel: str | None = None):
    """`lax.scan` over a batch with `body`'s code rewritten per element (module doc).

    body(fixed, carry, x, k) -> (carry, y) is written for ONE rollout; here `fixed` and
    `carry` have the batch on axis 0 and `xs` (or None) is (length, batch, ...). Returns
    (carry, ys) with ys (length, batch, ...) (None where body's y is None). `fixed` is
    read once (gains, scenario), `carry` is what the loop updates, `x` the step's input
    (leaves of xs that body never reads are not moved into the loop).
    The kernel runs one rollout per GPU thread, `block` per program (default: 32, one
    warp, below 16384 rollouts, so a small batch still spreads over the multiprocessors;
    else 128 on 4 warps). `hw_math` (True, False or "auto"; default HW_MATH) picks the
    kernel's sines (HW_MATH below); `share_calls` (True, False or "auto"; default SHARE_CALLS)
    whether the kernel pairs the calls of a shareable function (scalarize.sharing), and how
    (PAIR below; or name it: "lanes", "loop"). Paired on lanes, a program runs half the
    rollouts (default 16 on one warp), each on two threads. `net_kernel` (default NET_KERNEL):
    how the kernel runs the actuation network (NET_KERNEL below)."""
    mode = resolve_mode(mode)
    kernel = mode in ("pallas", "interpret")
    B = jax.tree_util.tree_leaves(carry)[0].shape[0]
    k_dtype = jnp.int32 if kernel else jnp.arange(1).dtype
    one = lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
    x1 = None if xs is None else jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[2:], x.dtype), xs)
    net_kernel = NET_KERNEL if net_kernel is None else net_kernel
    if net_kernel not in NET_KERNELS:
        raise ValueError(f"fused.NET_KERNEL must be one of {NET_KERNELS}, got {net_kernel!r}")
    collect = scalarize.collecting() if kernel and net_kernel != "off" else contextlib.nullcontext()
    # the kernel's step keeps its shareable calls as calls, and its kernel ops' weights apart
    with scalarize.marking(kernel), collect as sites:
        closed, shapes_out = jax.make_jaxpr(body, return_shape=True)(
            jax.tree_util.tree_map(one, fixed), jax.tree_util.tree_map(one, carry), x1,
            jax.ShapeDtypeStruct((), k_dtype))
    fixed_leaves = jax.tree_util.tree_leaves(fixed)
    carry_leaves, carry_tree = jax.tree_util.tree_flatten(carry)
    x_all = [] if xs is None else jax.tree_util.tree_leaves(xs)
    y_shapes, y_tree = jax.tree_util.tree_flatten(shapes_out[1])
    # the step inputs the step leaves unread are not moved at all (e.g. a reference signal a
    # controller does not take): zeros stand in for them
    jaxpr = closed.jaxpr
    x_used = _read_inputs(jaxpr, len(fixed_leaves) + len(carry_leaves), len(x_all))
    x_leaves = [x for x, u in zip(x_all, x_used) if u]
    c_kinds = [(x.shape[1:], x.dtype) for x in carry_leaves]
    y_kinds = [(y.shape, y.dtype) for y in y_shapes]
    x_kinds = [(x.shape[2:], x.dtype) for x in x_leaves]
    x_unused = [None if u else scalarize.pack([scalarize.constant(0, x.dtype)] * int(np.prod(x.shape[2:])),
                                              x.shape[2:]) for x, u in zip(x_all, x_used)]
    n_c = sum(int(np.prod(s)) for s, _ in c_kinds)

    def x_objs(x_vecs):  # every x leaf's object, the unused ones zeros
        it = iter(_objs(x_vecs, x_kinds))
        return [next(it) if u else z for u, z in zip(x_used, x_unused)]

    # the kernel contracts multiply-adds (the interpreter as a * b + c: the same numbers as
    # the XLA loop, through the same code path) and divides by a root with one rsqrt (the
    # GPU kernel only: the interpreter keeps the XLA loop's numbers bit for bit)
    fma = {"pallas": _fma_ptx, "interpret": lambda a, b, c: a * b + c}.get(mode)
    def setting(given, default):  # True, False, or "auto": below SMALL_BATCH rollouts
        v = default if given is None else given
        return B < SMALL_BATCH if v == "auto" else bool(v)
    own = _HW_MATH if mode == "pallas" and setting(hw_math, HW_MATH) else {}
    how = share_calls if share_calls in PAIRS else PAIR
    if how not in PAIRS:
        raise ValueError(f"fused.PAIR must be one of {PAIRS}, got {how!r}")
    pair = how if kernel and (share_calls in PAIRS or setting(share_calls, SHARE_CALLS)) else False
    if pair and not scalarize.has_pairs(jaxpr):
        pair = False  # nothing to pair (PID): one thread a rollout
    lanes = 2 if pair == "lanes" else 1

    tab, make_ops = _kernel_tables(sites or [], fma)

    def one_step(fixed_objs, c_vecs, x_vecs, k, batch_shape):
        kk = scalarize.pack([k], ())
        with scalarize.contracting(fma, rsqrt=mode == "pallas"), scalarize.intrinsics(own), \
                scalarize.sharing(pair):
            outs = scalarize.evaluate(jaxpr, closed.consts, fixed_objs + _objs(c_vecs, c_kinds) + x_objs(x_vecs) + [kk])
        vecs = []
        for o, (_, d) in zip(outs, c_kinds + y_kinds):
            vecs += scalarize.vectors(o, batch_shape, d)
        return tuple(vecs[:n_c]), tuple(vecs[n_c:])

    if not kernel:
        fixed_objs = [scalarize.split_batch(x) for x in fixed_leaves]
        c0 = tuple(v for x in carry_leaves for v in scalarize.split_batch(x).reshape(-1))

        def scan_body(c_vecs, xk):
            xl, k = xk
            x_vecs = [v for x in xl for v in scalarize.split_batch(x).reshape(-1)]
            c_vecs, y_vecs = one_step(fixed_objs, c_vecs, x_vecs, k, (B,))
            return c_vecs, _leaves(y_vecs, y_kinds, B)

        c_vecs, ys = jax.lax.scan(scan_body, c0, (x_leaves, jnp.arange(length, dtype=k_dtype)))
    else:
        blk = block or (32 if B < SMALL_BATCH else 128) // lanes
        c_vecs, ys = _pallas_scan(fixed_leaves, carry_leaves, x_leaves, c_kinds, x_kinds, y_kinds, length,
                                  one_step, blk, num_warps or max(1, lanes * blk // 32), mode == "interpret",
                                  tab=tab, make_ops=make_ops)
    carry = jax.tree_util.tree_unflatten(carry_tree, _leaves(c_vecs, c_kinds, B))
    return carry, (jax.tree_util.tree_unflatten(y_tree, ys) if y_kinds else shapes_out[1])


def _read_inputs(jaxpr, n_before: int, n_x: int) -> list:
    """Per step input (the n_x invars after the first n_before), whether jaxpr's outputs
    read it. (The jaxpr itself is run as traced: a DCE'd copy would prune the two dynamics
    calls' bodies apart, and scalarize pairs only calls of one body.)"""
    from jax._src.interpreters import partial_eval as pe
    _, used = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars), instantiate=False)
    return list(used[n_before:n_before + n_x])


def _fma_ptx(a, b, c):
    """a * b + c rounded once (PTX fma.rn), elementwise over a kernel's (block,) vectors."""
    from jax.experimental.pallas import triton as plgpu
    kind = {"float32": ("f32", "f"), "float64": ("f64", "d")}.get(jnp.dtype(a.dtype).name)
    if kind is None:
        return a * b + c
    ty, reg = kind
    return plgpu.elementwise_inline_asm(f"fma.rn.{ty} $0, $1, $2, $3;", args=[a, b, c],
                                        constraints=",".join([f"={reg}"] + [reg] * 3), pack=1,
                                        result_shape_dtypes=[jax.ShapeDtypeStruct(a.shape, a.dtype)])[0]


def _ptx_unary(op):
    """x -> PTX `op` (e.g. sin.approx.f32) on a float32 vector; None for other dtypes."""
    def f(x, dtype):
        if jnp.dtype(dtype) != jnp.float32:
            return None
        from jax.experimental.pallas import triton as plgpu
        return plgpu.elementwise_inline_asm(f"{op} $0, $1;", args=[x], constraints="=f,f", pack=1,
                                            result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, x.dtype)])[0]
    return f


# The kernel's float32 sines and cosines as the GPU's special-function unit computes them
# (sin.approx / cos.approx: absolute error 2^-20.5 on [-pi, pi]) in place of libdevice's
# routines, whose large-argument path keeps a local array and a loop in the step. The loop's
# angles are bounded (q0 +- 2 pi, or the rollout is flagged diverged); float64 keeps
# libdevice's. "auto": below SMALL_BATCH rollouts, where one warp a program runs latency-bound.
# Measured on one H200 (2026-12-20, DRSMC, 2000 steps, same warm machine, BENCHMARKS.md):
# batch 1600 20.55 -> 15.01 us a step (the step loop 144 -> 106 KiB of code, 26 % fewer
# instructions); batch 32768 44.2 -> 48.2 us (it spills 23 % more, which costs where the GPU
# is full); J_e the same to float32's spread (6.61e-2 relative to the fused scan both ways).
HW_MATH = "auto"
KERNEL_NAME = "drsmc_fused_loop"  # the GPU kernel's name, for profilers (tools/device_profile.sh)
SMALL_BATCH = 16384  # below: 32 rollouts a program on one warp, and the hardware sines
def _expm1_via(ex2):
    """expm1 as ex2(x log2 e) - 1, `ex2` the special-function unit's 2^x (ex2.approx: relative
    error about 2^-22), for the actuation network's ELU, whose inputs are <= 0 there: absolute
    error about 1e-7 near 0, float32's own spacing at 1. libdevice's expm1f is some 25
    instructions with branches, and the network calls it 64 times a joint each step."""
    def f(x, dtype):
        y = ex2(x * jnp.asarray(np.log2(np.e), x.dtype), dtype)
        return None if y is None else y - jnp.asarray(1.0, x.dtype)
    return f


# With the actuation network in the loop the ELU's expm1 goes there too. Offline sm_90 (PID,
# batch 1600, session 35): the step loop 23,983 -> 11,560 instructions (375 -> 181 KiB), issue
# estimate 30.6 -> 8.1 us; not yet timed on a device (PID with the network was 72 us a step).
_HW_MATH = {"sin": _ptx_unary("sin.approx.f32"), "cos": _ptx_unary("cos.approx.f32"),
            "expm1": _expm1_via(_ptx_unary("ex2.approx.ftz.f32"))}


# The kernel runs the plant's and the nominal model's dynamics (DRSMC, SMC) as one piece of code
# in a loop of two (scalarize.sharing). Offline sm_90 (session 23): DRSMC's step loop 106 -> 78
# KiB, 4 % more instructions executed. "auto": below SMALL_BATCH rollouts, where one warp a
# multiprocessor runs the step and its time grows with the code's size (BENCHMARKS.md); on a
# full GPU the executed instructions count more. Not yet timed on a device.
SHARE_CALLS = "auto"
# How: "lanes", the two calls at once on two threads (each (..., 2) vector holds call a's
# value and call b's, one a thread; the rest of the step runs on both threads of the
# rollout alike), or "loop", one after the other in one thread. Offline sm_90 (DRSMC, batch
# 1600, hardware sines, session 30): lanes executes 4,357 instructions a step against the
# loop's 7,033 (issue estimate 4.14 vs 4.84 us), 68 vs 69 KiB of code, spills 1,188 vs 1,632
# bytes; it pays 78 shuffles to move values between the two layouts. Not yet timed on a device.
PAIRS = ("lanes", "loop")
PAIR = "lanes"

# A barrier at each step of the kernel: a program's warps then run the same code at the same
# time, so the multiprocessor fetches the long step's instructions once for all of them
# rather than once a warp (a guess for the full GPU: at batch 32768, 8 warps a multiprocessor,
# an H200 ran PID and DRSMC at about 11 and 14 % of the issue estimate, BENCHMARKS.md). Off
# until timed (tools/fused_check.py --sync).
SYNC_WARPS = False


# The actuation network's MLPs in the kernel: "off", scalarized like the rest of the step,
# each weight an immediate of its own FFMA; "loop", one loop over the joints whose body runs
# a joint's MLP, the weights read from a table in memory, SUPER rows of it a load. Offline
# sm_90 (PID + network, batch 1600, hardware math, BENCHMARKS.md): the step loop 181 -> 84
# KiB of code, 11,561 -> 7,493 instructions executed a step, issue estimate 8.14 -> 7.29 us;
# it spills more (local loads 133 -> 416 a step) and Triton compiles it 4-5x longer (22.6
# -> 108 s on the 2-core host). Timed on one H200 (batch 1600, 2026-12-22, tools/fused_check.py
# --net-kernel): PID + network 37.0 -> 34.1 us a step, DRSMC + network 45.6 -> 46.8 us, its
# build 2x / 1.5x longer, so "off" stays the default; the interpreter runs "loop" in CI.
# SUPER 4 / 16 / 32: 80 / 102 / 112 KiB, compiles 135 / 72 / 45 s.
NET_KERNELS = ("off", "loop")
NET_KERNEL = "off"
SUPER = 8


def _pow2(n: int) -> int:
    return 1 << max(0, (int(n) - 1).bit_length())


def _kernel_tables(sites, fma):
    """(table, make_ops) for the kernel ops traced in a step (scalarize.kernel_op): the
    MLPs' weights as one array and make_ops(ref, z) -> the handler that reads them inside
    the kernel (its multiply-adds as `fma`); (None, None) where there are none."""
    if not sites:
        return None, None
    if len(sites) > 1 or sites[0][0] != "mlp":
        raise NotImplementedError(f"fused loop: kernel ops {[n for n, _ in sites]} (one 'mlp' site is handled)")
    tab, layout = _mlp_table(sites[0][1])

    def make_ops(ref, z):
        return {"mlp": lambda site, ins: _net_kernel(ref, z, fma, layout, ins[0])}
    return jnp.asarray(tab), make_ops


def _mlp_table(ws):
    """The per-joint MLPs' weights (actuation_net._layers: kernels (nj, in, out), biases
    (nj, out)) as a table of rows of `width` values: per joint `stride` rows (a multiple of
    SUPER), each hidden layer's kernel (a row an input) then its bias row, the output
    layer's kernel as a row and its bias in column 0 of the next. Stored SUPER rows to a row
    of the returned array, which ends in a zero row (the kernel's row offset, _pallas_scan).
    Returns (array, (stride, [(inputs, outputs)] of the hidden layers, width))."""
    ks = [np.asarray(w) for w in ws[0::2]]
    bs = [np.asarray(w) for w in ws[1::2]]
    if ks[-1].shape[-1] != 1:
        raise ValueError(f"fused loop: the network's last layer has {ks[-1].shape[-1]} outputs, not 1")
    nj = ks[0].shape[0]
    dims = [k.shape[1:] for k in ks[:-1]]
    width = max(16, _pow2(max(o for _, o in dims)), _pow2(ks[-1].shape[1]))
    stride = -(-(sum(i + 1 for i, _ in dims) + 2) // SUPER) * SUPER
    tab = np.zeros((nj * stride, width), ks[0].dtype)
    for j in range(nj):
        r = j * stride
        for k, b in zip(ks[:-1], bs[:-1]):
            n_in, n_out = k.shape[1:]
            tab[r:r + n_in, :n_out] = k[j]
            tab[r + n_in, :n_out] = b[j]
            r += n_in + 1
        tab[r, :ks[-1].shape[1]] = ks[-1][j, :, 0]
        tab[r + 1, 0] = bs[-1][j, 0]
    sup = tab.reshape(nj * stride // SUPER, SUPER * width)
    sup = np.concatenate([sup, np.zeros((_pow2(len(sup) + 1) - len(sup), sup.shape[1]), sup.dtype)])
    return sup, (stride, dims, width)


def _net_kernel(ref, z, fma, layout, x):
    """The per-joint MLPs on the program's rollouts: x (nj, inputs) of (block,) vectors
    (normalised) -> [(nj,) of (block,) vectors]. One loop over the joints: its body picks
    the joint's inputs (selects) and runs its MLP (ELU hidden layers, one linear output),
    its weights loaded SUPER table rows at a time from row z + joint * stride / SUPER (z:
    zero, but not known to be: loop-invariant loads were hoisted out of the step and spilled)
    and broadcast over the block."""
    stride, dims, width = layout
    x = np.asarray(x, object)
    nj = x.shape[0]
    template = next(e for e in x.reshape(-1) if not scalarize.is_const(e))
    dtype = template.dtype
    vec = lambda e: jnp.full(template.shape, e, dtype) if scalarize.is_const(e) else e  # noqa: E731
    xs = [[vec(e) for e in x[j]] for j in range(nj)]
    from jax.experimental import pallas as pl
    nb = template.shape[0]

    def joint(j, outs):
        base = z + j * (stride // SUPER)
        loaded = {}

        def row(r):  # the joint's table row r as `width` (block,) vectors; SUPER rows a load
            s = r // SUPER
            if s not in loaded:
                loaded[s] = _split_cols(jnp.broadcast_to(ref[pl.ds(base + s, 1), :], (nb, ref.shape[1])), ref.shape[1])
            return loaded[s][(r % SUPER) * width:(r % SUPER + 1) * width]

        def pick(vals):  # vals[j], the joint's own
            v = vals[-1]
            for jj in range(nj - 2, -1, -1):
                v = jnp.where(j == jj, vals[jj], v)
            return v
        h = [pick([xs[jj][i] for jj in range(nj)]) for i in range(x.shape[1])]
        r = 0
        for n_in, n_out in dims:
            acc = row(r + n_in)[:n_out]
            for i in range(n_in):
                wi = row(r + i)
                acc = [fma(h[i], wi[o], acc[o]) for o in range(n_out)]
            h = [jnp.where(a > 0, a, scalarize.intrinsic("expm1", jnp.minimum(a, 0), dtype)) for a in acc]
            r = r + n_in + 1
        y = row(r + 1)[0]
        wo = row(r)
        for i, hi in enumerate(h):
            y = fma(hi, wo[i], y)
        return tuple(jnp.where(j == jj, y, o) for jj, o in enumerate(outs))

    zero = jnp.zeros(template.shape, dtype)
    return [scalarize.pack(list(jax.lax.fori_loop(0, nj, joint, (zero,) * nj)), (nj,))]


def _objs(vecs, kinds) -> list:
    out, i = [], 0
    for s, _ in kinds:
        n = int(np.prod(s))
        out.append(scalarize.pack(list(vecs[i:i + n]), s))
        i += n
    return out


def _leaves(vecs, kinds, B) -> list:
    """Flat (B,) vectors -> (B, *s) arrays."""
    out, i = [], 0
    for s, d in kinds:
        n = int(np.prod(s))
        out.append((jnp.stack(vecs[i:i + n], -1) if n else jnp.zeros((B, 0), d)).reshape((B,) + tuple(s)))
        i += n
    return out


def _carrier(kinds):
    """The float dtype a kernel's values travel in: its floats' own, where there is one."""
    floats = {jnp.dtype(d) for _, d in kinds if jnp.issubdtype(d, jnp.floating)}
    return floats.pop() if len(floats) == 1 else None


def _storage(dtype, carrier=None):
    """The dtype `dtype` travels in. Bools and ints of up to 32 bits go in the float carrier
    (bit for bit in float32, by value in float64, exact either way), so each chunk of a
    kernel's inputs and outputs is one memory access whatever the mix of dtypes (every
    access costs Triton's coalescing pass a slice of the whole kernel)."""
    d = jnp.dtype(dtype)
    if carrier is not None and (d == carrier or d == jnp.bool_ or (jnp.issubdtype(d, jnp.integer) and d.itemsize <= 4)):
        return jnp.dtype(carrier)
    return jnp.dtype(jnp.int32) if d == jnp.bool_ else d


def _encode(x, st):
    """x in its storage dtype st (_storage)."""
    d = jnp.dtype(x.dtype)
    if d == st:
        return x
    if st == jnp.float32:  # an int of up to 32 bits, or a bool: its bits
        if d == jnp.bool_ or d.itemsize < 4:
            x = x.astype(jnp.int32)
        return jax.lax.bitcast_convert_type(x, jnp.float32)
    return x.astype(st)  # by value: into float64, or a bool into int32


def _decode(v, dtype):
    """_encode's inverse: v (in its storage dtype) back in `dtype`."""
    d = jnp.dtype(dtype)
    if d == v.dtype:
        return v
    if v.dtype == jnp.float32:
        v = jax.lax.bitcast_convert_type(v, d if d != jnp.bool_ and d.itemsize == 4 else jnp.int32)
    return v != 0 if d == jnp.bool_ else v.astype(d)


# Values per memory access in the kernel. Triton's coalescing pass computes, for every
# load and store, the slice of all ops connected to it (quadratic in the kernel's size),
# so its compile time grows with the number of accesses x the square of the code: one
# (block, CHUNK) access instead of CHUNK (block,) ones cut it (BENCHMARKS.md).
CHUNK = 256


def _chunks(n: int) -> tuple[int, int]:
    """(values per access, accesses) for n values: power-of-2 widths (Triton's split/join)."""
    if n == 0:
        return 1, 0
    w = min(CHUNK, _pow2(n))
    return w, -(-n // w)


def _split_cols(x, w):
    """(block, w) -> w (block,) vectors, in order (halving splits)."""
    return [p.reshape(x.shape[0]) for p in jnp.split(x, w, axis=1)] if w > 1 else [x.reshape(x.shape[0])]


def _join_cols(vecs):
    """len 2^m list of (block,) vectors -> (block, 2^m), in order (pairwise joins)."""
    parts = [v[:, None] for v in vecs]
    while len(parts) > 1:
        parts = [jnp.swapaxes(jnp.stack([a, b], axis=-1), 1, 2).reshape(a.shape[0], 2 * a.shape[1])
                 for a, b in zip(parts[::2], parts[1::2])]
    return parts[0]


def _pallas_scan(fixed_leaves, carry_leaves, x_leaves, c_kinds, x_kinds, y_kinds, length, one_step, block,
                 num_warps, interpret, tab=None, make_ops=None):
    """The whole scan as one pallas_call: program i runs rollouts [i*block, (i+1)*block).
    Inputs are packed per storage dtype as (Bp, R) arrays (xs and ys: (length, Bp, R)),
    one rollout's values contiguous, and moved in (block, w) chunks (CHUNK above)."""
    from jax.experimental import pallas as pl

    B = carry_leaves[0].shape[0]
    Bp = -(-B // block) * block

    carrier = _carrier(c_kinds + x_kinds + y_kinds + [(x.shape[1:], x.dtype) for x in fixed_leaves])

    def columns(x, lead):  # (*lead, B, *s) -> (*lead, Bp, n) in its storage dtype
        x = _encode(x.reshape(x.shape[:lead + 1] + (-1,)), _storage(x.dtype, carrier))
        return jnp.pad(x, [(0, 0)] * lead + [(0, Bp - B), (0, 0)], mode="edge")

    def layout(kinds):  # -> ([(dtype, col)] per element, {dtype: (width, n chunks)})
        cols, slots = {}, []
        for s, d in kinds:
            st = _storage(d, carrier)
            for _ in range(int(np.prod(s))):
                slots.append((st, cols.get(st, 0)))
                cols[st] = cols.get(st, 0) + 1
        return slots, {d: _chunks(n) for d, n in cols.items()}

    def pack(leaves, lead, shape):  # -> {dtype: (*lead, Bp, w * n chunks)}
        groups = {}
        for x in leaves:
            c = columns(x, lead)
            if c.shape[-1]:  # an empty leaf has no columns (nor, alone, a dtype in `shape`)
                groups.setdefault(c.dtype, []).append(c)
        out = {}
        for d, g in groups.items():
            a = jnp.concatenate(g, axis=-1)
            w, n = shape[d]
            out[d] = jnp.pad(a, [(0, 0)] * (lead + 1) + [(0, w * n - a.shape[-1])])
        return out

    in_kinds = [(x.shape[1:], x.dtype) for x in fixed_leaves] + c_kinds
    in_slots, in_shape = layout(in_kinds)
    x_slots, x_shape = layout(x_kinds)
    c_slots, c_shape = layout(c_kinds)
    y_slots, y_shape = layout(y_kinds)
    in_arr = pack(fixed_leaves + carry_leaves, 0, in_shape)
    x_arr = pack(x_leaves, 1, x_shape) if x_leaves else {}
    in_keys, x_keys, c_keys, y_keys = list(in_arr), list(x_arr), list(c_shape), list(y_shape)
    kind_of = lambda kinds: [d for s, d in kinds for _ in range(int(np.prod(s)))]
    dtypes_in, dtypes_x = kind_of(in_kinds), kind_of(x_kinds)
    fixed_kinds = in_kinds[:len(fixed_leaves)]
    n_fixed = len(kind_of(fixed_kinds))

    def read(refs, shape, slots, dtypes, b0, k=None):
        cols = {}
        for d, (w, n) in shape.items():
            cols[d] = []
            for c in range(n):
                idx = (pl.ds(b0, block), pl.ds(c * w, w))
                cols[d] += _split_cols(refs[d][idx if k is None else (k,) + idx], w)
        return [_decode(cols[st][col], d) for (st, col), d in zip(slots, dtypes)]

    def write(refs, shape, slots, vecs, b0, k=None):
        cols = {d: [None] * (w * n) for d, (w, n) in shape.items()}
        for v, (st, col) in zip(vecs, slots):
            cols[st][col] = _encode(v, st)
        for d, (w, n) in shape.items():
            zero = jnp.zeros((block,), d)
            for c in range(n):
                chunk = _join_cols([zero if v is None else v for v in cols[d][c * w:(c + 1) * w]])
                idx = (pl.ds(b0, block), pl.ds(c * w, w))
                refs[d][idx if k is None else (k,) + idx] = chunk

    def kernel(*refs):
        it = iter(refs)
        r_in = {d: next(it) for d in in_keys}
        r_x = {d: next(it) for d in x_keys}
        r_tab = next(it) if tab is not None else None
        r_c = {d: next(it) for d in c_keys}
        r_y = {d: next(it) for d in y_keys}
        b0 = pl.program_id(0) * block
        vals = read(r_in, in_shape, in_slots, dtypes_in, b0)
        fixed_objs = _objs(vals[:n_fixed], fixed_kinds)

        def body(k, carry):
            # with a weights table, a row offset carried from step to step, read from the
            # table's zero row: its loads then stay in the step (hoisted out of the loop, the
            # network's weights took registers and spilled, offline sm_90)
            c_vecs, z = carry if tab is not None else (carry, None)
            k = k.astype(jnp.int32)
            if SYNC_WARPS and not interpret:
                from jax.experimental.pallas import triton as plgpu
                plgpu.debug_barrier()
            x_vecs = read(r_x, x_shape, x_slots, dtypes_x, b0, k) if x_slots else []
            with scalarize.kernel_ops(make_ops(r_tab, z) if tab is not None else {}):
                c_vecs, y_vecs = one_step(fixed_objs, c_vecs, x_vecs, k, (block,))
            if y_slots:
                write(r_y, y_shape, y_slots, y_vecs, b0, k)
            if tab is None:
                return c_vecs
            return c_vecs, z + r_tab[tab.shape[0] - 1 + z, 0].astype(jnp.int32)

        c0 = tuple(vals[n_fixed:])
        out = jax.lax.fori_loop(0, length, body, c0 if tab is None else (c0, jnp.int32(0)))
        c_vecs = out if tab is None else out[0]
        write(r_c, c_shape, c_slots, c_vecs, b0)

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    out_shape = [jax.ShapeDtypeStruct((Bp, w * n), d) for d, (w, n) in c_shape.items()] + \
        [jax.ShapeDtypeStruct((length, Bp, w * n), d) for d, (w, n) in y_shape.items()]
    outs = pl.pallas_call(kernel, grid=(Bp // block,), out_shape=out_shape, interpret=interpret,
                          name=KERNEL_NAME, **kw)(
        *[in_arr[d] for d in in_keys], *[x_arr[d] for d in x_keys], *([] if tab is None else [tab]))
    c_out = dict(zip(c_keys, outs[:len(c_keys)]))
    y_out = dict(zip(y_keys, outs[len(c_keys):len(c_keys) + len(y_keys)]))

    c_vecs = [_decode(c_out[st][:B, col], d) for (st, col), d in zip(c_slots, kind_of(c_kinds))]
    ys, i = [], 0
    for s, d in y_kinds:
        n = int(np.prod(s))
        cols = [_decode(y_out[st][:, :B, col], d) for st, col in y_slots[i:i + n]]
        ys.append((jnp.stack(cols, -1) if n else jnp.zeros((length, B, 0), d)).reshape((length, B) + tuple(s)))
        i += n
    return c_vecs, ys


def make_batched(arm, controller, horizon: int, *, sensor, reducer: loop.Reducer | None = None,
                 record=(), actuator=None, q_bound: float = loop.Q_BOUND, dq_bound: float = loop.DQ_BOUND,
                 mode: str = "auto", block: int | None = None, num_warps: int | None = None,
                 hw_math: bool | str | None = None, share_calls: bool | str | None = None,
                 net_kernel: str | None = None):
    """`run(params, scenario)` for a batch: every leaf of params and scenario has the batch
    on axis 0 (rollout i runs params[i] on scenario[i]). With `reducer`, returns
    (reducer.finalize(acc), diverged) like `jax.vmap(loop.make_rollout(..., reducer=...))`;
    else a dict of the `record` fields (batch, horizon, nj) and "diverged"."""
    why = supported(arm, actuator)
    if why:
        raise ValueError(f"fused loop: {why}")
    unknown = set(record) - set(loop.ALL_FIELDS) | ({"aux"} & set(record))
    if unknown:
        raise ValueError(f"fused loop: cannot record {sorted(unknown)}")
    init, step, sens = loop._make_step(arm, controller, sensor, actuator, q_bound, dq_bound, None)
    if sens.draw is None or sens.read_with is None:
        raise ValueError(f"fused loop: sensor '{sens.name}' cannot draw its noise ahead")

    def body(fixed, carry, x, k):
        params, scen = fixed
        inner, acc = carry
        noise, signals = x
        inner, rec = step(params, scen, inner, k, noise, signals)
        if reducer is not None:
            return (inner, reducer.update(acc, rec, k)), None
        return (inner, acc), {f: rec[f] for f in record}

    def run(params, scen):
        dtype = scen.q0.dtype
        inner0 = jax.vmap(init)(params, scen)
        acc0 = () if reducer is None else jax.vmap(lambda q0: reducer.init(arm.nj, dtype))(scen.q0)
        ks = jnp.arange(horizon)
        noise = jax.vmap(lambda k: jax.vmap(lambda key, q0: sens.draw(key, k, q0))(scen.key, scen.q0))(ks)
        # the reference and the disturbance depend on time alone: computed ahead like the
        # noise, so the kernel holds neither their parameters nor their sines
        signals = jax.vmap(lambda k: jax.vmap(lambda s: loop.time_signals(s, k * arm.dt))(scen))(ks)
        # (the step's unread signals stay out of the loop: scan drops them)
        (inner, acc), ys = scan(body, (params, scen), (inner0, acc0), (noise, signals), horizon, mode=mode,
                                block=block, num_warps=num_warps, hw_math=hw_math, share_calls=share_calls,
                                net_kernel=net_kernel)
        if reducer is not None:
            return jax.vmap(reducer.finalize)(acc), inner[-1]
        out = {f: jnp.swapaxes(ys[f], 0, 1) for f in record}
        out["diverged"] = inner[-1]
        return out

    return run


def as_trace(out: dict) -> loop.Trace:
    """make_batched's recorded dict as a loop.Trace (None where not recorded)."""
    return loop.Trace(**{f: out.get(f) for f in loop.ALL_FIELDS}, diverged=out["diverged"])


LOOPS = ("auto", "scan", "fused")


def unfit(actuator, mode: str) -> str | None:
    """Why the fused loop in `mode` should not be built for `actuator`, or None. The network's
    6.6 k multiply-adds a step as one XLA CPU loop body ("xla"): at 16 rollouts its compile took
    all 24 GiB of the 2-core host and was killed (2026-12-22; 3 rollouts fit, 1.2 GB)."""
    if actuator is not None and actuator.name == "mlp" and resolve_mode(mode) == "xla":
        return ("the actuation network's loop runs only as the GPU kernel: as XLA CPU code its compile "
                "runs out of memory")
    return None


def chosen(loop_setting: str, arm, actuator=None) -> bool:
    """Whether `[tune] loop` picks the fused loop: "fused" (ValueError where it does not
    apply), "scan" never, "auto" on a GPU where it applies (on the 2-core CPU the vmapped
    scan of the fused plant step is faster: BENCHMARKS.md)."""
    if loop_setting not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {loop_setting!r}")
    why = supported(arm, actuator)
    if loop_setting == "fused" and why:
        raise ValueError(f"loop 'fused' does not apply: {why}")
    if loop_setting == "fused" and unfit(actuator, "auto"):
        raise ValueError(f"loop 'fused' does not fit here: {unfit(actuator, 'auto')}; use loop = 'scan' or 'auto'")
    if loop_setting == "auto":
        return why is None and jax.default_backend() == "gpu"
    return loop_setting == "fused"


def cross(params, data):
    """(P, ...) sets x (S, ...) draws -> the P * S pairs, set-major, as paired batches."""
    P = jax.tree_util.tree_leaves(params)[0].shape[0]
    S = jax.tree_util.tree_leaves(data)[0].shape[0]
    pp = jax.tree_util.tree_map(lambda x: jnp.repeat(x, S, axis=0), params)
    dd = jax.tree_util.tree_map(lambda x: jnp.tile(x, (P,) + (1,) * (x.ndim - 1)), data)
    return pp, dd


def crossed(run):
    """`run` (paired batch) as `batched(params (P, ...), data (S, ...))` over every
    candidate x scenario (or trace) pair: results (P, S, ...), like vmap(vmap(rollout))."""
    def batched(params, scen):
        P = jax.tree_util.tree_leaves(params)[0].shape[0]
        S = jax.tree_util.tree_leaves(scen)[0].shape[0]
        out = run(*cross(params, scen))
        return jax.tree_util.tree_map(lambda x: x.reshape((P, S) + x.shape[1:]), out)

    return batched
