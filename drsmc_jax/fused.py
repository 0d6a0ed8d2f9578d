"""The fused closed loop: a batch of rollouts reduced to their objective in one loop
whose body is straight-line code over (batch,) vectors.

The step is `loop.py`'s own (sensor, controller, actuator, fused serial-chain plant,
divergence guard) with the reducer's update, traced once at one rollout's shapes and
rewritten per element by `scalarize.py`: one source for the control math. Then
  - "xla": a `lax.scan` whose body is that code (the CPU path: a few loop fusions
    per step instead of a vmapped scan's many small kernels);
  - "pallas": one Pallas (Triton) kernel per batch, each program running a block of
    rollouts through all `horizon` steps with its state in registers (the GPU path:
    one launch instead of tens of kernels per control step);
  - "interpret": that kernel in Pallas's interpreter (CPU tests of the kernel);
  - "auto": "pallas" on a GPU, else "xla".
The sensor noise is drawn ahead with the sensor's own `draw` (the same numbers as the
scan), since the kernel cannot run the PRNG; init (the ESO's gains) and the reducer's
finalize run outside the loop as plain vmapped JAX.

`supported` says why a setup cannot take this path (the MJX plant step, a network
actuator); callers then use `loop.make_rollout` under `vmap`.
"""
from __future__ import annotations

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


def make_batched(arm, controller, horizon: int, *, sensor, reducer: loop.Reducer, actuator=None,
                 q_bound: float = 2 * np.pi, dq_bound: float = 50.0, mode: str = "auto", block: int | None = None,
                 num_warps: int | None = None):
    """`run(params, scenario) -> (reducer.finalize(acc), diverged)` for a batch: every leaf
    of params and scenario has the batch on axis 0 (rollout i runs params[i] on
    scenario[i]); equals `jax.vmap(loop.make_rollout(..., reducer=reducer))`.

    The kernel runs one rollout per GPU thread, `block` per program (default: 32, one
    warp, below 16384 rollouts, so a small batch still spreads over the multiprocessors;
    else 128 on 4 warps)."""
    why = supported(arm, actuator)
    if why:
        raise ValueError(f"fused loop: {why}")
    mode = resolve_mode(mode)
    init, step, sens = loop._make_step(arm, controller, sensor, actuator, q_bound, dq_bound, None)
    if sens.draw is None or sens.read_with is None:
        raise ValueError(f"fused loop: sensor '{sens.name}' cannot draw its noise ahead")

    def body(params, scen, inner, acc, noise, k):
        inner, rec = step(params, scen, inner, k, noise)
        return inner, reducer.update(acc, rec, k)

    def run(params, scen):
        B = scen.q0.shape[0]
        dtype = scen.q0.dtype
        inner0 = jax.vmap(init)(params, scen)
        acc0 = jax.vmap(lambda q0: reducer.init(arm.nj, dtype))(scen.q0)
        ks = jnp.arange(horizon)
        noise = jax.vmap(lambda key, q0: jax.vmap(lambda k: sens.draw(key, k, q0))(ks))(scen.key, scen.q0)
        fixed, carry = (params, scen), (inner0, acc0)
        k_dtype = jnp.int32 if mode in ("pallas", "interpret") else ks.dtype
        one = lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
        closed = jax.make_jaxpr(body)(*jax.tree_util.tree_map(one, (params, scen, inner0, acc0)),
                                      jax.ShapeDtypeStruct((arm.nj,), dtype), jax.ShapeDtypeStruct((), k_dtype))
        fixed_leaves = jax.tree_util.tree_leaves(fixed)
        carry_leaves, carry_tree = jax.tree_util.tree_flatten(carry)
        shapes = [x.shape[1:] for x in carry_leaves]
        dtypes = [x.dtype for x in carry_leaves]
        sizes = [int(np.prod(s)) for s in shapes]
        noise_t = jnp.moveaxis(noise, 0, -1)  # (T, nj, B)

        def rebuild(vecs):
            objs, i = [], 0
            for s, n in zip(shapes, sizes):
                objs.append(scalarize.pack(vecs[i:i + n], s))
                i += n
            return objs

        def one_step(fixed_objs, vecs, noise_k, k, batch_shape):
            nz, kk = scalarize.pack(list(noise_k), (arm.nj,)), scalarize.pack([k], ())
            outs = scalarize.evaluate(closed.jaxpr, closed.consts, fixed_objs + rebuild(vecs) + [nz, kk])
            new = []
            for o, d in zip(outs, dtypes):
                new += scalarize.vectors(o, batch_shape, d)
            return tuple(new)

        if mode == "xla":
            fixed_objs = [scalarize.split_batch(x) for x in fixed_leaves]
            vecs0 = tuple(v for x in carry_leaves for v in scalarize.split_batch(x).reshape(-1))

            def scan_body(vecs, xs):
                noise_k, k = xs
                return one_step(fixed_objs, vecs, [noise_k[j] for j in range(arm.nj)], k, (B,)), None

            vecs, _ = jax.lax.scan(scan_body, vecs0, (noise_t, ks))
        else:
            blk = block or (32 if B < 16384 else 128)
            vecs = _pallas_loop(fixed_leaves, carry_leaves, noise_t, horizon, arm.nj, one_step,
                                blk, num_warps or max(1, blk // 32), interpret=(mode == "interpret"))
        leaves, i = [], 0
        for s, n, d in zip(shapes, sizes, dtypes):
            leaves.append((jnp.stack(vecs[i:i + n], -1) if n else jnp.zeros((B, 0), d)).reshape((B,) + s))
            i += n
        inner, acc = jax.tree_util.tree_unflatten(carry_tree, leaves)
        return jax.vmap(reducer.finalize)(acc), inner[-1]

    return run


def _pallas_loop(fixed_leaves, carry_leaves, noise_t, horizon, nj, one_step, block, num_warps, interpret):
    """The whole loop as one pallas_call: program i runs rollouts [i*block, (i+1)*block).
    Inputs are packed per dtype into flat (n * Bp,) arrays, read as (block,) slices."""
    from jax.experimental import pallas as pl

    B = carry_leaves[0].shape[0]
    Bp = -(-B // block) * block

    def cols(x):  # (B, *s) -> list of (Bp,) columns
        x = x.reshape(B, -1)
        if x.dtype == jnp.bool_:
            x = x.astype(jnp.int32)
        x = jnp.pad(x, ((0, Bp - B), (0, 0)), mode="edge")
        return [x[:, i] for i in range(x.shape[1])]

    def kinds(leaves):
        return [(x.dtype, int(np.prod(x.shape[1:]))) for x in leaves]

    fixed_kinds, carry_kinds = kinds(fixed_leaves), kinds(carry_leaves)
    groups: dict = {}  # storage dtype -> columns
    slots_fixed, slots_carry = [], []
    for leaves, slots in ((fixed_leaves, slots_fixed), (carry_leaves, slots_carry)):
        for x in leaves:
            cs = cols(x)
            g = groups.setdefault(cs[0].dtype if cs else jnp.dtype(jnp.int32), [])
            for c in cs:
                slots.append((c.dtype, len(g)))
                g.append(c)
    gkeys = list(groups)
    packed = [jnp.concatenate(groups[g]) for g in gkeys]
    out_groups: dict = {}
    out_slots = []
    for dtype, n in carry_kinds:
        st = jnp.dtype(jnp.int32) if dtype == jnp.bool_ else jnp.dtype(dtype)
        for _ in range(n):
            out_slots.append((st, out_groups.get(st, 0)))
            out_groups[st] = out_groups.get(st, 0) + 1
    okeys = list(out_groups)
    noise_flat = jnp.pad(noise_t, ((0, 0), (0, 0), (0, Bp - B)), mode="edge").reshape(-1)

    def unpack(ref_of, slots, kinds_, b0):
        vals, i = [], 0
        for dtype, n in kinds_:
            for _ in range(n):
                st, pos = slots[i]
                v = ref_of[st][pl.ds(pos * Bp + b0, block)]
                vals.append(v != 0 if dtype == jnp.bool_ else v)
                i += 1
        return vals

    def kernel(*refs):
        in_refs = dict(zip(gkeys, refs[:len(gkeys)]))
        nref = refs[len(gkeys)]
        out_refs = dict(zip(okeys, refs[len(gkeys) + 1:]))
        b0 = pl.program_id(0) * block
        fixed_vals = unpack(in_refs, slots_fixed, fixed_kinds, b0)
        fixed_objs, i = [], 0
        for x, (_, n) in zip(fixed_leaves, fixed_kinds):
            fixed_objs.append(scalarize.pack(fixed_vals[i:i + n], x.shape[1:]))
            i += n
        carry0 = tuple(unpack(in_refs, slots_carry, carry_kinds, b0))

        def body(k, vecs):
            noise_k = [nref[pl.ds((k * nj + j) * Bp + b0, block)] for j in range(nj)]
            return one_step(fixed_objs, vecs, noise_k, k.astype(jnp.int32), (block,))

        vecs = jax.lax.fori_loop(0, horizon, body, carry0)
        for v, (st, pos) in zip(vecs, out_slots):
            out_refs[st][pl.ds(pos * Bp + b0, block)] = v.astype(st)

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    outs = pl.pallas_call(
        kernel, grid=(Bp // block,),
        out_shape=[jax.ShapeDtypeStruct((out_groups[g] * Bp,), g) for g in okeys],
        interpret=interpret, **kw)(*packed, noise_flat)
    out = dict(zip(okeys, outs))
    vecs, i = [], 0
    for dtype, n in carry_kinds:
        for _ in range(n):
            st, pos = out_slots[i]
            v = out[st][pos * Bp:pos * Bp + B]
            vecs.append(v != 0 if dtype == jnp.bool_ else v)
            i += 1
    return vecs


LOOPS = ("auto", "scan", "fused")


def chosen(loop_setting: str, arm, actuator=None) -> bool:
    """Whether `[tune] loop` picks the fused loop: "fused" (ValueError where it does not
    apply), "scan" never, "auto" on a GPU where it applies (on the 2-core CPU the vmapped
    scan of the fused plant step is faster: BENCHMARKS.md)."""
    if loop_setting not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {loop_setting!r}")
    why = supported(arm, actuator)
    if loop_setting == "fused" and why:
        raise ValueError(f"loop 'fused' does not apply: {why}")
    if loop_setting == "auto":
        return why is None and jax.default_backend() == "gpu"
    return loop_setting == "fused"


def crossed(run):
    """`run` (paired batch) as `batched(params (P, ...), scenario (S, ...))` over every
    candidate x scenario pair: results (P, S, ...), like vmap(vmap(rollout))."""
    def batched(params, scen):
        P = jax.tree_util.tree_leaves(params)[0].shape[0]
        S = scen.q0.shape[0]
        pp = jax.tree_util.tree_map(lambda x: jnp.repeat(x, S, axis=0), params)
        ss = jax.tree_util.tree_map(lambda x: jnp.tile(x, (P,) + (1,) * (x.ndim - 1)), scen)
        out = run(pp, ss)
        return jax.tree_util.tree_map(lambda x: x.reshape((P, S) + x.shape[1:]), out)

    return batched
