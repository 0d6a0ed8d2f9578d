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
         num_warps: int | None = None):
    """`lax.scan` over a batch with `body`'s code rewritten per element (module doc).

    body(fixed, carry, x, k) -> (carry, y) is written for ONE rollout; here `fixed` and
    `carry` have the batch on axis 0 and `xs` (or None) is (length, batch, ...). Returns
    (carry, ys) with ys (length, batch, ...) (None where body's y is None). `fixed` is
    read once (gains, scenario), `carry` is what the loop updates, `x` the step's input.
    The kernel runs one rollout per GPU thread, `block` per program (default: 32, one
    warp, below 16384 rollouts, so a small batch still spreads over the multiprocessors;
    else 128 on 4 warps)."""
    mode = resolve_mode(mode)
    kernel = mode in ("pallas", "interpret")
    B = jax.tree_util.tree_leaves(carry)[0].shape[0]
    k_dtype = jnp.int32 if kernel else jnp.arange(1).dtype
    one = lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
    x1 = None if xs is None else jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[2:], x.dtype), xs)
    closed, shapes_out = jax.make_jaxpr(body, return_shape=True)(
        jax.tree_util.tree_map(one, fixed), jax.tree_util.tree_map(one, carry), x1,
        jax.ShapeDtypeStruct((), k_dtype))
    fixed_leaves = jax.tree_util.tree_leaves(fixed)
    carry_leaves, carry_tree = jax.tree_util.tree_flatten(carry)
    x_leaves = [] if xs is None else jax.tree_util.tree_leaves(xs)
    y_shapes, y_tree = jax.tree_util.tree_flatten(shapes_out[1])
    c_kinds = [(x.shape[1:], x.dtype) for x in carry_leaves]
    y_kinds = [(y.shape, y.dtype) for y in y_shapes]
    x_kinds = [(x.shape[2:], x.dtype) for x in x_leaves]
    n_c = sum(int(np.prod(s)) for s, _ in c_kinds)

    def one_step(fixed_objs, c_vecs, x_vecs, k, batch_shape):
        kk = scalarize.pack([k], ())
        outs = scalarize.evaluate(closed.jaxpr, closed.consts,
                                  fixed_objs + _objs(c_vecs, c_kinds) + _objs(x_vecs, x_kinds) + [kk])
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
        blk = block or (32 if B < 16384 else 128)
        c_vecs, ys = _pallas_scan(fixed_leaves, carry_leaves, x_leaves, c_kinds, x_kinds, y_kinds, length,
                                  one_step, blk, num_warps or max(1, blk // 32), mode == "interpret")
    carry = jax.tree_util.tree_unflatten(carry_tree, _leaves(c_vecs, c_kinds, B))
    return carry, (jax.tree_util.tree_unflatten(y_tree, ys) if y_kinds else shapes_out[1])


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


def _storage(dtype):
    return jnp.dtype(jnp.int32) if jnp.dtype(dtype) == jnp.bool_ else jnp.dtype(dtype)


def _pallas_scan(fixed_leaves, carry_leaves, x_leaves, c_kinds, x_kinds, y_kinds, length, one_step, block,
                 num_warps, interpret):
    """The whole scan as one pallas_call: program i runs rollouts [i*block, (i+1)*block).
    Every input is packed per storage dtype into a flat array of (n * Bp,) columns (xs:
    (length, n, Bp)) and read as (block,) slices; the carry and the ys come back the same way."""
    from jax.experimental import pallas as pl

    B = carry_leaves[0].shape[0]
    Bp = -(-B // block) * block

    def columns(x, lead):  # (*lead, B, *s) -> (*lead, n, Bp) in its storage dtype
        x = x.reshape(x.shape[:lead + 1] + (-1,)).astype(_storage(x.dtype))
        x = jnp.moveaxis(x, lead, -1)
        return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, Bp - B)], mode="edge")

    def pack(leaves, lead):  # -> ({dtype: flat array}, [(dtype, row)] per element)
        groups, slots = {}, []
        for x in leaves:
            c = columns(x, lead)
            g = groups.setdefault(c.dtype, [])
            base = sum(a.shape[-2] for a in g)
            slots += [(c.dtype, base + i) for i in range(c.shape[-2])]
            g.append(c)
        flat = {d: jnp.concatenate(g, axis=-2).reshape(-1) for d, g in groups.items()}
        rows = {d: sum(a.shape[-2] for a in g) for d, g in groups.items()}
        return flat, slots, rows

    def out_slots(kinds):
        rows, slots = {}, []
        for s, d in kinds:
            st = _storage(d)
            for _ in range(int(np.prod(s))):
                slots.append((st, rows.get(st, 0)))
                rows[st] = rows.get(st, 0) + 1
        return slots, rows

    in_flat, in_slots, _ = pack(fixed_leaves + carry_leaves, 0)
    x_flat, x_slots, x_rows = pack(x_leaves, 1) if x_leaves else ({}, [], {})
    c_slots, c_rows = out_slots(c_kinds)
    y_slots, y_rows = out_slots(y_kinds)
    in_keys, x_keys, c_keys, y_keys = list(in_flat), list(x_flat), list(c_rows), list(y_rows)
    dtypes_in = [x.dtype for x in fixed_leaves for _ in range(int(np.prod(x.shape[1:])))] + \
        [d for s, d in c_kinds for _ in range(int(np.prod(s)))]
    dtypes_x = [d for s, d in x_kinds for _ in range(int(np.prod(s)))]
    n_fixed = sum(int(np.prod(x.shape[1:])) for x in fixed_leaves)
    fixed_kinds = [(x.shape[1:], x.dtype) for x in fixed_leaves]

    def load(ref, row, b0, dtype, rows=None, k=None):
        off = row * Bp if k is None else (k * rows + row) * Bp
        v = ref[pl.ds(off + b0, block)]
        return v != 0 if jnp.dtype(dtype) == jnp.bool_ else v

    def kernel(*refs):
        it = iter(refs)
        r_in = {d: next(it) for d in in_keys}
        r_x = {d: next(it) for d in x_keys}
        r_c = {d: next(it) for d in c_keys}
        r_y = {d: next(it) for d in y_keys}
        b0 = pl.program_id(0) * block
        vals = [load(r_in[st], row, b0, d) for (st, row), d in zip(in_slots, dtypes_in)]
        fixed_objs = _objs(vals[:n_fixed], fixed_kinds)

        def body(k, c_vecs):
            k = k.astype(jnp.int32)
            x_vecs = [load(r_x[st], row, b0, d, x_rows[st], k) for (st, row), d in zip(x_slots, dtypes_x)]
            c_vecs, y_vecs = one_step(fixed_objs, c_vecs, x_vecs, k, (block,))
            for v, (st, row) in zip(y_vecs, y_slots):
                r_y[st][pl.ds((k * y_rows[st] + row) * Bp + b0, block)] = v.astype(st)
            return c_vecs

        c_vecs = jax.lax.fori_loop(0, length, body, tuple(vals[n_fixed:]))
        for v, (st, row) in zip(c_vecs, c_slots):
            r_c[st][pl.ds(row * Bp + b0, block)] = v.astype(st)

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    out_shape = [jax.ShapeDtypeStruct((c_rows[d] * Bp,), d) for d in c_keys] + \
        [jax.ShapeDtypeStruct((length * y_rows[d] * Bp,), d) for d in y_keys]
    outs = pl.pallas_call(kernel, grid=(Bp // block,), out_shape=out_shape, interpret=interpret, **kw)(
        *[in_flat[d] for d in in_keys], *[x_flat[d] for d in x_keys])
    c_out = dict(zip(c_keys, outs[:len(c_keys)]))
    y_out = {d: o.reshape(length, y_rows[d], Bp) for d, o in zip(y_keys, outs[len(c_keys):])}

    def unstore(v, dtype):
        return v != 0 if jnp.dtype(dtype) == jnp.bool_ else v

    c_vecs = [unstore(c_out[st][row * Bp:row * Bp + B], d)
              for (st, row), d in zip(c_slots, [d for s, d in c_kinds for _ in range(int(np.prod(s)))])]
    ys, i = [], 0
    for s, d in y_kinds:
        n = int(np.prod(s))
        cols = [unstore(y_out[st][:, row, :B], d) for st, row in y_slots[i:i + n]]
        ys.append((jnp.stack(cols, -1) if n else jnp.zeros((length, B, 0), d)).reshape((length, B) + tuple(s)))
        i += n
    return c_vecs, ys


def make_batched(arm, controller, horizon: int, *, sensor, reducer: loop.Reducer | None = None,
                 record=(), actuator=None, q_bound: float = 2 * np.pi, dq_bound: float = 50.0,
                 mode: str = "auto", block: int | None = None, num_warps: int | None = None):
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

    def body(fixed, carry, noise, k):
        params, scen = fixed
        inner, acc = carry
        inner, rec = step(params, scen, inner, k, noise)
        if reducer is not None:
            return (inner, reducer.update(acc, rec, k)), None
        return (inner, acc), {f: rec[f] for f in record}

    def run(params, scen):
        dtype = scen.q0.dtype
        inner0 = jax.vmap(init)(params, scen)
        acc0 = () if reducer is None else jax.vmap(lambda q0: reducer.init(arm.nj, dtype))(scen.q0)
        ks = jnp.arange(horizon)
        noise = jax.vmap(lambda k: jax.vmap(lambda key, q0: sens.draw(key, k, q0))(scen.key, scen.q0))(ks)
        (inner, acc), ys = scan(body, (params, scen), (inner0, acc0), noise, horizon, mode=mode, block=block,
                                num_warps=num_warps)
        if reducer is not None:
            return jax.vmap(reducer.finalize)(acc), inner[-1]
        out = {f: jnp.swapaxes(ys[f], 0, 1) for f in record}
        out["diverged"] = inner[-1]
        return out

    return run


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
    """`run` (paired batch) as `batched(params (P, ...), data (S, ...))` over every
    candidate x scenario (or trace) pair: results (P, S, ...), like vmap(vmap(rollout))."""
    def batched(params, scen):
        P = jax.tree_util.tree_leaves(params)[0].shape[0]
        S = jax.tree_util.tree_leaves(scen)[0].shape[0]
        pp = jax.tree_util.tree_map(lambda x: jnp.repeat(x, S, axis=0), params)
        ss = jax.tree_util.tree_map(lambda x: jnp.tile(x, (P,) + (1,) * (x.ndim - 1)), scen)
        out = run(pp, ss)
        return jax.tree_util.tree_map(lambda x: x.reshape((P, S) + x.shape[1:]), out)

    return batched
