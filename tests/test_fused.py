"""The fused loop (drsmc_jax/fused.py) against the vmapped MJX scan it replaces:
float64, every controller, 2 s of the Eq. 29 disturbance case and of training
scenarios, as an XLA loop (the CPU path) and as the Pallas kernel run in Pallas's
interpreter; the kernel's Triton lowering without a GPU; the GA's choices; the
refusals. The scalarizer itself is checked against jax on the primitives it rewrites."""
import collections
import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, fused, loop, objectives, scalarize, td, tune
from drsmc_jax.loop import Reducer
from drsmc_jax.plant import resolve_backend

CONTROLLERS = ("pid", "ladrc", "smc", "drsmc")
T = 2000


def state_reducer(law: Reducer) -> Reducer:
    """J_e plus the true state at the last step and the running sum of |q| (a trajectory check)."""
    def init(nj, dtype):
        z = jnp.zeros(nj, dtype)
        return (law.init(nj, dtype), z, z, z)

    def update(acc, rec, k):
        return (law.update(acc[0], rec, k), rec["q"], rec["dq"], acc[3] + jnp.abs(rec["q"]))

    def finalize(acc):
        return (law.finalize(acc[0])[0],) + acc[1:]

    return Reducer(init, update, finalize)


@pytest.fixture(scope="module")
def setup(cfg, arm):
    arms = {b: resolve_backend(arm, b) for b in ("mjx", "fused")}
    st = tune.settings_from_config(cfg)
    table2, _ = cfglib.scenario_from_config(cfg, "disturbance", arm)
    train = tune.sample_scenarios(jax.random.PRNGKey(3), 2, arm, cfglib.q0_from_config(cfg, arm), st.train, T * arm.dt)
    sc = loop.stack_scenarios([table2] + [jax.tree_util.tree_map(lambda x: x[i], train) for i in range(2)])
    red = state_reducer(objectives.law_reducer(arm.dt, T, st.law_w, u_scale=np.asarray(arm.rated_torque)))
    return arms, sc, red, cfglib.sensor_from_config(cfg)


_MJX: dict = {}


def _batched_gains(cfg, ctrl, arm, n):
    p = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), p)


def _mjx_reference(cfg, setup, name):
    if name not in _MJX:
        arms, sc, red, sensor = setup
        a = arms["mjx"]
        c = controllers.make(name, a)
        run = jax.jit(jax.vmap(loop.make_rollout(a, c, T, sensor=sensor, reducer=red)))
        _MJX[name] = run(_batched_gains(cfg, c, a, sc.q0.shape[0]), sc)
    return _MJX[name]


def _fused(cfg, setup, name, mode):
    arms, sc, red, sensor = setup
    a = arms["fused"]
    c = controllers.make(name, a)
    run = jax.jit(fused.make_batched(a, c, T, sensor=sensor, reducer=red, mode=mode))
    return run(_batched_gains(cfg, c, a, sc.q0.shape[0]), sc)


def _assert_same(name, got, ref):
    (J, q, dq, qsum), div = got
    (J0, q0, dq0, qsum0), div0 = ref
    err = np.max(np.abs(np.asarray(q) - np.asarray(q0)))
    assert err < 1e-8, f"{name}: fused loop and MJX scan end {err:.3g} rad apart after 2 s"
    np.testing.assert_allclose(np.asarray(dq), np.asarray(dq0), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(qsum), np.asarray(qsum0), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(J), np.asarray(J0), rtol=1e-8)
    np.testing.assert_array_equal(np.asarray(div), np.asarray(div0))
    assert not np.any(np.asarray(div0))
    assert np.all(np.asarray(J0) > 0)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_fused_loop_equals_mjx_scan_over_2s(cfg, setup, name):
    _assert_same(name, _fused(cfg, setup, name, "xla"), _mjx_reference(cfg, setup, name))


def test_pallas_kernel_in_the_interpreter_equals_mjx_scan(cfg, setup):
    """The GPU path's own code (packing, the in-kernel loop, the noise reads), interpreted."""
    _assert_same("drsmc", _fused(cfg, setup, "drsmc", "interpret"), _mjx_reference(cfg, setup, "drsmc"))


@pytest.mark.parametrize("name", ("pid", "drsmc"))
def test_kernel_lowers_to_triton_without_a_gpu(cfg, setup, name):
    """Every primitive of the step has a Triton lowering (CI has no GPU to compile on)."""
    arms, sc, red, sensor = setup
    a = arms["fused"]
    c = controllers.make(name, a)
    run = jax.jit(fused.make_batched(a, c, 50, sensor=sensor, reducer=red, mode="pallas"))
    low = run.trace(_batched_gains(cfg, c, a, sc.q0.shape[0]), sc).lower(lowering_platforms=("cuda",))
    assert low.as_text().count("xla.gpu.triton") == 1  # one kernel for the whole loop


def test_kernel_moves_every_dtype_in_one_carrier(cfg, setup, monkeypatch):
    """Bools and ints travel in the floats' chunks (bit for bit in float32), so the DRSMC
    kernel moves its data in 2 input loads, 1 load a step and 1 store, all float32: each access
    costs Triton's coalescing pass a slice of the whole kernel (session 23: the offline sm_90
    build of this kernel went from 21.5 to 9.6 s to PTX, 11 accesses to 5)."""
    from jax._src.pallas.triton import lowering as tlow
    seen = []
    lower = tlow.lower_jaxpr_to_triton_module

    def spy(*a, **k):
        out = lower(*a, **k)
        seen.append(out.module.operation.get_asm())
        return out
    monkeypatch.setattr(tlow, "lower_jaxpr_to_triton_module", spy)
    arms, sc, red, sensor = setup
    a = arms["fused"]
    c = controllers.make("drsmc", a)
    sc32, p32 = (jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, t)
                 for t in (sc, _batched_gains(cfg, c, a, sc.q0.shape[0])))
    jax.jit(fused.make_batched(a, c, 5, sensor=sensor, reducer=red, mode="pallas")).trace(
        p32, sc32).lower(lowering_platforms=("cuda",))
    (asm,) = seen
    import re
    ptrs = re.findall(r"tt\.(?:load|store) [^:]*: tensor<\d+x\d+x!tt\.ptr<(\w+)>>", asm)
    assert set(ptrs) == {"f32"}, ptrs
    assert asm.count("tt.store") == 1 and asm.count("tt.load") <= 4, (asm.count("tt.load"), asm.count("tt.store"))


@pytest.mark.parametrize("dtype", (jnp.float32, jnp.float64))
def test_kernel_carries_ints_and_bools_exactly(dtype):
    """Ints travel in the float carrier as bits (float32; also patterns that read as nan or
    inf) or by value (float64): the interpreted kernel returns them exactly, in and out."""
    B, T = 3, 4
    ints = jnp.array([[-1, 2 ** 31 - 1, -2 ** 31], [0x7F800001, 0x7F800000, 7], [-5, 0, 1]], jnp.int32)
    fixed = (jnp.ones((B, 2), dtype), ints, jnp.array([[4294967295], [2 ** 31], [3]], jnp.uint32),
             jnp.array([True, False, True]))
    carry = (jnp.zeros((B, 2), dtype), jnp.zeros((B, 3), jnp.int32), jnp.zeros((B,), bool))

    def body(f, c, x, k):
        y = (f[1] ^ k.astype(jnp.int32), f[2] + jnp.uint32(1), f[3] & (k % 2 == 0))
        return (c[0] + f[0], c[1] + f[1], c[2] | f[3]), y

    out = {m: fused.scan(body, fixed, carry, None, T, mode=m, block=2) for m in ("xla", "interpret")}
    for got, ref in zip(jax.tree_util.tree_leaves(out["interpret"]), jax.tree_util.tree_leaves(out["xla"])):
        assert got.dtype == ref.dtype
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    np.testing.assert_array_equal(np.asarray(out["xla"][0][1]), np.asarray(ints) * T)
    assert fused._storage(jnp.int32, jnp.dtype(dtype)) == dtype and fused._storage(jnp.bool_, None) == jnp.int32


def test_kernel_takes_the_hardware_sines_below_the_small_batch_bound(cfg, setup, monkeypatch):
    """HW_MATH "auto": the kernel's sines go to the hardware's below SMALL_BATCH rollouts (measured
    faster there, slower on a full GPU); True and False force them either way."""
    arms, sc, red, sensor = setup
    a = arms["fused"]
    c = controllers.make("pid", a)
    p = _batched_gains(cfg, c, a, sc.q0.shape[0])  # 3 rollouts
    calls = []
    seen = lambda x, dtype: calls.append(dtype)  # noqa: E731  (None: lowered as before)
    monkeypatch.setattr(fused, "_HW_MATH", {"sin": seen, "cos": seen})

    def lowered(**kw):
        calls.clear()
        jax.jit(fused.make_batched(a, c, 5, sensor=sensor, reducer=red, mode="pallas", **kw)).trace(
            p, sc).lower(lowering_platforms=("cuda",))
        return len(calls)

    assert fused.HW_MATH == "auto" and lowered() > 0
    monkeypatch.setattr(fused, "SMALL_BATCH", 3)
    assert lowered() == 0 and lowered(hw_math=True) > 0
    monkeypatch.setattr(fused, "SMALL_BATCH", 16384)
    assert lowered(hw_math=False) == 0


def _tiny_net(a):
    from drsmc_jax import actuation_net as an
    return an.untrained(a.nj, a.joint_names, 1.0 / a.dt, x_std=10.0)


def test_kernel_takes_the_hardware_exp_for_the_network(cfg, setup, monkeypatch):
    """With the actuation network in the loop, HW_MATH also routes the ELU's expm1 (64 calls a
    joint each step) to the special-function unit; float64 keeps libdevice's."""
    from drsmc_jax import actuation_net as an
    arms, sc, red, sensor = setup
    a = arms["fused"]
    c = controllers.make("pid", a)
    p = _batched_gains(cfg, c, a, sc.q0.shape[0])
    calls = []
    own = dict(fused._HW_MATH, expm1=lambda x, dtype: calls.append(dtype))  # None: lowered as before
    monkeypatch.setattr(fused, "_HW_MATH", own)
    act = an.mlp_actuator(_tiny_net(a), a.rated_torque)
    for nk, want in (("off", a.nj * sum(an.HIDDEN)), ("loop", sum(an.HIDDEN))):
        calls.clear()
        jax.jit(fused.make_batched(a, c, 3, sensor=sensor, reducer=red, actuator=act, mode="pallas", hw_math=True,
                                   net_kernel=nk)).trace(p, sc).lower(lowering_platforms=("cuda",))
        # every ELU of every joint, traced once for the loop; as a loop over the joints, one joint's
        assert len(calls) == want, nk
    assert fused._HW_MATH["expm1"](jnp.zeros(4), jnp.float64) is None


def test_hardware_expm1_formula(rng):
    """The kernel's expm1 with exp2 in place of ex2.approx: float32's accuracy on the ELU's
    inputs (x <= 0), so what is left is the hardware's own 2^-22."""
    x = jnp.asarray(np.concatenate([-np.logspace(-8, 1.5, 400), [0.0]]), jnp.float32)
    got = fused._expm1_via(lambda v, dtype: jnp.exp2(v))(x, jnp.float32)
    np.testing.assert_allclose(np.asarray(got), np.expm1(np.asarray(x, np.float64)), rtol=0, atol=2e-7)


def test_kernel_records_fields_in_the_interpreter(cfg, setup):
    """The kernel's per-step stores (the ESO stage's recorded excitation), a batch that
    does not fill its last block, against the XLA loop of the same body."""
    arms, sc, _, sensor = setup
    a = arms["fused"]
    c = controllers.make("pid", a)
    p = _batched_gains(cfg, c, a, sc.q0.shape[0])
    rec = ("q", "q_meas", "tau", "dist")
    out = {m: jax.jit(fused.make_batched(a, c, 30, sensor=sensor, record=rec, mode=m, block=2))(p, sc)
           for m in ("xla", "interpret")}
    for f in rec + ("diverged",):
        assert out["xla"][f].shape == out["interpret"][f].shape
        np.testing.assert_array_equal(np.asarray(out["interpret"][f]), np.asarray(out["xla"][f]), err_msg=f)
    assert np.max(np.abs(np.asarray(out["xla"]["tau"]))) > 0  # the law acts: not a trace of zeros


def test_kernel_moves_its_data_in_few_accesses():
    """Triton's coalescing pass costs (memory accesses) x (kernel size)^2 to compile, so
    values travel in chunks: 300 inputs take ceil(300 / CHUNK) loads, not 300."""
    assert fused._chunks(300) == (fused.CHUNK, -(-300 // fused.CHUNK))
    assert fused._chunks(6) == (8, 1) and fused._chunks(1) == (1, 1) and fused._chunks(0) == (1, 0)
    x = jnp.arange(32.0).reshape(4, 8)
    cols = fused._split_cols(x, 8)
    np.testing.assert_array_equal(np.stack(cols, 1), x)
    np.testing.assert_array_equal(fused._join_cols(cols), x)


def test_network_actuator_in_the_fused_loop(cfg, setup):
    """The twin's actuation MLP (Sec. 3.2) in the fused loop: scalarized in the XLA loop (its
    weights fold in as constants), and in the kernel (the interpreter) as one loop over the
    joints reading its weights from a table (fused.NET_KERNEL "loop"), against the vmapped scan."""
    from drsmc_jax import actuation_net as an
    arms, sc, _, sensor = setup
    a = arms["fused"]
    n = 60
    red = objectives.law_reducer(a.dt, n, tune.settings_from_config(cfg).law_w, u_scale=np.asarray(a.rated_torque))
    act = an.mlp_actuator(_tiny_net(a), a.rated_torque)
    c = controllers.make("pid", a)
    p = _batched_gains(cfg, c, a, sc.q0.shape[0])
    (J0, _), d0 = jax.jit(jax.vmap(loop.make_rollout(a, c, n, sensor=sensor, reducer=red, actuator=act)))(p, sc)
    for mode, nk in (("xla", None), ("interpret", "loop")):
        (J, _), d = jax.jit(fused.make_batched(a, c, n, sensor=sensor, reducer=red, actuator=act, mode=mode,
                                               net_kernel=nk))(p, sc)
        np.testing.assert_allclose(np.asarray(J), np.asarray(J0), rtol=1e-10, err_msg=mode)
        np.testing.assert_array_equal(np.asarray(d), np.asarray(d0))


def test_ga_makes_the_same_choices_with_the_fused_loop(arm):
    from tests.test_tuning import TINY
    cfg = cfglib.load_config(overrides=TINY + ["tune.generations=3"])
    a = resolve_backend(arm, "fused")
    res = {}
    for lp in ("scan", "fused"):
        s = dataclasses.replace(tune.settings_from_config(cfg), loop=lp)
        res[lp] = tune.run_search(tune.law_stage(a, cfg, "smc", s), s, nj=a.nj, progress=False)
    np.testing.assert_array_equal(res["fused"].genes, res["scan"].genes)
    f_fused, f_scan = np.asarray(res["fused"].fitness), np.asarray(res["scan"].fitness)
    np.testing.assert_array_equal(np.isfinite(f_fused), np.isfinite(f_scan))
    # a candidate that diverged on some joint amplifies the loops' round-off on its other joints
    # (this draw's second candidate: 3.6e-11 relative, 2.8e-8 after chain.py's operations were
    # reordered), so the scores are compared where every joint stayed bounded
    bounded = np.all(np.isfinite(f_scan), axis=1)
    assert bounded.sum() >= 6
    np.testing.assert_allclose(f_fused[bounded], f_scan[bounded], rtol=1e-9)


def test_eso_stage_scores_the_same_with_the_fused_loop(arm):
    """The ESO stage's two loops: the PID excitation (recorded, fused) and the observer
    replay of every candidate x trace (fused.scan)."""
    from drsmc_jax import ga
    from tests.test_tuning import TINY
    cfg = cfglib.load_config(overrides=TINY)
    a = resolve_backend(arm, "fused")
    out = {}
    for lp in ("scan", "fused"):
        s = dataclasses.replace(tune.settings_from_config(cfg), loop=lp)
        st = tune.eso_stage(a, cfg, "ladrc", s)
        genes = ga.init_population(jax.random.PRNGKey(0), 8, a.nj, len(st.space.names))
        out[lp] = np.asarray(st.fitness(genes, jax.random.PRNGKey(1)))
    fin = np.isfinite(out["scan"])
    assert fin.sum() >= 8  # enough feasible candidates to compare
    np.testing.assert_array_equal(fin, np.isfinite(out["fused"]))
    np.testing.assert_allclose(out["fused"][fin], out["scan"][fin], rtol=1e-10)


@pytest.mark.parametrize("stage", ("law", "eso"))
def test_validation_through_the_fitness_program_scores_the_same(arm, monkeypatch, stage):
    """On the kernel path the validation's (set, scenario) pairs run through the GA's one
    compiled program (stages.FLAT_EVAL), padded to whole batches: the same fitness and the
    same validation scores as the two programs of the CPU path, for 5 sets (2 batches of
    16 rollouts for 15 pairs), with a chunked population, and no program of another size."""
    from drsmc_jax.tune import stages
    from tests.test_tuning import TINY
    cfg = cfglib.load_config(overrides=TINY + ["tune.eval_chunk=4"])
    a = resolve_backend(arm, "fused")
    s = dataclasses.replace(tune.settings_from_config(cfg), loop="fused")
    out, sizes = {}, {}
    seen = []
    scan = fused.scan
    scored = "replay" if stage == "eso" else "make_batched.<locals>.body"  # not the ESO stage's PID excitation
    monkeypatch.setattr(fused, "scan", lambda body, fixed, carry, *r, **k: (
        seen.append(jax.tree_util.tree_leaves(carry)[0].shape[0]) if scored in body.__qualname__ else None,
        scan(body, fixed, carry, *r, **k))[1])
    for flat in (False, True):
        monkeypatch.setattr(stages, "FLAT_EVAL", flat)
        seen.clear()
        st = (tune.law_stage(a, cfg, "drsmc", s) if stage == "law" else tune.eso_stage(a, cfg, "drsmc", s))
        g0 = jnp.asarray(tune.encode(st.space, st.base))  # the start and sets about it, some infeasible
        genes = jnp.clip(g0 + 0.15 * jax.random.normal(jax.random.PRNGKey(0), (8,) + g0.shape), 0.0, 1.0)
        fit = np.asarray(st.fitness(genes, jax.random.PRNGKey(1)))
        p = tune.stage_params(st, genes[:5])
        out[flat] = fit, np.asarray(st.evaluate(p)), np.asarray(st.evaluate(p, jax.random.PRNGKey(7)))
        sizes[flat] = set(seen)
    for got, ref in zip(out[True], out[False]):
        fin = np.isfinite(ref)
        assert fin.sum() >= 6
        np.testing.assert_array_equal(np.isfinite(got), fin)
        np.testing.assert_allclose(got[fin], ref[fin], rtol=1e-12)
    assert sizes[True] == {4 * s.n_scenarios}, sizes  # the fitness's chunk of rollouts only
    assert len(sizes[False]) > 1, sizes


def test_named_checks_on_the_fused_loop_equal_the_scans(arm):
    """The guard's named scenarios on the fused loop: all of them in one rollout to the longest
    horizon, each scored on its own first steps, equal to the scan's, which runs each at its own."""
    from drsmc_jax.tune.api import NamedChecks
    over = ['tune.guard_scenarios=["square", "sine", "disturbance"]', "scenario.square.horizon_s=0.5",
            "scenario.sine.horizon_s=0.5", "scenario.disturbance.horizon_s=1.0", "tune.guard_noise_seeds=2"]
    a = resolve_backend(arm, "fused")
    rows = {}
    for lp in ("scan", "fused"):
        cfg = cfglib.load_config(overrides=over + [f"tune.loop={lp}"])
        checks = NamedChecks(a, cfg, tune.settings_from_config(cfg), "pid")
        assert [T for T in checks._T] == [500, 500, 1000]
        assert [idx for _, idx in checks._groups] == ([(0, 1, 2)] if lp == "fused" else [(0, 1), (2,)])
        p = cfglib.default_gains(cfg, controllers.make("pid", a), a.nj, a)
        sets = jax.tree_util.tree_map(lambda v: jnp.stack([v, 0.8 * v, 1.2 * v]), p)  # 3 sets: one padded batch
        rows[lp] = checks(sets)
    assert rows["scan"].shape == (3, 2 + 5 + 2, a.nj) and np.all(np.isfinite(rows["scan"]))
    assert not np.allclose(rows["scan"][0], rows["scan"][1], rtol=1e-3)  # the sets differ
    np.testing.assert_allclose(rows["fused"], rows["scan"], rtol=1e-8)


def test_loop_choice_and_refusals(arm):
    mjx_arm = resolve_backend(arm, "mjx")
    fused_arm = resolve_backend(arm, "fused")
    assert "plant step is 'mjx'" in fused.supported(mjx_arm)
    with pytest.raises(ValueError, match="loop 'fused' does not apply"):
        fused.chosen("fused", mjx_arm)
    with pytest.raises(ValueError, match="loop must be one of"):
        fused.chosen("kernel", fused_arm)
    assert fused.chosen("fused", fused_arm) and not fused.chosen("scan", fused_arm)
    assert fused.chosen("auto", fused_arm) == (jax.default_backend() == "gpu")
    net_like = type("A", (), {"name": "friction_model"})()
    assert "actuator 'friction_model'" in fused.supported(fused_arm, net_like)
    mlp = type("A", (), {"name": "mlp"})()
    if jax.default_backend() == "cpu":  # the network's XLA loop does not fit a CPU's compile
        with pytest.raises(ValueError, match="only as the GPU kernel"):
            fused.chosen("fused", fused_arm, mlp)
    assert not fused.chosen("scan", fused_arm, mlp)
    with pytest.raises(ValueError, match="mode must be one of"):
        fused.resolve_mode("cuda")
    with pytest.raises(cfglib.ConfigError, match="tune.loop"):
        cfglib.load_config(overrides=["tune.loop=kernel"])


def test_scalarize_matches_jax_on_its_primitives(rng):
    """Slices, stacks, reductions, select, argmax (jnp.select), dot, broadcast, a short scan:
    the per-element rewrite of a function equals the function, batched."""
    def f(x, y, k):
        m = jnp.stack([x, 2 * x, x * y])  # (3, 4)
        d = m @ jnp.arange(4.0) + jnp.sum(m[:, 1:3], axis=1)
        sel = jnp.select([x > 0.5, y < 0.2], [x, y], -1.0)
        c = jax.lax.scan(lambda c, _: (jnp.tanh(c) + 0.5 * c, None), x, None, length=3)[0]
        bd = jnp.einsum("ij,ijk->ik", m[:, :2], jnp.ones((3, 2, 2)) + m[:, None, 2:])  # batched dot
        return (jnp.clip(d, -1.0, 3.0), sel, jnp.max(jnp.abs(m), axis=0), c * k, m.T[2], jnp.argmax(m, axis=0), bd)

    B = 5
    xs, ys = rng.normal(size=(B, 4)), rng.uniform(size=(B, 4))
    closed = jax.make_jaxpr(f)(xs[0], ys[0], 2.0)
    outs = scalarize.evaluate(closed.jaxpr, closed.consts,
                              [scalarize.split_batch(jnp.asarray(xs)), scalarize.split_batch(jnp.asarray(ys)),
                               scalarize.pack([jnp.asarray(2.0)], ())])
    want = jax.vmap(f, in_axes=(0, 0, None))(xs, ys, 2.0)
    for o, w in zip(outs, want):
        got = jnp.stack(scalarize.vectors(o, (B,), w.dtype), -1).reshape(w.shape)
        np.testing.assert_allclose(np.asarray(got), np.asarray(w), rtol=1e-12, atol=1e-12)
    with pytest.raises(NotImplementedError, match="primitive"):
        bad = jax.make_jaxpr(lambda x: jnp.sort(x))(xs[0])
        scalarize.evaluate(bad.jaxpr, bad.consts, [scalarize.split_batch(jnp.asarray(xs))])


def test_scalarize_contracts_multiply_adds(rng):
    """Inside `contracting`, a*b + c, c - a*b and a dot's sums become fma calls; the
    values are unchanged (here fma is a*b + c itself) and plain code is untouched."""
    calls = []

    def fma(a, b, c):
        calls.append(1)
        return a * b + c

    def f(x, y):
        return x[0] * y[0] + x[1], x[2] - x[0] * y[1], x @ y, x[0] * y[0] + 1.0, x[1] / y[1]

    B = 4
    xs, ys = rng.normal(size=(B, 3)), rng.normal(size=(B, 3))
    closed = jax.make_jaxpr(f)(xs[0], ys[0])
    args = [scalarize.split_batch(jnp.asarray(xs)), scalarize.split_batch(jnp.asarray(ys))]
    with scalarize.contracting(fma):
        outs = scalarize.evaluate(closed.jaxpr, closed.consts, args)
    assert len(calls) == 1 + 1 + 2 + 1  # one each, the dot's two adds, the constant add
    want = jax.vmap(f)(xs, ys)
    for o, w in zip(outs, want):
        np.testing.assert_allclose(np.asarray(scalarize.vectors(o, (B,), w.dtype)[0]), np.asarray(w), rtol=1e-14)
    calls.clear()
    scalarize.evaluate(closed.jaxpr, closed.consts, args)
    assert not calls  # outside the block nothing contracts


def test_scalarize_divides_by_a_root_with_one_rsqrt(rng):
    """Inside `contracting` with rsqrt (the GPU kernel), divisions by one sqrt(x) become
    products with one rsqrt(x) (the solve's pivots: one special-function call instead of a
    root and a division each); the values agree to round-off; without it (the interpreter,
    whose numbers are the XLA loop's) and outside the block the code is as written."""
    def f(x, y):
        r = jnp.sqrt(x[0] * x[0] + 1.0)
        return y[0] / r, y[1] / r + x[1], r, x[1] / y[1]

    B = 4
    xs, ys = rng.normal(size=(B, 2)), rng.normal(size=(B, 2))
    closed = jax.make_jaxpr(f)(xs[0], ys[0])

    def run(contract, rsqrt=True):
        def one(a, b):
            with scalarize.contracting(lambda p, q, c: p * q + c, rsqrt) if contract else contextlib.nullcontext():
                outs = scalarize.evaluate(closed.jaxpr, closed.consts, [scalarize.split_batch(a), scalarize.split_batch(b)])
            return [scalarize.vectors(o, (B,), a.dtype)[0] for o in outs]
        prims = collections.Counter(e.primitive.name for e in jax.make_jaxpr(one)(jnp.asarray(xs), jnp.asarray(ys)).jaxpr.eqns)
        return [np.asarray(v) for v in one(jnp.asarray(xs), jnp.asarray(ys))], prims
    (got, prims), (ref, prims0), (_, prims_off) = run(True), run(False), run(True, rsqrt=False)
    assert (prims_off["rsqrt"], prims_off["div"]) == (0, 3)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-14)
    np.testing.assert_allclose(ref[0], ys[:, 0] / np.sqrt(xs[:, 0] ** 2 + 1), rtol=1e-14)
    assert (prims["rsqrt"], prims["div"]) == (1, 1)  # x[1] / y[1] stays a division
    assert (prims0["rsqrt"], prims0["div"]) == (0, 3)


def test_scalarize_lowers_named_primitives_as_given(rng):
    """Inside `intrinsics`, a named primitive on vectors takes the given lowering (the kernel's
    hardware sines), unless that returns None; constants still fold; outside, nothing changes."""
    calls = []

    def my_sin(x, dtype):
        calls.append(dtype)
        return jnp.sin(x) + 1.0  # visibly not jax's sin

    def f(x):
        return jnp.sin(x[0]) * jnp.cos(x[1]) + jnp.sin(0.5)

    B = 3
    xs = rng.normal(size=(B, 2))
    closed = jax.make_jaxpr(f)(xs[0])
    args = [scalarize.split_batch(jnp.asarray(xs))]
    with scalarize.intrinsics({"sin": my_sin}):
        got = scalarize.vectors(scalarize.evaluate(closed.jaxpr, closed.consts, args)[0], (B,), xs.dtype)[0]
    assert len(calls) == 1  # the vector's sine only: sin(0.5) folds at trace time
    np.testing.assert_allclose(np.asarray(got), (np.sin(xs[:, 0]) + 1) * np.cos(xs[:, 1]) + np.sin(0.5), rtol=1e-14)
    with scalarize.intrinsics({"sin": lambda x, dtype: None}):  # None: the primitive as it is
        got = scalarize.vectors(scalarize.evaluate(closed.jaxpr, closed.consts, args)[0], (B,), xs.dtype)[0]
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.vmap(f)(xs)), rtol=1e-14)
    calls.clear()
    scalarize.evaluate(closed.jaxpr, closed.consts, args)
    assert not calls
    # the kernel's own: float32 only (float64 keeps libdevice's)
    assert fused._HW_MATH["sin"](jnp.zeros(4), jnp.float64) is None


@pytest.mark.parametrize("how", ["loop", "lanes"])
def test_scalarize_runs_two_calls_of_a_shareable_function_as_one(rng, how):
    """Inside `sharing`, a later call of a `shareable` function runs with the first, in a loop
    of two or on stacked (..., 2) inputs, where its inputs do not depend on the first call's
    outputs (what they wait for runs early): its code appears once, the values are the two
    calls' own; everything outside `sharing` runs as written."""
    def g(a, b):
        return [jnp.sin(a[0]) * b + a[1], 2.0 * b + 0.5]
    h = scalarize.shareable(g)

    def f(x, y, z):
        u = h(x, y)
        w = h(x + u[0], u[1])  # its inputs come from the first call: not paired with it
        c = jnp.cos(z)  # traced after w: run early, so that the last call pairs with w
        # h(z, y)'s inputs are ready at the first call
        return h(z, y)[0] + u[0] * w[1] + w[0] + h(c, y)[0] * w[1], u[1]

    B = 4
    xs, zs = (jnp.asarray(rng.normal(size=(B, 2))) for _ in range(2))
    ys = jnp.asarray(rng.normal(size=(B,)))
    plain = jax.make_jaxpr(lambda *a: f(*a))(xs[0], ys[0], zs[0])  # its own function: make_jaxpr caches
    assert not any(e.primitive.name in ("pjit", "jit") for e in plain.jaxpr.eqns)
    with scalarize.marking():  # as a kernel's step is traced: the calls stay calls
        closed = jax.make_jaxpr(f)(xs[0], ys[0], zs[0])

    def run(on):
        def one(x, y, z):
            with scalarize.sharing(on):
                outs = scalarize.evaluate(closed.jaxpr, closed.consts, [scalarize.split_batch(v) for v in (x, y, z)])
            return [scalarize.vectors(o, (B,), xs.dtype)[0] for o in outs]
        jx = jax.make_jaxpr(one)(xs, ys, zs)
        count = lambda j, name: sum((e.primitive.name == name) + sum(  # noqa: E731
            count(v.jaxpr, name) for v in e.params.values() if hasattr(v, "jaxpr")) for e in j.eqns)
        loops = count(jx.jaxpr, "while") + count(jx.jaxpr, "scan")
        return [np.asarray(v) for v in one(xs, ys, zs)], count(jx.jaxpr, "sin"), loops
    (got, sins, loops), (ref, sins0, loops0) = run(how), run(False)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(ref[1], 2.0 * np.asarray(ys) + 0.5, rtol=1e-14)
    assert (sins0, loops0) == (4, 0)
    # the first and the third call as one, the second and the fourth as one
    assert (sins, loops) == (2, 2 if how == "loop" else 0)
    with pytest.raises(ValueError, match="sharing"):
        with scalarize.sharing("both"):
            pass


def test_drsmc_kernel_runs_the_two_dynamics_as_one_piece_of_code(cfg, setup, monkeypatch):
    """The DRSMC kernel pairs the plant's dynamics with the nominal model's and the plant's
    solve with the law's (fused.SHARE_CALLS) below SMALL_BATCH rollouts, and with td.SHARE_FHAN
    the TD's two fhan calls too; SMC has one solve; PID, with no nominal model and no TD, has
    nothing to pair; the CPU loop pairs nothing (the interpreted kernel's values are checked
    against the MJX scan above)."""
    pairs, blocks = [], []
    paired, pallas_scan = scalarize._paired_call, fused._pallas_scan
    monkeypatch.setattr(scalarize, "_paired_call", lambda eqn, a, b: (pairs.append(eqn.params["name"]),
                                                                        paired(eqn, a, b))[1])
    monkeypatch.setattr(fused, "_pallas_scan", lambda *a, **k: (blocks.append(a[-3:-1]), pallas_scan(*a, **k))[1])
    arms, sc, red, sensor = setup
    a = arms["fused"]
    assert fused.SHARE_CALLS == "auto"
    dyn = ["shared__chain_dynamics", "shared__spd_solve_lists"]  # the plant's and the nominal's; two solves
    both = dyn + ["shared__td_fhan"]
    assert td.SHARE_FHAN
    # (block, warps): a paired rollout on two lanes, 16 rollouts a warp; one lane where nothing pairs
    for name, mode, want, small, fhan, blk in (
            ("drsmc", "pallas", dyn, 16384, False, (16, 1)), ("drsmc", "pallas", both, 16384, True, (16, 1)),
            ("pid", "pallas", [], 16384, True, (32, 1)),
            ("smc", "pallas", ["shared__chain_dynamics", "shared__td_fhan"], 16384, True, (16, 1)),
            ("drsmc", "xla", [], 16384, True, None),
            ("drsmc", "pallas", [], 3, True, (128, 4))):
        monkeypatch.setattr(fused, "SMALL_BATCH", small)  # "auto": paired below it (3 rollouts here)
        monkeypatch.setattr(td, "SHARE_FHAN", fhan)
        c = controllers.make(name, a)
        pairs.clear()
        blocks.clear()
        jax.jit(fused.make_batched(a, c, 5, sensor=sensor, reducer=red, mode=mode)).trace(
            _batched_gains(cfg, c, a, sc.q0.shape[0]), sc)
        assert sorted(pairs) == want, (name, mode, small, pairs)
        assert blocks == ([] if blk is None else [blk]), (name, mode, small, blocks)


def test_kernel_takes_empty_leaves():
    """A leaf with no elements (alone in its dtype) has no columns to move."""
    B, T = 3, 4
    fixed = (jnp.arange(2.0 * B).reshape(B, 2), jnp.zeros((B, 0), jnp.int32))
    carry = jnp.ones((B, 2))

    def body(f, c, x, k):
        return c + f[0] * k, None

    out = {m: fused.scan(body, fixed, carry, None, T, mode=m, block=2)[0] for m in ("xla", "interpret")}
    np.testing.assert_array_equal(np.asarray(out["interpret"]), np.asarray(out["xla"]))
    np.testing.assert_allclose(np.asarray(out["xla"]), 1.0 + np.asarray(fixed[0]) * (T * (T - 1) / 2))
