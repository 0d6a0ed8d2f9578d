"""Straight-line code from a traced function: the closed loop's one source, rewritten
per element for a batch.

`evaluate` runs a jaxpr (one rollout's step, traced at its own (nj,) shapes) on
values whose every array element is a separate vector over the batch (a (B,)
array) or a known constant. Slices, stacks, reshapes and broadcasts then cost
nothing (they only move elements in a numpy object array), joint-coupling code
(the mass matrix, the Cholesky solve) becomes scalar arithmetic, and constants
fold at trace time. What is left is elementwise work on (B,) vectors: a whole
control step fuses into one XLA loop body on the CPU, and it lowers inside one
Pallas (Triton) kernel on the GPU, which cannot slice or gather inside a value.

The primitives of the controllers, the sensor's delay line, the references, the
fused serial-chain plant step and the reducers are covered; anything else
(random bits, gathers with traced indices, MJX's tree scans) raises
NotImplementedError naming the primitive, and the caller falls back to the
vmapped `lax.scan`.
"""
from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

_lax = jax.lax

_ELEMENTWISE = {
    "abs", "acos", "acosh", "add", "and", "asin", "asinh", "atan", "atan2", "atanh", "cbrt", "ceil",
    "clamp", "convert_element_type", "cos", "cosh", "div", "eq", "exp", "exp2", "expm1", "floor", "ge",
    "gt", "integer_pow", "is_finite", "le", "log", "log1p", "logistic", "lt", "max", "min", "mul", "ne",
    "neg", "nextafter", "not", "or", "pow", "rem", "round", "rsqrt", "select_n", "shift_left",
    "shift_right_arithmetic", "shift_right_logical", "sign", "sin", "sinh", "sqrt", "square", "sub",
    "tan", "tanh", "xor", "copy", "copy_p", "erf", "erf_inv", "reduce_precision",
}
_REDUCE = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_and": "and",
           "reduce_or": "or", "reduce_prod": "mul"}
_CALLS = {"pjit", "jit", "closed_call", "core_call", "remat", "checkpoint", "custom_jvp_call",
          "custom_vjp_call", "custom_vjp_call_jaxpr"}


class _State(threading.local):
    """Multiply-add contraction (see `contracting`): fma(a, b, c) or None, and the
    products made so far, by id, to find `a * b` when it reaches an add; the primitives
    given their own lowering (`intrinsics`); whether calls pair (`sharing`). Per thread,
    so programs may be traced in threads at once (tune.api's compiles ahead)."""
    def __init__(self):
        self.fma = None
        self.products = {}
        self.roots = None  # id -> [sqrt(x), x, rsqrt(x) or None], while contracting with rsqrt
        self.intrinsics = {}
        self.sharing = False
        self.marking = False
        self.tables = None  # kernel ops' constants, per site, while `collecting`
        self.ops = {}  # kernel op name -> handler(site, ins), within `kernel_ops`


_ctx = _State()


@contextlib.contextmanager
def intrinsics(fns: dict):
    """Within this block, an elementwise primitive named in `fns` (e.g. "sin") on vectors
    becomes fns[name](*vectors, dtype) where that returns one (None: the primitive as it is),
    e.g. a target's hardware approximation in place of a library routine."""
    old = _ctx.intrinsics
    _ctx.intrinsics = dict(fns)
    try:
        yield
    finally:
        _ctx.intrinsics = old


def intrinsic(name: str, x, dtype):
    """The elementwise primitive `name` on array x as `intrinsics` gives it, else jnp's."""
    f = _ctx.intrinsics.get(name)
    y = f(x, dtype) if f is not None else None
    return getattr(jnp, name)(x) if y is None else y


SHARED = "shared__"  # name prefix of a call `evaluate` may run once for two call sites


def shareable(fn):
    """fn as a jitted call whose sites `evaluate` may pair inside `sharing`, where traced
    inside `marking` (a kernel's step); elsewhere fn itself, inlined (fn's inputs and
    outputs: arrays, or nested lists of scalars)."""
    def call(*args):
        return fn(*args)
    call.__name__ = call.__qualname__ = SHARED + fn.__name__
    jitted = jax.jit(call)

    def site(*args):
        return jitted(*args) if _ctx.marking else fn(*args)
    site.__name__ = fn.__name__
    return site


KOP = "kop__"  # name prefix of a kernel op's call: kop__<name>__<site>


def kernel_op(name: str, fn):
    """fn(weights, *args) as a kernel op: inside `collecting` (a kernel's step being traced)
    a jitted call named kop__<name>__<site> whose `weights` (concrete arrays) are recorded
    for the site, so a kernel can hold them in memory and run the op its own way
    (`kernel_ops`); elsewhere fn itself, inlined."""
    def op(weights, *args):
        tables = _ctx.tables
        if tables is None:
            return fn(weights, *args)
        site = len(tables)
        tables.append((name, [np.asarray(w) for w in weights]))
        n = len(args)

        def call(*a):
            return fn(list(a[n:]), *a[:n])
        call.__name__ = call.__qualname__ = f"{KOP}{name}__{site}"
        return jax.jit(call)(*args, *weights)
    return op


@contextlib.contextmanager
def collecting():
    """Within this block, `kernel_op` calls trace as named calls; yields the list of their
    (name, weights), one entry a site in trace order."""
    old = _ctx.tables
    _ctx.tables = []
    try:
        yield _ctx.tables
    finally:
        _ctx.tables = old


@contextlib.contextmanager
def kernel_ops(handlers: dict):
    """Within this block, `evaluate` runs a kernel op's call named in `handlers` as
    handlers[name](site, ins) -> outputs (object arrays); ins are the op's args (not its
    weights, which the handler holds). Other calls are evaluated as written."""
    old = _ctx.ops
    _ctx.ops = dict(handlers)
    try:
        yield
    finally:
        _ctx.ops = old


def _kernel_op_of(eqn):
    """(name, site) of a kernel op's call, or None."""
    if eqn.primitive.name not in ("pjit", "jit"):
        return None
    full = str(eqn.params.get("name", ""))
    if not full.startswith(KOP):
        return None
    name, site = full[len(KOP):].rsplit("__", 1)
    return name, int(site)


@contextlib.contextmanager
def marking(on: bool = True):
    """Within this block, `shareable` functions trace as calls that `sharing` can pair. Only
    for a kernel's step: elsewhere XLA sees the code as it was before these calls existed
    (the call boundary's own cost on the CPU was not measured apart: the 0.67x once blamed
    on it came from the rsqrt source, BENCHMARKS.md)."""
    old = _ctx.marking
    _ctx.marking = on
    try:
        yield
    finally:
        _ctx.marking = old


@contextlib.contextmanager
def sharing(on: bool | str = True):
    """Within this block, two calls of one `shareable` function at the same level of the
    step, where the later one's inputs are already computed when the first is reached, run
    as one: its code appears once. `on`: "loop" (or True), a loop of two iterations; "lanes",
    one evaluation on (..., 2) vectors, call a's values in [..., 0] and b's in [..., 1] (a
    GPU kernel puts the two on two threads); False, each call as written. For a GPU kernel
    whose step is too long for the instruction cache (the plant's and the nominal model's
    dynamics, BENCHMARKS.md); the values are those of the two calls."""
    if on not in (True, False, "loop", "lanes"):
        raise ValueError(f"sharing: True, False, 'loop' or 'lanes', got {on!r}")
    old = _ctx.sharing
    _ctx.sharing = on
    try:
        yield
    finally:
        _ctx.sharing = old


@contextlib.contextmanager
def contracting(fma, rsqrt: bool = False):
    """Within this block, an add or subtract of a vector product `a * b` made here
    becomes fma(a, b, c): one rounding and one instruction where the target has FMA
    (Triton keeps multiply and add apart, as `mul.rn` / `add.rn`). The product, if
    nothing else reads it, is dead code for the compiler. With `rsqrt`, divisions by a
    vector sqrt(x) made here become products with one rsqrt(x) (the Cholesky pivots: in the
    GPU kernel one special-function call for a root and its divisions; in XLA's CPU loop the
    same rewrite in the source cost 30 %, BENCHMARKS.md, so it lives here)."""
    old = _ctx.fma, _ctx.products, _ctx.roots
    _ctx.fma, _ctx.products, _ctx.roots = fma, {}, ({} if rsqrt else None)
    try:
        yield
    finally:
        _ctx.fma, _ctx.products, _ctx.roots = old


def _contract(name, elems, shape, dtype):
    if _ctx.fma is None or name not in ("add", "sub") or not jnp.issubdtype(dtype, jnp.floating):
        return None

    def product(x):
        hit = None if is_const(x) else _ctx.products.get(id(x))
        return hit[1:] if hit is not None and hit[0] is x else None

    def vec(x):
        return jnp.broadcast_to(jnp.asarray(x, dtype), shape) if is_const(x) or np.shape(x) != shape else x

    x, y = elems
    px, py = product(x), product(y)
    if px is not None:
        return _ctx.fma(*px, vec(y) if name == "add" else -vec(y))
    if py is not None:
        return _ctx.fma(py[0] if name == "add" else -py[0], py[1], vec(x))
    return None


def is_const(x) -> bool:
    """A value known at trace time (a numpy scalar), not a traced vector."""
    return isinstance(x, (np.generic, int, float, bool))


def constant(value, dtype):
    return np.asarray(value, dtype=dtype)[()]


def elements(x, dtype=None) -> np.ndarray:
    """An object array of `x`'s elements as numpy constants (x concrete)."""
    a = np.asarray(x, dtype=dtype)
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        out[idx] = a[idx]
    return out


def pack(vals, shape) -> np.ndarray:
    """An object array of `shape` holding `vals` (flat, row-major) as they are."""
    out = np.empty(len(vals), object)
    for i, v in enumerate(vals):
        out[i] = v
    return out.reshape(shape)


def split_batch(x) -> np.ndarray:
    """(B, *s) array -> object array of shape s holding the (B,) vectors x[:, idx]."""
    s = x.shape[1:]
    out = np.empty(s, object)
    flat = x.reshape(x.shape[0], -1)
    for i, idx in enumerate(np.ndindex(s)):
        out[idx] = flat[:, i]
    return out


def _bind_elementwise(prim, avals_in, aval_out, elems, params):
    """One element of an elementwise primitive; constants fold, vectors broadcast."""
    name = prim.name
    if name in ("copy", "copy_p"):
        return elems[0]
    if name == "select_n" and is_const(elems[0]):
        return elems[1 + int(elems[0])]
    if name == "select_n" and len(elems) > 3:  # as two-way selects (Triton lowers only those)
        pa, ca = avals_in[0], avals_in[1]
        ba = jax.core.ShapedArray((), np.bool_)
        out = elems[-1]
        for i in range(len(elems) - 3, -1, -1):
            hit = _bind_elementwise(_lax.eq_p, [pa, pa], ba, (elems[0], constant(i, pa.dtype)), {})
            out = _bind_elementwise(prim, [ba, ca, ca], aval_out, (hit, out, elems[1 + i]), {})
        return out
    if all(is_const(e) for e in elems):
        with jax.ensure_compile_time_eval():  # fold now, also inside a trace
            out = prim.bind(*(jnp.asarray(e, a.dtype) for e, a in zip(elems, avals_in)), **params)
            return constant(out, aval_out.dtype)
    # identities that hold for every value (no 0 * x: x may be inf or nan)
    if name == "add":
        a, b = elems
        if is_const(a) and a == 0:
            return b
        if is_const(b) and b == 0:
            return a
    elif name == "sub" and is_const(elems[1]) and elems[1] == 0:
        return elems[0]
    elif name == "mul":
        a, b = elems
        if is_const(a) and a == 1:
            return b
        if is_const(b) and b == 1:
            return a
    elif name == "div" and is_const(elems[1]) and elems[1] == 1:
        return elems[0]
    if name == "div" and _ctx.roots is not None and not is_const(elems[1]):
        hit = _ctx.roots.get(id(elems[1]))
        if hit is not None and hit[0] is elems[1]:  # a / sqrt(x) as a * rsqrt(x), rsqrt once
            if hit[2] is None:
                hit[2] = _bind_elementwise(_lax.rsqrt_p, [avals_in[1]], avals_in[1], (hit[1],), {})
            return _bind_elementwise(_lax.mul_p, avals_in, aval_out, (elems[0], hit[2]), {})
    shape = np.broadcast_shapes(*(np.shape(e) for e in elems))
    fused = _contract(name, elems, shape, aval_out.dtype)
    if fused is not None:
        return fused
    args = []
    for e, a in zip(elems, avals_in):
        if is_const(e) or np.shape(e) != shape:
            e = jnp.broadcast_to(jnp.asarray(e, a.dtype), shape)
        args.append(e)
    own = _ctx.intrinsics.get(name)
    out = None if own is None else own(*args, aval_out.dtype)
    if out is not None:
        return out
    out = prim.bind(*args, **params)
    if name == "mul" and _ctx.fma is not None:
        _ctx.products[id(out)] = (out, args[0], args[1])
    if name == "sqrt" and _ctx.roots is not None:
        _ctx.roots[id(out)] = [out, args[0], None]
    return out


def _map(fn, *arrs):
    out = np.empty(arrs[0].shape, object)
    for idx in np.ndindex(arrs[0].shape):
        out[idx] = fn(*(a[idx] for a in arrs))
    return out


def _literal(v) -> np.ndarray:
    return elements(v.val, v.aval.dtype)


def evaluate(jaxpr, consts, args) -> list:
    """Run `jaxpr` (a core.Jaxpr) with object-array inputs `args`; returns object arrays."""
    env = {}

    def read(v):
        return _literal(v) if isinstance(v, jcore.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c if isinstance(c, np.ndarray) and c.dtype == object else elements(c, v.aval.dtype)
    for v, a in zip(jaxpr.invars, args):
        if np.shape(a) != tuple(v.aval.shape):
            raise ValueError(f"scalarize: input of shape {np.shape(a)} for a {v.aval.shape} variable")
        env[v] = a
    eqns = jaxpr.eqns
    done = {}  # eqn index -> outputs computed with an earlier call (sharing)
    hoisted = set()  # eqns run early, for a later shareable call's inputs (sharing)
    producer = {v: i for i, e in enumerate(eqns) for v in e.outvars} if _ctx.sharing else {}

    def run(i, outs=None):
        e = eqns[i]
        outs = _eqn(e, [read(v) for v in e.invars]) if outs is None else outs
        for v, o in zip(e.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                env[v] = o

    for n, eqn in enumerate(eqns):
        if n in hoisted:
            continue
        if n in done:
            run(n, done.pop(n))
            continue
        pair = None
        if _ctx.sharing and _shared_name(eqn):
            for m in range(n + 1, len(eqns)):
                if m in done or m in hoisted or not _same_call(eqn, eqns[m]):
                    continue
                early = _inputs_cone(eqns, producer, n, m, env, done)
                if early is None:
                    continue
                for i in early:
                    run(i, done.pop(i, None))
                hoisted.update(early)
                pair = _paired_call(eqn, [read(v) for v in eqn.invars], [read(v) for v in eqns[m].invars])
                if pair is not None:
                    done[m] = pair[1]
                break
        run(n, None if pair is None else pair[0])
    return [read(v) for v in jaxpr.outvars]


def _inputs_cone(eqns, producer, n, m, env, done):
    """The eqns between n and m that eqn m's inputs wait for (in order), when none of them
    reads eqn n's outputs or is a shareable call not yet computed (`done` holds those paired
    already): running them first makes the two calls pairable. None otherwise."""
    first = set(eqns[n].outvars)
    need, todo = set(), [v for v in eqns[m].invars if not isinstance(v, jcore.Literal)]
    while todo:
        v = todo.pop()
        if v in env:
            continue
        if v in first:
            return None
        i = producer.get(v)
        if i is None or not n < i < m:
            return None
        if i in need:
            continue
        if _shared_name(eqns[i]) and i not in done:
            return None
        need.add(i)
        todo += [u for u in eqns[i].invars if not isinstance(u, jcore.Literal)]
    return sorted(need)


def has_pairs(jaxpr) -> bool:
    """Whether some level of `jaxpr` (a core.Jaxpr) calls one `shareable` function twice:
    what `sharing` could pair."""
    names = [str(e.params.get("name")) for e in jaxpr.eqns if _shared_name(e)]
    if len(names) != len(set(names)):
        return True
    return any(has_pairs(_sub_jaxpr(e)[0]) for e in jaxpr.eqns
               if e.primitive.name in _CALLS and not _shared_name(e))


def _shared_name(eqn) -> bool:
    return eqn.primitive.name in ("pjit", "jit") and str(eqn.params.get("name", "")).startswith(SHARED)


def _same_call(a, b) -> bool:
    if not (_shared_name(b) and a.params["name"] == b.params["name"]):
        return False
    ja, jb = a.params["jaxpr"], b.params["jaxpr"]
    return ja is jb or str(ja) == str(jb)


def _paired_call(eqn, ins_a, ins_b):
    """Outputs of eqn's call on ins_a and on ins_b, from one evaluation (`sharing`): on
    stacked inputs ("lanes"), or in a loop of two iterations whose inputs are selected by the
    iteration and outputs kept by it. None where every input is a constant: the calls fold."""
    jaxpr, consts = _sub_jaxpr(eqn)
    shapes = [np.shape(x) for x in ins_a]
    ea = [e for x in ins_a for e in np.asarray(x, object).reshape(-1)]
    eb = [e for x in ins_b for e in np.asarray(x, object).reshape(-1)]
    template = next((e for e in ea + eb if not is_const(e)), None)
    if template is None:
        return None
    in_dtypes = [v.aval.dtype for v in eqn.invars for _ in range(int(np.prod(v.aval.shape)))]
    fixed = {i: a for i, (a, b) in enumerate(zip(ea, eb)) if is_const(a) and is_const(b) and a == b}
    vec = lambda e, d: jnp.full(template.shape, e, d) if is_const(e) else e.astype(d)  # noqa: E731
    va = [vec(a, d) for i, (a, d) in enumerate(zip(ea, in_dtypes)) if i not in fixed]
    vb = [vec(b, d) for i, (b, d) in enumerate(zip(eb, in_dtypes)) if i not in fixed]
    out_kinds = [(tuple(v.aval.shape), v.aval.dtype) for v in eqn.outvars]
    out_dtypes = [d for sh, d in out_kinds for _ in range(int(np.prod(sh)))]

    def unflat(vals, shapes):
        res, k = [], 0
        for sh in shapes:
            m = int(np.prod(sh))
            res.append(pack(list(vals[k:k + m]), sh))
            k += m
        return res

    if _ctx.sharing == "lanes":
        # one evaluation on (..., 2) vectors: call a's values in [..., 0], b's in [..., 1]
        it = iter(jnp.stack([a, b], axis=-1) for a, b in zip(va, vb))
        args = unflat([fixed[k] if k in fixed else next(it) for k in range(len(ea))], shapes)
        outs = [e for o in evaluate(jaxpr, consts, args) for e in np.asarray(o, object).reshape(-1)]
        oa, ob = [], []
        for e, d in zip(outs, out_dtypes):
            if is_const(e):  # from the calls' common constants alone: the same for both
                oa.append(e)
                ob.append(e)
                continue
            e = jnp.broadcast_to(e.astype(d), template.shape + (2,))
            x, y = jnp.split(e, 2, axis=-1)
            oa.append(x.reshape(template.shape))
            ob.append(y.reshape(template.shape))
        out_shapes = [sh for sh, _ in out_kinds]
        return unflat(oa, out_shapes), unflat(ob, out_shapes)

    def body(i, carry):
        first = i == 0
        it = iter(jnp.where(first, a, b) for a, b in zip(va, vb))
        args = unflat([fixed[k] if k in fixed else next(it) for k in range(len(ea))], shapes)
        outs = [e for o in evaluate(jaxpr, consts, args) for e in np.asarray(o, object).reshape(-1)]
        ys = [vec(e, d) for e, d in zip(outs, out_dtypes)]
        return (tuple(jnp.where(first, y, c) for y, c in zip(ys, carry[0])),
                tuple(jnp.where(first, c, y) for y, c in zip(ys, carry[1])))

    zeros = tuple(jnp.zeros(template.shape, d) for d in out_dtypes)
    oa, ob = jax.lax.fori_loop(0, 2, body, (zeros, zeros))
    out_shapes = [sh for sh, _ in out_kinds]
    return unflat(oa, out_shapes), unflat(ob, out_shapes)


def _sub_jaxpr(eqn):
    p = eqn.params
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        if key in p:
            j = p[key]
            return (j.jaxpr, j.consts) if hasattr(j, "consts") else (j, ())
    raise NotImplementedError(f"scalarize: call primitive {eqn.primitive.name} without a jaxpr")


def _eqn(eqn, ins) -> list:
    prim, p = eqn.primitive, eqn.params
    name = prim.name
    avals_in = [v.aval for v in eqn.invars]
    if name in _ELEMENTWISE:
        aval_out = eqn.outvars[0].aval
        shape = tuple(aval_out.shape)
        ins = [np.broadcast_to(x, shape) for x in ins]
        return [_map(lambda *e: _bind_elementwise(prim, avals_in, aval_out, e, p), *ins)]
    if name in _CALLS:
        kop = _kernel_op_of(eqn) if _ctx.ops else None
        if kop is not None and kop[0] in _ctx.ops:
            return _ctx.ops[kop[0]](kop[1], ins)
        jaxpr, consts = _sub_jaxpr(eqn)
        if name == "custom_vjp_call":
            ins = ins[:len(jaxpr.invars)] if len(ins) > len(jaxpr.invars) else ins
        return evaluate(jaxpr, consts, ins)
    if name in _REDUCE:
        x, = ins
        axes = tuple(p["axes"])
        op = getattr(_lax, _REDUCE[name] + "_p")
        el_aval = jax.core.ShapedArray((), avals_in[0].dtype)
        moved = np.moveaxis(x, axes, tuple(range(-len(axes), 0)))
        keep = moved.shape[:moved.ndim - len(axes)]
        flat = moved.reshape(keep + (-1,))
        out = np.empty(keep, object)
        for idx in np.ndindex(keep):
            acc = flat[idx + (0,)]
            for e in flat[idx][1:]:
                acc = _bind_elementwise(op, [el_aval, el_aval], el_aval, (acc, e), {})
            out[idx] = acc
        return [out]
    if name == "broadcast_in_dim":
        x, = ins[:1]
        shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
        expanded = [1] * len(shape)
        for d, n in zip(dims, x.shape):
            expanded[d] = n
        return [np.broadcast_to(x.reshape(expanded), shape).copy()]
    if name == "reshape":
        return [ins[0].reshape(tuple(p["new_sizes"]))]
    if name == "squeeze":
        return [np.squeeze(ins[0], axis=tuple(p["dimensions"]))]
    if name == "expand_dims":
        return [np.expand_dims(ins[0], tuple(p["dimensions"]))]
    if name == "transpose":
        return [np.transpose(ins[0], tuple(p["permutation"]))]
    if name == "slice":
        strides = p["strides"] or (1,) * len(p["start_indices"])
        idx = tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"], strides))
        return [ins[0][idx].copy()]
    if name == "concatenate":
        return [np.concatenate(ins, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(ins, axis=p["axis"])]
    if name == "split":
        cuts = np.cumsum(p["sizes"])[:-1]
        return list(np.split(ins[0], cuts, axis=p["axis"]))
    if name == "iota":
        a = np.broadcast_to(
            np.arange(p["shape"][p["dimension"]]).reshape(
                [-1 if i == p["dimension"] else 1 for i in range(len(p["shape"]))]), p["shape"])
        return [elements(a, p["dtype"])]
    if name in ("dynamic_slice", "dynamic_update_slice"):
        starts = ins[1:] if name == "dynamic_slice" else ins[2:]
        if not all(s.ndim == 0 and is_const(s[()]) for s in starts):
            raise NotImplementedError(f"scalarize: {name} with a traced index")
        x = ins[0]
        st = [min(max(int(s[()]), 0), n - (p["slice_sizes"][i] if name == "dynamic_slice" else ins[1].shape[i]))
              for i, (s, n) in enumerate(zip(starts, x.shape))]
        if name == "dynamic_slice":
            return [x[tuple(slice(a, a + n) for a, n in zip(st, p["slice_sizes"]))].copy()]
        out = x.copy()
        out[tuple(slice(a, a + n) for a, n in zip(st, ins[1].shape))] = ins[1]
        return [out]
    if name == "dot_general":  # sums of products, in the contraction's order
        (lc, rc), (lb, rb) = p["dimension_numbers"]
        a, b = ins
        out_aval = eqn.outvars[0].aval
        el = jax.core.ShapedArray((), out_aval.dtype)
        mul = lambda x, y: _bind_elementwise(_lax.mul_p, [el, el], el, (x, y), {})
        add = lambda x, y: _bind_elementwise(_lax.add_p, [el, el], el, (x, y), {})
        a_free = [i for i in range(a.ndim) if i not in lc and i not in lb]
        b_free = [i for i in range(b.ndim) if i not in rc and i not in rb]
        # (batch..., free..., contracted) for each side
        am = np.transpose(a, list(lb) + a_free + list(lc)).reshape(
            [a.shape[i] for i in lb] + [a.shape[i] for i in a_free] + [-1])
        bm = np.transpose(b, list(rb) + b_free + list(rc)).reshape(
            [b.shape[i] for i in rb] + [b.shape[i] for i in b_free] + [-1])
        nb = len(lb)
        fbatch, fa, fb = am.shape[:nb], am.shape[nb:-1], bm.shape[nb:-1]
        out = np.empty(tuple(out_aval.shape), object)
        for ibt in np.ndindex(fbatch):
            for ia in np.ndindex(fa):
                for ib in np.ndindex(fb):
                    acc = None
                    for x, y in zip(am[ibt + ia], bm[ibt + ib]):
                        t = mul(x, y)
                        acc = t if acc is None else add(acc, t)
                    out[ibt + ia + ib] = acc
        return [out]
    if name in ("argmax", "argmin"):  # jnp.select's first true condition, among others
        x, = ins
        axis, = p["axes"]
        xa = jax.core.ShapedArray((), avals_in[0].dtype)
        ia = jax.core.ShapedArray((), p["index_dtype"])
        ba = jax.core.ShapedArray((), np.bool_)
        cmp = _lax.gt_p if name == "argmax" else _lax.lt_p
        moved = np.moveaxis(x, axis, -1)
        out = np.empty(moved.shape[:-1], object)
        for idx in np.ndindex(out.shape):
            row = moved[idx]
            best, arg = row[0], constant(0, p["index_dtype"])
            for i, e in enumerate(row[1:], 1):
                better = _bind_elementwise(cmp, [xa, xa], ba, (e, best), {})
                best = _bind_elementwise(_lax.select_n_p, [ba, xa, xa], xa, (better, best, e), {})
                arg = _bind_elementwise(_lax.select_n_p, [ba, ia, ia], ia,
                                        (better, arg, constant(i, p["index_dtype"])), {})
            out[idx] = arg
        return [out]
    if name == "scan":
        return _scan(eqn, ins)
    if name == "cond":
        idx = ins[0]
        if not is_const(idx[()]):
            raise NotImplementedError("scalarize: cond on a traced predicate")
        br = p["branches"][int(idx[()])]
        return evaluate(br.jaxpr, br.consts, ins[1:])
    raise NotImplementedError(f"scalarize: primitive '{name}' is not supported")


def _scan(eqn, ins) -> list:
    """lax.scan unrolled (short scans only: the plant's substeps)."""
    p = eqn.params
    n = int(p["length"])
    if n > 16:
        raise NotImplementedError(f"scalarize: scan of length {n} (only short scans unroll)")
    nc, ncarry = p["num_consts"], p["num_carry"]
    consts, carry, xs = ins[:nc], ins[nc:nc + ncarry], ins[nc + ncarry:]
    body = p["jaxpr"]
    ys_all = []
    for i in range(n):
        k = n - 1 - i if p["reverse"] else i
        out = evaluate(body.jaxpr, body.consts, list(consts) + list(carry) + [x[k] for x in xs])
        carry, ys = out[:ncarry], out[ncarry:]
        ys_all.append(ys)
    if p["reverse"]:
        ys_all = ys_all[::-1]
    stacked = [np.stack([y[j] for y in ys_all]) for j in range(len(eqn.outvars) - ncarry)]
    return list(carry) + stacked


def vectors(x: np.ndarray, batch_shape, dtype) -> list:
    """Flat list of x's elements as arrays of `batch_shape` (constants broadcast)."""
    out = []
    for e in x.reshape(-1):
        if is_const(e) or np.shape(e) != tuple(batch_shape):
            e = jnp.broadcast_to(jnp.asarray(e, dtype), batch_shape)
        out.append(e.astype(dtype) if e.dtype != dtype else e)
    return out

