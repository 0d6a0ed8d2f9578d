"""Objectives against NumPy references; the tuning stages on tiny budgets; resume; refinement."""
import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, eso as eso_lib, ga, objectives, tune
from drsmc_jax.controllers import base as cbase
from drsmc_jax.gains import load_gains
from drsmc_jax.tune import selection
from drsmc_jax.tune.stages import EVAL_BATCH
from drsmc_jax.loop import make_rollout, stack_scenarios

TINY = ["tune.population=8", "tune.islands=2", "tune.elite=1", "tune.generations=4", "tune.migration_interval=2",
        "tune.horizon_s=0.5", "tune.n_scenarios=2", "tune.n_val_scenarios=3", "tune.checkpoint_every=2",
        "tune.law_weights.T0=0.2", "tune.law_weights.dT=0.1",
        "tune.guard_noise_seeds=1",  # the named rows over seeds have their own test
        "tune.restarts=1"]  # and so do restarts (the ESO test)
# the ESO stage replays recorded data (no plant per candidate): a larger budget is cheap
ESO_BUDGET = TINY + ["tune.population=24", "tune.generations=6"]
DT = 1e-3


def np_eso_J(z, q, dq, u, b0, w):
    T, nj = q.shape
    J = np.zeros(nj)
    for n in range(nj):
        j1 = sum((w.l01 * k * DT * abs(z[k, n, 0] - q[k, n]) + w.l02 * k * DT * abs(z[k, n, 1] - dq[k, n])) * DT
                 for k in range(T)) / (T * DT)
        j2 = max(abs(u[k, n] / (w.l03 * b0[n] * z[k, n, 2]) + w.l03 * b0[n] * z[k, n, 2] / u[k, n]) for k in range(T))
        J[n] = w.l1 * j1 + w.l2 * j2
    return J


def np_law_J(tr, w, u_scale):
    """Eqs. 26-27 + J4 written out per joint and step (both error conventions)."""
    q, dq, qr = tr["q"], tr["dq"], tr["q_ref"]
    T, nj = q.shape
    J = np.zeros(nj)
    for n in range(nj):
        if w.errors == "paper":
            e1 = tr["q_law"][:, n] - tr["q_meas"][:, n]
            e2 = tr["dq_law"][:, n] - dq[:, n]
        else:
            e1 = qr[:, n] - q[:, n]
            dqr = np.array([0.0] + [(qr[k, n] - qr[k - 1, n]) / DT for k in range(1, T)])
            e2 = dqr - dq[:, n]
        j1 = np.mean(w.e01 * np.abs(e1) + w.e02 * np.abs(e2))
        amp = max(max(abs(qr[k, n] - qr[0, n]) for k in range(T)), w.a_min)
        k0 = int(round(w.T0 / DT))
        j2 = max(abs(e1[k]) for k in range(k0, T)) / amp
        k1 = T - int(round(w.dT / DT))
        j3 = np.mean(np.abs(e1[k1:]))
        j4 = sum(abs(tr["tau"][k, n] - tr["tau"][k - 1, n]) for k in range(1, T)) / T / u_scale[n]
        J[n] = w.l1 * j1 + w.l2 * j2 + w.l3 * j3 + w.l4 * j4
    return J


def law_traces(arm, cfg):
    """SMC (a TD-based law, so the paper's e1 differs from the raw one) on two scenarios:
    the full trace and the in-scan J_e in both error conventions."""
    from tests.test_loop import _scenario
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"]))
    scs = stack_scenarios([_scenario(arm, q0, amp=a, tq=0.05) for a in (14.0, -11.0)])
    ctrl = controllers.make("smc", arm)
    p = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
    rec = ("q", "dq", "q_meas", "q_ref", "q_law", "dq_law", "tau")
    full = jax.jit(jax.vmap(make_rollout(arm, ctrl, 400, sensor=cfglib.sensor_from_config(cfg), record=rec), in_axes=(None, 0)))(p, scs)
    out = {}
    for conv in ("paper", "raw"):
        w = tune.settings_from_config(cfg).law_w._replace(T0=0.2, dT=0.1, errors=conv)
        red = objectives.law_reducer(DT, 400, w, u_scale=arm.rated_torque)
        out[conv] = (w, jax.jit(jax.vmap(make_rollout(arm, ctrl, 400, sensor=cfglib.sensor_from_config(cfg), reducer=red), in_axes=(None, 0)))(p, scs))
    return full, out


def test_law_objective_and_in_scan_reducer_match_eqs26_27(arm, cfg):
    tr, out = law_traces(arm, cfg)
    Js = {}
    for conv, (w, ((Jr, parts), div)) in out.items():
        J, _ = objectives.law_objective(tr, DT, w, u_scale=arm.rated_torque)
        for b in range(2):
            want = np_law_J({f: np.asarray(getattr(tr, f)[b]) for f in ("q", "dq", "q_meas", "q_ref", "q_law",
                                                                          "dq_law", "tau")}, w, arm.rated_torque)
            np.testing.assert_allclose(J[b], want, rtol=1e-9)
            np.testing.assert_allclose(Jr[b], want, rtol=1e-9)
        assert not np.any(np.asarray(div)) and np.all(np.asarray(parts["J4"]) > 0)
        Js[conv] = np.asarray(Jr)
        # train.simulate's J_e column: the same objective on the table's own error convention
        # (given weights of the other convention, which the table's must override)
        from drsmc_jax import evaluate
        m = evaluate.scenario_metrics(tr, cfglib.scenario_spec(cfg, "sine"), DT, conv,
                                      w._replace(errors="raw" if conv == "paper" else "paper"), arm.rated_torque)
        np.testing.assert_allclose(m["J_e"], Js[conv], rtol=1e-9)
    # the conventions really differ (the TD's lag behind the raw step counts only in "raw")
    assert np.max(np.abs(Js["paper"] / Js["raw"] - 1)) > 0.05


def test_eso_stage_replay_equals_explicit_observer(cfg, arm):
    cfg = cfglib.load_config(overrides=TINY)
    s = tune.settings_from_config(cfg)
    st = tune.eso_stage(arm, cfg, "ladrc", s)
    d = st.sample(jax.random.PRNGKey(5))
    g = tune.encode(st.space, st.base)
    got = np.asarray(st.loss(jnp.asarray(g), d))
    p = st.base
    Js = []
    for i in range(d["y"].shape[0]):
        y, u = d["y"][i], d["u"][i]
        def body(s_, k):
            s_ = eso_lib.eso_update(s_, jnp.where(k > 0, p.law.b0 * u[k - 1], 0.0), y[k])
            return s_, s_.z
        z = jax.lax.scan(body, eso_lib.eso_init(p.eso, y[0], DT),
                         jnp.arange(y.shape[0]))[1]
        Js.append(np.asarray(objectives.eso_objective(z, d["q"][i], d["dq"][i], u, p.law.b0, DT, s.eso_w)[0]))
    np.testing.assert_allclose(got, np.mean(Js, axis=0), rtol=1e-9)


def test_eso_excitation_runs_in_chunks_of_the_training_draw(cfg, arm):
    """The ESO stage excites n_scenarios rollouts a call (one compiled rollout for every draw):
    a larger draw, in chunks with the last padded, is the excitation of the whole draw at once."""
    from drsmc_jax.tune import stages
    cfg = cfglib.load_config(overrides=TINY + ["tune.refine_scenarios=5"])
    s = tune.settings_from_config(cfg)
    st = tune.eso_stage(arm, cfg, "drsmc", s)
    key = jax.random.PRNGKey(7)
    d = st.sample(key)  # 5 scenarios in chunks of 2
    sc = tune.sample_scenarios(key, 5, arm, cfglib.q0_from_config(cfg, arm), s.train, s.horizon_s)
    p = cfglib.default_gains(cfg, controllers.make("pid", arm), arm.nj, arm)
    run = stages._excitation(arm, p, cfglib.sensor_from_config(cfg), int(round(s.horizon_s / arm.dt)), 1)
    tr = jax.jit(run)(p, sc)
    assert d["y"].shape == tr.q_meas.shape == (5, 500, arm.nj) and d["acc"].shape == d["u"].shape
    for f, v in (("y", tr.q_meas), ("q", tr.q), ("dq", tr.dq), ("u", tr.tau), ("diverged", tr.diverged)):
        np.testing.assert_allclose(np.asarray(d[f]), np.asarray(v), rtol=1e-12, atol=1e-12, err_msg=f)
    assert np.ptp(np.asarray(d["u"])[:, -1], axis=0).max() > 0  # the scenarios differ


def test_eso_draws_made_generations_ahead_are_the_generations_own(cfg, arm, monkeypatch):
    """On the kernel path the search draws the ESO's excitation for DRAW_AHEAD generations at
    once: the same draws, so the same search, as one generation at a time (here the fused
    loop's CPU form stands in for the kernel, in blocks of 3 over 5 generations)."""
    from drsmc_jax.tune import search, stages
    monkeypatch.setattr(stages, "FLAT_EVAL", True)
    monkeypatch.setattr(stages, "DRAW_AHEAD", 3)
    cfg = cfglib.load_config(overrides=TINY + ["tune.loop=fused", "tune.generations=5", "tune.horizon_s=0.2"])
    s = tune.settings_from_config(cfg)
    st = tune.eso_stage(arm, cfg, "drsmc", s)
    assert st.draw_ahead is not None
    base_key = jax.random.PRNGKey(s.seed)
    keys = search._block_keys(base_key, 1, 3)
    d = st.draw_ahead(keys)
    assert d["y"].shape[:2] == (3, s.n_scenarios)
    genes = jnp.asarray(np.broadcast_to(tune.encode(st.space, st.base), (s.ga.population,) + st.space.lo.shape)
                        ) * jnp.linspace(0.9, 1.1, s.ga.population)[:, None, None]
    for i in range(3):
        k_sc, _ = search._gen_keys(base_key, 1 + i)
        np.testing.assert_array_equal(np.asarray(keys[i]), np.asarray(k_sc))
        np.testing.assert_array_equal(np.asarray(st.fitness_on(genes, search._take(d, i))),
                                      np.asarray(st.fitness(genes, k_sc)), err_msg=f"generation {1 + i}")
    one = tune.run_search(st._replace(draw_ahead=None, fitness_on=None), s, nj=arm.nj, progress=False)
    calls = []
    counted = st._replace(draw_ahead=lambda k: calls.append(k.shape[0]) or st.draw_ahead(k))
    blocks = tune.run_search(counted, s, nj=arm.nj, progress=False)
    assert calls == [3, 3]  # generations 0-2 and 3-5 (the last block's sixth draw unused)
    np.testing.assert_array_equal(blocks.history, one.history)
    np.testing.assert_array_equal(blocks.genes, one.genes)


def test_tune_eso_small_budget_beats_defaults_and_resumes(tmp_path, capsys):
    from train import tune_eso
    full = tune_eso.main(["--controller", "ladrc", "--out", str(tmp_path / "a"), "--no-progress"]
                         + sum([["--set", s] for s in ESO_BUDGET], []))
    # the guard's rule on the validation draws (each joint within tune.val_rise_max, the mean no
    # worse), on the stage's J and in closed loop on J_e
    rise = tune.settings_from_config(cfglib.load_config(overrides=ESO_BUDGET)).val_rise_max
    assert selection.draws_pass(full["J_tuned"], full["J_default"], rise)
    g = full["guard"]
    assert selection.draws_pass(g.J_kept, g.J_start, rise)
    doc = json.loads((tmp_path / "a" / "ladrc_eso.json").read_text())
    cl = doc["objective"]["closed_loop"]
    assert cl["name"] == "J_e" and cl["errors"] == "paper" and len(cl["tuned_per_joint"]) == 6
    assert selection.draws_pass(cl["tuned_per_joint"], cl["start_per_joint"], rise)
    assert doc["schema"] == "drsmc-gains/1" and doc["meta"]["stage"] == "ladrc_eso"
    assert len(doc["objective"]["per_joint"]) == 6 and doc["meta"]["package_version"]
    arm = cfglib.arm_from_config(cfglib.load_config())
    load_gains(tmp_path / "a" / "ladrc_eso.json", controllers.make("ladrc", arm), 6)  # valid, stable
    # interrupted after 3 of 6 generations, then resumed: the same result
    args = ["--controller", "ladrc", "--out", str(tmp_path / "b"), "--no-progress"] + sum([["--set", s] for s in ESO_BUDGET], [])
    part = tune_eso.main(args, stop_after=3)
    assert part["stopped"] and (tmp_path / "b" / "ladrc_eso.ckpt.npz").is_file()
    from drsmc_jax import io_util
    orphan = tmp_path / "b" / f"ladrc_eso.ckpt.npz.{io_util._host()}.{2 ** 22 + 4321}.x1.tmp.npz"
    orphan.write_bytes(b"half a checkpoint")  # its writer was killed mid-write
    tune_eso.main(args + ["--resume"])
    assert not orphan.exists()
    a = json.loads((tmp_path / "a" / "ladrc_eso.json").read_text())["params"]
    b = json.loads((tmp_path / "b" / "ladrc_eso.json").read_text())["params"]
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-12, err_msg=k)
    # a checkpoint from other settings is refused
    with pytest.raises(SystemExit):
        tune_eso.main(args + ["--resume", "--set", "tune.seed=9"])
    assert "different settings" in capsys.readouterr().err
    # a second restart resumes the finished first (tune.restarts changes no search's result), runs
    # its own search on its own seed, and both go to one guard: a superset of the first's sets
    one = json.loads((tmp_path / "a" / "ladrc_eso.json").read_text())["objective"]["closed_loop"]
    tune_eso.main(args[:3] + [str(tmp_path / "a")] + args[4:] + ["--resume", "--set", "tune.restarts=2"])
    doc = json.loads((tmp_path / "a" / "ladrc_eso.json").read_text())
    two = doc["objective"]["closed_loop"]
    assert doc["meta"]["restarts"] == 2
    z1, z2 = (np.load(tmp_path / "a" / f"ladrc_eso{t}.ckpt.npz") for t in ("", ".r2"))
    assert not np.allclose(z1["genes"], z2["genes"])  # another seed, another search
    assert set(one["candidates"]) < set(two["candidates"])
    assert any("restart 2" in k for k in two["candidates"]), list(two["candidates"])
    for k, v in one["candidates"].items():  # the first restart's sets score as they did alone
        np.testing.assert_allclose(two["candidates"][k], v, rtol=1e-9, err_msg=k)
    log_sum = [float(np.sum(np.log(c["tuned_per_joint"]))) for c in (one, two)]
    assert log_sum[1] <= log_sum[0] + 1e-9  # the guard's choice among more sets is no worse
    assert selection.draws_pass(two["tuned_per_joint"], two["start_per_joint"], rise)


def test_tune_controller_small_budget_beats_defaults(tmp_path):
    from train import tune_controller
    # the validation-draw guard and the search alone: a 0.5 s, 4-generation pick is (rightly)
    # refused on the full-horizon named scenarios, whose guard has its own tests below
    r = tune_controller.main(["--controller", "pid", "--out", str(tmp_path), "--no-progress"]
                             + sum([["--set", s] for s in TINY + ["tune.guard_scenarios=[]"]], []))
    rise = tune.settings_from_config(cfglib.load_config(overrides=TINY)).val_rise_max
    assert selection.draws_pass(r["J_tuned"], r["J_default"], rise)  # the guard
    assert np.mean(r["J_tuned"]) < np.mean(r["J_default"])  # and the GA found something
    assert (tmp_path / "pid.json").is_file()


def test_named_guard_scenarios_score_the_start_as_simulate_runs_it(tmp_path, arm):
    from train import simulate, tune_controller
    # square and sine share a horizon, so they share one compiled rollout: each keeps its own row
    extra = ['tune.guard_scenarios=["square", "sine", "disturbance"]', "scenario.square.horizon_s=0.5",
             "scenario.sine.horizon_s=0.5", "scenario.disturbance.horizon_s=1.0", "tune.guard_noise_seeds=2"]
    sets = sum([["--set", s] for s in TINY + extra], [])
    tune_controller.main(["--controller", "pid", "--out", str(tmp_path), "--no-progress"] + sets)
    closed = json.loads((tmp_path / "pid.json").read_text())["objective"]["closed_loop"]
    cl = closed["guard_scenarios"]
    assert set(cl["square"]) == set(cl["sine"]) == {"J_e", "chattering"}
    assert set(cl["disturbance"]) == {"J_e", "M_p", "M_pp", "M_a", "chattering"}
    # chattering is reported beside the rows the guard holds (tune.guard_chattering = false)
    assert all(v["guarded"] == (m != "chattering") for rows in cl.values() for m, v in rows.items())
    assert closed["guard_noise_seeds"] == 2
    # why each other set was refused, for the user who reads "kept the start"
    assert set(closed["refused"]) == set(closed["candidates"]) - {"start"} and closed["refused"]
    assert closed["kept"] == "start" or closed["refused"][closed["kept"]] is None
    for why in closed["refused"].values():
        assert why is None or why.startswith(("validation J_e worse on joint", "square ", "sine ", "disturbance ")), why
    pick = next(iter(closed["refused"]))  # the search's own pick, written beside the result when refused
    refused_file = tmp_path / "pid_refused_pick.json"
    assert refused_file.is_file() == (closed["refused"][pick] is not None and not pick.endswith(tune.api.START_GENES)), pick
    if refused_file.is_file():
        doc = json.loads(refused_file.read_text())
        assert doc["objective"]["refused_by_guard"] == closed["refused"][pick] and doc["meta"]["refused_pick"]
        load_gains(refused_file, controllers.make("pid", arm), arm)
    cfg = cfglib.load_config(overrides=TINY + extra)
    s = tune.settings_from_config(cfg)
    for rows in cl.values():  # the guard's rule: each row's mean no worse, each joint within the bound
        for v in filter(lambda v: v["guarded"], rows.values()):
            t, s0 = np.array(v["tuned_per_joint"]), np.array(v["start_per_joint"])
            assert np.all(t <= s0 * (1 + s.guard_rise_max)) and t.mean() <= s0.mean() * (1 + 1e-6)
    # each row is the mean over noise seeds 0 and 1. The start's J_e on the square and the sine,
    # from the in-scan reducer (the guard scores the stored trace)
    ctrl = controllers.make("pid", arm)
    H = cfglib.scenario_spec(cfg, "square").horizon(arm.dt)
    red = objectives.law_reducer(arm.dt, H, s.law_w, u_scale=np.asarray(arm.rated_torque))
    run = jax.jit(make_rollout(arm, ctrl, H, sensor=cfglib.sensor_from_config(cfg), reducer=red))
    for name in ("square", "sine"):
        Js = []
        for seed in (0, 1):
            (J, _), div = run(cfglib.default_gains(cfg, ctrl, arm.nj, arm),
                              cfglib.scenario_from_config(cfg, name, arm, jax.random.PRNGKey(seed))[0])
            assert not bool(div)
            Js.append(np.asarray(J))
        assert np.max(np.abs(Js[1] / Js[0] - 1)) > 1e-4  # the seeds differ, so the mean is tested
        np.testing.assert_allclose(cl[name]["J_e"]["start_per_joint"], np.mean(Js, 0), rtol=1e-5)
    assert not np.allclose(cl["sine"]["J_e"]["start_per_joint"], cl["square"]["J_e"]["start_per_joint"], rtol=1e-2)
    # Table 2's rows: the mean of what train.simulate reports on seeds 0 and 1 (paper errors, deg)
    sim = []
    for seed in (0, 1):
        simulate.main(["--controller", "pid", "--scenario", "disturbance", "--seed", str(seed),
                       "--out", str(tmp_path / f"sim{seed}")] + sets)
        sim.append(json.loads((tmp_path / f"sim{seed}" / "pid_disturbance_default.json").read_text())["paper"])
    for m in ("M_p", "M_pp", "M_a", "chattering"):  # chattering: the torque's, the same in both conventions
        np.testing.assert_allclose(cl["disturbance"][m]["start_per_joint"],
                                   np.mean([np.asarray(x[m]) for x in sim], 0), rtol=1e-5)


def test_diverged_and_infeasible_candidates_score_inf(arm):
    cfg = cfglib.load_config(overrides=TINY)
    s = tune.settings_from_config(cfg)
    st = tune.law_stage(arm, cfg, "pid", s)
    good = st.base
    bad_nan = cbase.replace(good, kp=good.law.kp.at[2].set(jnp.nan))
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), good, bad_nan)
    J = np.asarray(st.evaluate(params))
    assert np.all(np.isfinite(J[0])) and np.all(np.isinf(J[1]))
    # evaluate pads to fixed-size batches (one compile): five sets span two batches, and each
    # row is what that set scores alone
    sets = [good, bad_nan, cbase.replace(good, kp=good.law.kp * 2.0), good, cbase.replace(good, kp=good.law.kp * 0.5)]
    J5 = np.asarray(st.evaluate(jax.tree_util.tree_map(lambda *x: jnp.stack(x), *sets)))
    assert J5.shape == (5, arm.nj) and EVAL_BATCH < 5
    for i, p in enumerate(sets):
        np.testing.assert_allclose(J5[i], np.asarray(st.evaluate(jax.tree_util.tree_map(lambda v: v[None], p)))[0],
                                   rtol=1e-5)
    assert not np.allclose(J5[2], J5[0]) and not np.allclose(J5[4], J5[0])
    # unstable ESO gains (Remark 1) and a slow observer (beta3 / beta2 under the floor)
    # are infeasible: the GA's fitness is inf there, without crashing the batch
    est = tune.eso_stage(arm, cfg, "drsmc", s)
    b = est.base
    e = b.eso
    unstable = cbase.replace(b, beta3=e.beta1 * e.beta2 * 2.0)
    slow = cbase.replace(b, beta3=e.beta3.at[1].set(0.5 * dict(s.eso_dist_bw_min)["drsmc"] * e.beta2[1]))
    ok = np.asarray(est.feasible(jax.tree_util.tree_map(lambda *x: jnp.stack(x), b, unstable, slow)))
    assert ok[0].all() and not ok[1].any() and ok[2].tolist() == [True, False] + [True] * 4
    genes = jnp.stack([jnp.asarray(tune.encode(est.space, p)) for p in (b, unstable, slow)])
    F = np.asarray(est.fitness(genes, jax.random.PRNGKey(0)))
    assert np.all(np.isfinite(F[0])) and np.all(np.isinf(F[1])) and np.isinf(F[2, 1]) and np.isfinite(F[2, 0])


def test_relative_law_score_is_each_draws_j_e_over_the_starts(arm):
    # one draw per candidate, so the relative fitness is the plain one's ratio on that same draw
    one = TINY + ["tune.n_scenarios=1"]
    stages = {}
    for mode in ("mean", "relative"):
        cfg = cfglib.load_config(overrides=one + [f"tune.law_train_score={mode}"])
        stages[mode] = tune.law_stage(arm, cfg, "pid", tune.settings_from_config(cfg))
    st = stages["mean"]
    other = cbase.replace(st.base, kp=st.base.law.kp * 1.2, kd=st.base.law.kd * 0.8)
    genes = jnp.stack([jnp.asarray(tune.encode(st.space, p)) for p in (st.base, other)])
    F, R = (np.asarray(stages[m].fitness(genes, jax.random.PRNGKey(3))) for m in ("mean", "relative"))
    assert np.all(np.isfinite(F)) and not np.allclose(F[1], F[0], rtol=1e-3)
    np.testing.assert_allclose(R[0], 1.0, rtol=1e-4)
    np.testing.assert_allclose(R[1], F[1] / F[0], rtol=1e-4)
    # the validation draws score plain J_e either way, so the guard judges what the robot does
    params = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], other)
    np.testing.assert_allclose(stages["relative"].evaluate(params), st.evaluate(params), rtol=1e-6)
    with pytest.raises(cfglib.ConfigError, match="tune\\.law_train_score"):
        tune.settings_from_config(cfglib.load_config(overrides=["tune.law_train_score=median"]))


def test_stages_in_one_run_share_their_scoring_programs(arm, monkeypatch):
    """Inside shared_scorers() a second law stage with the same scoring inputs (the fine-tune:
    another table, another base) reuses the first's functions, so jit traces them once; its
    scores are those of a stage built on its own. A changed scoring input, or a build after the
    block, gets its own."""
    from drsmc_jax.tune import stages as st_mod
    built = []
    real = st_mod._law_scoring
    monkeypatch.setattr(st_mod, "_law_scoring", lambda *a: built.append(1) or real(*a))
    cfg = cfglib.load_config(overrides=TINY + ["tune.horizon_s=0.05"])
    s = tune.settings_from_config(cfg)
    fine = tune.joint_bounds(cfg, "pid")
    with tune.shared_scorers():
        law = tune.law_stage(arm, cfg, "pid", s)
        ft = tune.law_stage(arm, cfg, "pid", s, base=cbase.replace(law.base, kp=law.base.law.kp * 1.1),
                            bounds=fine, table="joint")
        assert len(built) == 1
        other = tune.law_stage(arm, cfg, "pid", dataclasses.replace(s, horizon_s=0.04))
        assert len(built) == 2 and other.evaluate is not law.evaluate
        traced = len(built)
    alone = tune.law_stage(arm, cfg, "pid", s, base=ft.base, bounds=fine, table="joint")
    assert len(built) == traced + 1  # the scope is over
    params = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], cbase.replace(law.base, kd=law.base.law.kd * 0.9))
    np.testing.assert_array_equal(np.asarray(ft.evaluate(params)), np.asarray(alone.evaluate(params)))
    genes = jnp.stack([jnp.asarray(tune.encode(ft.space, ft.base))] * s.ga.population)
    k = jax.random.PRNGKey(5)
    np.testing.assert_array_equal(np.asarray(ft.fitness(genes, k)), np.asarray(alone.fitness(genes, k)))
    assert st_mod._SHARED["depth"] == 0 and not st_mod._SHARED["items"]


def test_stratified_draws_carry_exactly_the_disturbed_share(arm):
    q0 = np.zeros(arm.nj)
    st = {m: tune.settings_from_config(cfglib.load_config(overrides=[f"tune.train.dist_draw={m}"]))
          for m in ("random", "stratified")}
    counts = {m: [] for m in st}
    for k in range(12):
        for m, s in st.items():
            sc = tune.sample_scenarios(jax.random.PRNGKey(k), 4, arm, q0, s.train, s.horizon_s)
            tq = np.asarray(sc.dist.tq)
            assert np.all(tq >= 0) and np.all(tq <= s.train.dist_frac_max * np.asarray(arm.rated_torque) + 1e-9)
            counts[m].append(int((tq.max(axis=1) > 0).sum()))
    assert counts["stratified"] == [2] * 12  # dist_prob 0.5 of 4 draws, every key
    assert len(set(counts["random"])) > 1  # the paper's random subset varies from draw to draw
    s = st["stratified"]
    for S, n in ((1, 1), (3, 2)):  # half rounds up
        sc = tune.sample_scenarios(jax.random.PRNGKey(0), S, arm, q0, s.train, s.horizon_s)
        assert int((np.asarray(sc.dist.tq).max(axis=1) > 0).sum()) == n, S
    with pytest.raises(cfglib.ConfigError, match="tune\\.train\\.dist_draw"):
        tune.settings_from_config(cfglib.load_config(overrides=["tune.train.dist_draw=half"]))


def test_gradient_refinement_matches_fd_and_descends(arm):
    cfg = cfglib.load_config(overrides=TINY + ["tune.horizon_s=0.25", "tune.refine_steps=3", "tune.refine_scenarios=1",
                                               "tune.refine_lr=0.02"])
    s = tune.settings_from_config(cfg)
    st = tune.law_stage(arm, cfg, "pid", s)
    g0 = jnp.asarray(tune.encode(st.space, st.base))
    sc = st.sample(jax.random.PRNGKey(3))
    loss = lambda g, d: jnp.sum(st.loss(g, d))  # noqa: E731  (the per-joint surrogate J, summed)
    val, grad = jax.jit(jax.value_and_grad(loss))(g0, sc)
    v = jnp.asarray(np.random.default_rng(0).normal(size=g0.shape))
    eps = 1e-4
    fd = (loss(g0 + eps * v, sc) - loss(g0 - eps * v, sc)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(grad * v)), float(fd), rtol=0.02)
    # refinement from the defaults lowers the exact (non-surrogate) closed-loop J_e on its
    # check scenarios (sum of log J over the joints, what each step must lower)
    g1, before, after = tune.refine(st, g0, s, progress=False)
    assert np.sum(np.log(after)) < np.sum(np.log(before)) and np.mean(after) < np.mean(before)
    p1 = tune.stage_params(st, jnp.asarray(g1)[None])
    check = np.asarray(st.evaluate(p1, jax.random.fold_in(jax.random.PRNGKey(s.seed), 10 ** 6 + 2)))[0]
    np.testing.assert_allclose(check, after, rtol=1e-5)  # "after" is the exact score of what it returned


class _ToyPart(NamedTuple):
    x: jax.Array


class _ToyP(NamedTuple):  # one part of one leaf, as a controller's params
    law: _ToyPart


def _toy(x):
    return _ToyP(_ToyPart(x))


def test_select_scores_the_assembled_set_as_a_whole():
    """Two coupled 'joints': each joint's J is good only when both share a gain value.
    Per joint the best members disagree, so their assembly is bad as a whole; select
    must notice and return a set that is no worse than the start on either joint."""
    P = _toy
    space = ga.Space(("x",), np.zeros((2, 1)), np.ones((2, 1)), np.array([False]))

    def evaluate(p):  # x: (m, 2); J_j = (x_j - target_j)^2 + 10 (x_0 - x_1)^2 + 0.01
        x = np.asarray(p.law.x)
        c = 10.0 * (x[:, 0] - x[:, 1]) ** 2
        return np.stack([(x[:, 0] - 0.2) ** 2 + c, (x[:, 1] - 0.8) ** 2 + c], 1) + 0.01

    st = tune.Stage("toy", space, P(np.zeros(2)), None, evaluate, None, None)
    # member A is good for joint 0 only at x=(0.2, 0.2), member B for joint 1 at (0.8, 0.8)
    genes = np.array([[[0.2], [0.2]], [[0.8], [0.8]], [[0.5], [0.5]]])
    res = tune.GAResult(genes, evaluate(P(genes[..., 0])), np.zeros((1, 2)), genes[:1], 1, 0.0, 0.0)
    start = np.array([[0.5], [0.5]])
    out = tune.select(st, res, top=3, hall=1, start_genes=start)
    J_out = evaluate(P(out[None, :, 0]))[0]
    J_start = evaluate(P(start[None, :, 0]))[0]
    naive = np.array([[0.2], [0.8]])  # what a per-joint pick alone would assemble
    assert np.all(evaluate(P(naive[None, :, 0]))[0] > J_start)  # the trap is real
    assert np.all(J_out <= J_start + 1e-12)
    np.testing.assert_allclose(out, start)  # here only the start is no worse on both joints


def test_select_skips_infeasible_candidates_but_scores_the_start_as_it_is():
    P = _toy
    space = ga.Space(("x",), np.zeros((1, 1)), np.ones((1, 1)), np.array([False]))

    def evaluate(p):
        return (np.asarray(p.law.x) - 0.2) ** 2 + 1e-3

    st = tune.Stage("toy", space, P(np.zeros(1)), None, evaluate, None, None,
                      feasible=lambda p: np.asarray(p.law.x) >= 0.22)
    genes = np.array([[[0.2]], [[0.25]], [[0.9]]])  # best J but infeasible, feasible, poor
    res = tune.GAResult(genes, evaluate(P(genes[..., 0])), np.zeros((1, 1)), genes[:1], 1, 0.0, 0.0)
    out = tune.select(st, res, top=3, hall=1, start_genes=np.array([[0.1]]))  # start infeasible
    np.testing.assert_allclose(out, [[0.25]])
    out = tune.select(st, res, top=3, hall=1, start_genes=np.array([[0.21]]))  # start beats 0.25
    np.testing.assert_allclose(out, [[0.21]])


class _GuardLaw(NamedTuple):
    beta1: jax.Array
    kp: jax.Array


class _GuardP(NamedTuple):  # a params pytree of one part, as the controllers' are
    law: _GuardLaw


def test_guard_never_returns_worse_than_the_start_on_any_joint():
    start = _GuardP(_GuardLaw(jnp.array([1.0, 1.0, 1.0]), jnp.array([5.0, 5.0, 5.0])))
    tuned = _GuardP(_GuardLaw(jnp.array([2.0, 9.0, 2.0]), jnp.array([5.0, 5.0, 5.0])))

    def evaluate(p):  # J_e per joint: beta1 = 2 helps every joint, 9 ruins joint 1
        b = np.asarray(p.law.beta1)
        return np.where(b == 9.0, 100.0, np.where(b == 2.0, 0.5, 1.0))

    g = tune.guard(evaluate, start, {"tuned": tuned}, mix_fields=("beta1",))
    np.testing.assert_allclose(g.params.law.beta1, [2.0, 1.0, 2.0])
    assert "joints [1, 3]" in g.label and np.all(g.J_kept <= g.J_start)
    # helping everywhere: kept as it is; hurting everywhere: the start
    g = tune.guard(evaluate, start, {"tuned": cbase.replace(tuned, beta1=jnp.array([2.0, 2.0, 2.0]))}, ("beta1",))
    assert g.label == "tuned" and np.all(np.asarray(g.params.law.beta1) == 2.0)
    g = tune.guard(evaluate, start, {"tuned": cbase.replace(tuned, beta1=jnp.array([9.0, 9.0, 9.0]))}, ("beta1",))
    assert g.label == "start"
    assert g.refused["tuned"] == "validation J_e worse on joint 1 +9900.0 %, joint 2 +9900.0 %, joint 3 +9900.0 %"

    def coupled(p):  # joints coupled: a mix that helps each joint alone hurts joint 0 as a whole
        b = np.asarray(p.law.beta1)
        mixed = (b[:, 0] != b[:, 1])[:, None]
        return np.where(mixed, np.array([3.0, 0.5, 1.0]), np.where(b == 2.0, 0.5, np.where(b == 9.0, 100.0, 1.0)))

    g = tune.guard(coupled, start, {"tuned": tuned}, ("beta1",))
    assert g.label == "start" and np.all(g.J_kept <= g.J_start)


def test_guard_scenarios_refuse_a_set_better_on_the_draws_but_worse_on_a_named_scenario():
    start = _GuardP(_GuardLaw(jnp.array([1.0, 1.0, 1.0]), jnp.array([5.0, 5.0, 5.0])))
    tuned = _GuardP(_GuardLaw(jnp.array([2.0, 2.0, 2.0]), jnp.array([5.0, 5.0, 5.0])))

    def evaluate(p):  # the validation draws: beta1 = 2 helps every joint
        return np.where(np.asarray(p.law.beta1) == 2.0, 0.5, 1.0)

    def checks(p):  # (P, C=2, nj): on the second named scenario beta1 = 2 hurts joint 2
        b = np.asarray(p.law.beta1)
        second = np.where(b == 2.0, 0.9, 1.0)
        second[:, 1] = np.where(b[:, 1] == 2.0, 1.5, 1.0)
        return np.stack([np.where(b == 2.0, 0.8, 1.0), second], 1)

    assert tune.guard(evaluate, start, {"tuned": tuned}).label == "tuned"  # without checks: kept whole
    g = tune.guard(evaluate, start, {"tuned": tuned}, ("beta1",), checks=checks)
    np.testing.assert_allclose(g.params.law.beta1, [2.0, 1.0, 2.0])  # the mix leaves joint 2 at the start
    assert "joints [1, 3]" in g.label
    assert np.all(g.checks[g.label] <= g.checks["start"]) and g.checks["start"].shape == (2, 3)
    g = tune.guard(evaluate, start, {"tuned": tuned}, checks=checks)  # no mixing: the start
    assert g.label == "start"
    with pytest.raises(cfglib.ConfigError, match="'tune.guard_scenarios' names unknown scenario 'nope'"):
        tune.settings_from_config(cfglib.load_config(overrides=['tune.guard_scenarios=["square", "nope"]']))


def test_named_rows_bound_each_joint_and_each_rows_mean():
    start = _GuardP(_GuardLaw(jnp.array([1.0, 1.0, 1.0]), jnp.array([5.0, 5.0, 5.0])))

    def evaluate(p):  # the draws: every beta1 != 1 helps every joint
        return np.where(np.asarray(p.law.beta1) == 1.0, 1.0, 0.5)

    def checks(p):  # (P, 1, nj): beta1 = 2 helps joints 1, 3 and costs joint 2 3 %; 3 costs it 8 %;
        b = np.asarray(p.law.beta1)  # 4 costs every joint 4 % (the mean is worse)
        c = np.ones_like(b)
        c = np.where(b == 2.0, np.array([0.8, 1.03, 0.8]), c)
        c = np.where(b == 3.0, np.array([0.8, 1.08, 0.8]), c)
        c = np.where(b == 4.0, 1.04, c)
        return c[:, None, :]

    def one(v):
        return cbase.replace(start, beta1=jnp.full(3, v))

    why = {(2.0, 0.0): "check 0: joint 2 +3.0 % (more than 0%)", (3.0, 0.05): "check 0: joint 2 +8.0 % (more than 5%)",
           (4.0, 0.05): "check 0: mean over joints +4.0 %"}
    for v, rise, kept in [(2.0, 0.05, True), (2.0, 0.0, False), (3.0, 0.05, False), (4.0, 0.05, False)]:
        g = tune.guard(evaluate, start, {"tuned": one(v)}, checks=checks, rise_max=rise)
        assert (g.label == "tuned") == kept, (v, rise)
        assert g.refused["start"] is None and g.refused["tuned"] == why.get((v, rise)), (v, rise)
    # the validation draws under tune.val_rise_max: the same rule on their J_e (strict at 0)
    vwhy = {(2.0, 0.0): "validation J_e worse on joint 2 +3.0 %",
            (3.0, 0.05): "validation J_e: joint 2 +8.0 % (more than 5%)",
            (4.0, 0.05): "validation J_e: mean over joints +4.0 %"}
    for v, rise, kept in [(2.0, 0.05, True), (2.0, 0.0, False), (3.0, 0.05, False), (4.0, 0.05, False)]:
        g = tune.guard(lambda p: checks(p)[:, 0], start, {"tuned": one(v)}, val_rise=rise)
        assert (g.label == "tuned") == kept, (v, rise)
        assert g.refused["tuned"] == vwhy.get((v, rise)), (v, rise)
        J = checks(tune.api._one(one(v)))[:, 0]
        assert bool(selection.draws_pass(J, np.ones(3), rise)[0]) == kept, (v, rise)
    # a row `guarded` marks False is scored and reported but does not decide (the chattering rows)
    def with_chatter(p):  # a second row, worse by 50 % on every joint where beta1 != 1
        c = checks(p)
        return np.concatenate([c, np.where(np.asarray(p.law.beta1) == 1.0, 1.0, 1.5)[:, None, :]], 1)

    for held, kept in [((True, False), True), ((True, True), False)]:
        with_chatter.guarded, with_chatter.rows = np.array(held), (("sq", "J_e"), ("sq", "chattering"))
        g = tune.guard(evaluate, start, {"tuned": one(2.0)}, ("beta1",), checks=with_chatter, rise_max=0.05)
        assert (g.label == "tuned") == kept and list(g.check_guarded) == list(held)
        assert g.checks["tuned"].shape == (2, 3) and g.checks["tuned"][1, 0] == 1.5  # scored either way
        assert g.refused["tuned"] == (None if kept else "sq chattering: mean over joints +50.0 %, joint 1 +50.0 %, "
                                      "joint 2 +50.0 %, joint 3 +50.0 % (more than 5%)")
    # an extra set is scored beside the candidates (not mixed) and kept when it alone qualifies
    g = tune.guard(evaluate, start, {"tuned": one(3.0)}, ("beta1",), checks=checks, extra={"alt": one(2.0)},
                   rise_max=0.05)
    assert g.label == "alt" and set(g.table) == {"start", "tuned", "alt", "tuned on joints [1, 3], start elsewhere"}
    for bad in ("tune.guard_rise_max=1.0", "tune.guard_shrinks=[0.5, 1.0]", "tune.guard_pool=-1",
                "tune.guard_noise_seeds=0", "tune.restarts=0", "tune.val_rise_max=-0.1"):
        with pytest.raises(cfglib.ConfigError, match=bad.split("=")[0].replace(".", "\\.")):
            tune.settings_from_config(cfglib.load_config(overrides=[bad]))


def test_alternatives_are_distinct_qualified_sets_and_shrunk_picks():
    start, pick = np.zeros((2, 1)), np.ones((2, 1))
    other = np.full((2, 1), 0.3)
    pool = np.stack([pick, start, other, other, np.full((2, 1), 0.7)])
    score = np.array([-3.0, -2.0, -1.0, -1.0, np.inf])  # the last did not qualify on the draws
    alt = selection.alternatives(pool, score, start, pick, n=4, shrinks=(0.5, 0.1))
    assert list(alt) == ["validation rank 2", "pick shrunk to 0.5 of its step from the start",
                         "pick shrunk to 0.1 of its step from the start"]
    np.testing.assert_array_equal(alt["validation rank 2"], other)
    np.testing.assert_allclose(alt["pick shrunk to 0.1 of its step from the start"], 0.1)
    assert selection.alternatives(pool, score, start, start, n=0, shrinks=(0.5,)) == {}  # pick = start: none
    # the start come back from the search through float32 (3e-7 gene units off) is the start: not
    # shrunk, not listed beside it
    near = start + 3e-7
    assert selection.same_genes(near, start) and not selection.same_genes(start + 1e-4, start)
    assert selection.alternatives(pool, score, start, near, n=0, shrinks=(0.5,)) == {}
    alt = selection.alternatives(np.stack([pick, near, other]), np.array([-3.0, -2.0, -1.0]), start, pick, n=4)
    assert list(alt) == ["validation rank 2"]
    np.testing.assert_array_equal(alt["validation rank 2"], other)


def test_restart_seeds_and_checkpoints_are_distinct_and_the_first_is_the_plain_runs(tmp_path):
    from drsmc_jax.tune import api
    assert api.restart_seed(7, 0) == 7
    seeds = [api.restart_seed(s, r) for s in range(4) for r in range(1, 4)]
    assert len(set(seeds)) == len(seeds) and all(0 <= x < 2 ** 63 for x in seeds)
    assert api.restart_seed(3, 2) == api.restart_seed(3, 2)  # deterministic, so a restart resumes
    ck = tmp_path / "drsmc_law.ckpt.npz"
    assert api.restart_checkpoint(ck, 0) == ck and api.restart_checkpoint(None, 1) is None
    assert api.restart_checkpoint(ck, 1) == tmp_path / "drsmc_law.r2.ckpt.npz"


def test_boundary_layer_bound_makes_chattering_laws_infeasible(arm):
    cfg = cfglib.load_config(overrides=TINY)
    s = tune.settings_from_config(cfg)
    st = tune.law_stage(arm, cfg, "smc", s)
    b = st.base
    assert float(np.max(np.asarray(tune.boundary_layer_gain(b, arm.dt)))) <= s.bl_gain_max
    loud = cbase.replace(b, phi=b.law.phi.at[4].set(0.001))  # dt (k + xi/phi) = 5 on joint 5
    both = jax.tree_util.tree_map(lambda *x: jnp.stack(x), b, loud)
    ok = np.asarray(st.feasible(both))
    assert ok[0].all() and not ok[1, 4] and np.delete(ok[1], 4).all()
    # the validation score stays the plain closed loop (what a guard compares), finite here
    J = np.asarray(st.evaluate(both))
    assert np.all(np.isfinite(J))


def test_law_observer_holds_the_observer_gains_where_asked(arm):
    from drsmc_jax.actuator import ideal
    act = ideal(arm.rated_torque)  # any actuator model in the loop counts for "auto"
    betas = {"beta1", "beta2", "beta3"}

    def names(mode, controller="drsmc", actuator=None, bounds=None):
        cfg = cfglib.load_config(overrides=TINY + [f"tune.law_observer.{controller}={mode}"])
        st = tune.law_stage(arm, cfg, controller, tune.settings_from_config(cfg), actuator=actuator, bounds=bounds)
        return st, set(st.space.names)

    cfg = cfglib.load_config(overrides=TINY)
    table = set(cfg["tune"]["bounds"]["drsmc"])
    assert betas <= table
    assert names("cotune")[1] == table and names("cotune", actuator=act)[1] == table
    assert names("auto")[1] == table and names("auto", actuator=act)[1] == table - betas
    st, held = names("hold")
    assert held == table - betas and names("hold", "ladrc")[1] == {"kp", "kd"}
    # the shipped modes: DRSMC holds through an actuator model, LADRC always co-tunes
    s = tune.settings_from_config(cfg)
    assert s.holds_observer("drsmc", act) and not s.holds_observer("drsmc")
    assert not s.holds_observer("ladrc", act) and not s.holds_observer("pid", act)
    # whatever the genes, a held stage runs the start's observer and searches the law
    genes = jax.random.uniform(jax.random.PRNGKey(1), (3, arm.nj, len(st.space.names)))
    p = tune.stage_params(st, genes)
    for f in betas:
        np.testing.assert_array_equal(np.asarray(cbase.get(p, f)), np.broadcast_to(cbase.get(st.base, f), (3, arm.nj)))
    assert not np.allclose(np.asarray(cbase.get(p, "k"))[0], np.asarray(cbase.get(p, "k"))[1])
    # an explicit table (the pipeline's joint fine-tune) is searched as given
    assert betas <= names("hold", actuator=act, bounds=tune.joint_bounds(cfg, "drsmc"))[1]
    with pytest.raises(cfglib.ConfigError, match="tune\\.law_observer\\.drsmc"):
        tune.settings_from_config(cfglib.load_config(overrides=["tune.law_observer.drsmc=sometimes"]))


def test_resume_refuses_any_changed_setting_and_names_it(tmp_path, capsys):
    """A checkpoint resumes only the run that wrote it: objective weights, friction mode
    and start gains all change the result, so each refusal names what changed."""
    from train import tune_controller
    args = ["--controller", "pid", "--out", str(tmp_path), "--no-progress"] + sum(
        [["--set", s] for s in TINY + ["tune.generations=3"]], [])
    assert tune_controller.main(args, stop_after=2)["stopped"]  # checkpoint_every=2 (TINY)
    base = tmp_path / "start.json"
    assert not (tmp_path / "pid.json").exists()  # stopped early: no gains written yet
    arm = cfglib.arm_from_config(cfglib.load_config())
    ctrl = controllers.make("pid", arm)
    p = cfglib.default_gains(cfglib.load_config(), ctrl, arm.nj, arm)
    from drsmc_jax.gains import save_gains
    save_gains(base, ctrl, cbase.replace(p, kp=p.law.kp * 1.5), arm.joint_names)
    for extra, named in ((["--set", "tune.law_weights.l2=100"], "config.tune.law_weights.l2"),
                         (["--set", "arm.friction=sign"], "config.arm.friction"),
                         (["--base", str(base)], "start.kp")):
        with pytest.raises(SystemExit):
            tune_controller.main(args + ["--resume"] + extra)
        err = capsys.readouterr().err
        assert "different settings" in err and named in err, (named, err)
    # unchanged settings (and a changed checkpoint interval, which changes no result) resume
    res = tune_controller.main(args + ["--resume", "--set", "tune.checkpoint_every=1"])
    assert not res.get("stopped") and (tmp_path / "pid.json").is_file()
