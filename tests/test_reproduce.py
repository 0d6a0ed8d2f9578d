"""train.reproduce end to end on short horizons (tuning itself is tested in test_tuning):
the folder it writes, and that its tables are the numbers its own rollouts give."""
import argparse
import csv
import json

import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, evaluate
from drsmc_jax.gains import save_gains
from train import report, reproduce, simulate

SHORT = ["--set", "scenario.square.horizon_s=1.2", "--set", "scenario.disturbance.horizon_s=1.6",
         "--set", "scenario.disturbance_ff.horizon_s=1.6"]
CONVS = ("paper", "raw")


def test_reproduce_writes_the_folder_and_its_report_comes_from_the_run(tmp_path, cfg, arm, capsys):
    # default gains stand in for the tuned ones (--skip-tune reads <out>/tune/seed<s>/)
    for n in reproduce.NAMES:
        c = controllers.make(n, arm)
        save_gains(tmp_path / "tune" / "seed0" / f"{n}.json", c, cfglib.default_gains(cfg, c, arm.nj, arm),
                   arm.joint_names)
    res = reproduce.main(["--out", str(tmp_path), "--skip-tune", "--skip-actuator", "--seeds", "0",
                          "--noise-seeds", "1", "--mass-scales", "1.1", "--friction-scales", "1.0"] + SHORT)
    for f in ("metrics.json", "metrics.csv", "robust_cases.csv", "report.md", "gains/seed0/drsmc.json",
              "fig6_7_square_sim.png", "fig10_11_square_twin.png", "fig8_disturbance_sim.png",
              "fig12_13_disturbance_twin.png", "fig14_dist_freqs_sim.png", "fig14_dist_freqs_twin.png",
              "fig8_disturbance_ff_sim.png", "fig12_13_disturbance_ff_twin.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    # Table 1's DRSMC row equals a plain train.simulate run (same gains, noise seed 0, nominal plant),
    # in both error conventions (the paper's needs combine() to pass each law's reference through)
    m = simulate.main(["--controller", "drsmc", "--gains", str(tmp_path / "gains/seed0/drsmc.json"),
                       "--out", str(tmp_path / "sim")] + SHORT)
    for conv in CONVS:
        for k in ("rise_time", "settling_time", "overshoot", "ess"):
            np.testing.assert_allclose(res["table1"][conv]["sim_per_joint"]["drsmc"][k],
                                       evaluate.display_value(k, m[conv][k]), rtol=1e-7, atol=1e-12,
                                       err_msg=f"{conv} {k}")
    from drsmc_jax import io_util
    text = (tmp_path / "metrics.json").read_text()
    js = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c} in metrics.json"))
    js = io_util.restore_nonfinite(js)  # null + "<key>_reason" back to inf, as train.report reads it
    rep = (tmp_path / "report.md").read_text()
    assert js["meta"]["gains"]["0"]["drsmc"] == "gains/seed0/drsmc.json"  # relative to the folder
    assert set(js["conventions"]) == set(CONVS)
    for conv in CONVS:
        for table, key in (("table1", "ess"), ("table1", "overshoot"), ("table2", "M_a")):
            for where in ("sim", "twin"):
                assert report._fmt(js[table][conv][where]["drsmc"][key]) in rep, (conv, table, key, where)
        assert set(js["fig14"][conv]["sim"]) == {"0.0", "0.5", "1.0", "4.0"}
        for f, m in js["fig14"][conv]["sim"].items():  # the added error is e(with) - e(without) on M_a's window
            assert m["M_a_added"] > 0 and abs(m["M_a"] - m["M_a_no_dist"]) <= m["M_a_added"] + 1e-9, (conv, f, m)
        assert set(js["table2_ff"][conv]["sim"]) == set(js["table2_ff"][conv]["twin"]) == set(reproduce.NAMES)
        assert {"spread", "best_share"} <= set(js["robust"][conv]["disturbance"]["sim"])
    # the TD's lag behind the sine is in the raw error, not in e1; with feed-forward the laws use q_d itself
    t2 = {c: js["table2"][c]["sim"]["drsmc"]["M_a"] for c in CONVS}
    assert t2["paper"] < t2["raw"]
    assert report._fmt(js["table2_ff"]["raw"]["sim"]["drsmc"]["M_a"]) in rep
    assert "with reference feed-forward" in rep and "errors: raw (q_d - true q)" in rep
    assert "M_a added by the disturbance" in rep and "The same case with no disturbance" in rep
    # disturbance-free twin and sim differ (the twin is another plant with other drives)
    assert js["table1"]["paper"]["twin"]["pid"]["ess"] != js["table1"]["paper"]["sim"]["pid"]["ess"]
    cl = report.claims(js)
    assert len(cl) >= 30 and all(c["evidence"] and c["where"] in ("sim", "twin") for c in cl)
    assert f"Claims supported: {sum(c['supported'] for c in cl)} of {len(cl)}" in rep
    xl = report.extra_claims(js)  # listed apart, not counted
    assert [c["claim"] for c in xl] == [f"DRSMC's M_a below PID's with reference feed-forward (raw convention, {w})"
                                        for w in ("simulation", "hardware twin")]
    assert not {c["claim"] for c in xl} & {c["claim"] for c in cl} and xl[0]["claim"] in rep
    # robustness cases: plants 1.0 and 1.1 (the nominal is always added) x 4 controllers, once per convention
    rows = list(csv.DictReader(open(tmp_path / "robust_cases.csv")))
    for conv in CONVS:
        sim_sq = [r for r in rows if r["where"] == "sim" and r["scenario"] == "square" and r["convention"] == conv]
        assert len(sim_sq) == 8 and {r["mass_scale"] for r in sim_sq} == {"1.0", "1.1"}
    # python -m train.report rewrites the same report from metrics.json, byte for byte
    (tmp_path / "report.md").unlink()
    report.main([str(tmp_path)])
    assert (tmp_path / "report.md").read_bytes() == rep.encode()
    # and takes a hand-written notes.md in
    (tmp_path / "notes.md").write_text("The twin's M_a ordering flips because ...\n")
    report.main([str(tmp_path)])
    with_notes = (tmp_path / "report.md").read_text()
    assert with_notes.startswith(rep.rstrip("\n"))
    assert "## Notes on unsupported claims (written after the run)\n\nThe twin's M_a ordering flips" in with_notes
    # a run continued with --resume says its wall time is only this invocation's
    assert "Wall time: tuning" in rep
    js_r = json.loads(text)
    js_r["meta"]["resumed"] = True
    (tmp_path / "metrics.json").write_text(json.dumps(js_r))
    report.main([str(tmp_path)])
    assert "Wall time of this invocation, which resumed an earlier one" in (tmp_path / "report.md").read_text()


def test_reproduce_refuses_missing_gains_and_bad_lists(tmp_path, capsys, monkeypatch):
    # refused before the twin's log and network are made (minutes on a CPU)
    monkeypatch.setattr(reproduce, "actuation_net", lambda *a, **k: pytest.fail("made the network first"))
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(tmp_path), "--skip-tune", "--seeds", "0"])
    assert "--skip-tune but no gains" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(tmp_path), "--seeds", "zero"])
    assert "comma lists of numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no metrics.json"):
        report.main([str(tmp_path / "nothing")])


def test_a_resumed_run_keeps_its_network_without_the_log(tmp_path, monkeypatch):
    # a resumed copy of a run may come without the twin's excitation log (tools/device_reproduce.sh)
    net = tmp_path / "actuator" / "net.npz"
    net.parent.mkdir()
    net.write_bytes(b"trained")
    monkeypatch.setattr(reproduce.excitation, "collect", lambda *a, **k: pytest.fail("collected the log again"))
    monkeypatch.setattr(reproduce.train_actuator, "fit", lambda *a, **k: pytest.fail("trained the network again"))
    assert reproduce.actuation_net(argparse.Namespace(resume=True, actuator_runs=1), {}, tmp_path) == net
    assert net.read_bytes() == b"trained"


def test_a_variants_first_programs_compile_ahead_unless_done(tmp_path, monkeypatch):
    from drsmc_jax.tune import api
    seen = []
    monkeypatch.setattr(api, "ahead_tasks", lambda arm, cfg, c, s, base, **k: seen.append((c, cfg["tune"]["seed"],
                                                                                            k["actuator"])) or ["T"])
    monkeypatch.setattr(api, "compile_ahead", lambda tasks: [f"thread {t}" for t in tasks])
    cfg = cfglib.load_config()
    arm = cfglib.arm_from_config(cfg)
    args = argparse.Namespace(seed_list=[3, 4], skip_tune=False, resume=False)
    assert reproduce.first_ahead(args, cfg, arm, None, "NET", tmp_path / "tune_net") == ["thread T"]
    assert seen == [(reproduce.NAMES[0], 3, "NET")]  # the first seed's first controller, through the network
    done = tmp_path / "tune_net" / "seed3" / f"{reproduce.NAMES[0]}.json"
    done.parent.mkdir(parents=True)
    done.write_text("{}")
    args.resume = True  # its pipeline finished before: nothing to compile ahead
    assert reproduce.first_ahead(args, cfg, arm, None, "NET", tmp_path / "tune_net") == []
    # the network variant's: every controller but those done
    assert reproduce.first_ahead(args, cfg, arm, None, "NET", tmp_path / "tune_net", names=reproduce.NAMES) == \
        ["thread T"] * (len(reproduce.NAMES) - 1)
    assert [c for c, *_ in seen[1:]] == list(reproduce.NAMES[1:])
    seen[1:] = []
    args.resume, args.skip_tune = False, True
    assert reproduce.first_ahead(args, cfg, arm, None, "NET", tmp_path / "tune_net") == [] and len(seen) == 1


def test_seeds_tune_in_threads_with_their_lines_labelled(tmp_path, monkeypatch, capsys):
    """Where seed batching applies (reproduce.merges_seeds) each tuning seed's pipelines run in a
    thread of their own, all at once, each printed line labelled with its seed; a seed that
    fails stops the run with its own error. Elsewhere the seeds go one after the other."""
    import sys
    import threading
    inside, lock, both = [], threading.Lock(), threading.Barrier(2, timeout=30)

    def fake(args, cfg, arm, sharding, seed, out, actuator=None, actuator_id="", ahead=True):
        with lock:
            inside.append((seed, threading.current_thread() is threading.main_thread(), ahead))
        if args.concurrent:
            both.wait()  # both seeds are tuning at once
        print(f"tuning {out.name}\npart", end="")
        print(" two")
        if seed == 9:
            reproduce.fail("seed 9 is bad")
        return {"seed": seed}

    monkeypatch.setattr(reproduce, "tune_seed", fake)
    monkeypatch.setattr(reproduce, "MERGE_SEEDS", True)
    args = argparse.Namespace(seed_list=[0, 1], skip_tune=False, concurrent=True)
    assert reproduce.tune_seeds(args, {}, None, None, tmp_path) == {0: {"seed": 0}, 1: {"seed": 1}}
    lines = capsys.readouterr().out.splitlines()
    for s in (0, 1):
        assert f"[seed {s}] tuning seed{s}" in lines and lines.count(f"[seed {s}] part two") == 1
    # only the first seed's pipelines compile ahead: the programs are shared
    assert sorted(inside) == [(0, False, True), (1, False, False)] and not isinstance(sys.stdout, reproduce._Labelled)
    assert lines[-1].startswith("seed batching: seeds [0, 1] tuned in threads; 0 of 0 kernel launches")
    args.seed_list = [0, 9]
    with pytest.raises(SystemExit):
        reproduce.tune_seeds(args, {}, None, None, tmp_path)
    assert "seed 9 is bad" in capsys.readouterr().err
    monkeypatch.setattr(reproduce, "MERGE_SEEDS", "auto")  # the CPU: one after the other, here
    inside.clear()
    args.seed_list, args.concurrent = [0, 1], False
    assert reproduce.tune_seeds(args, {}, None, None, tmp_path) == {0: {"seed": 0}, 1: {"seed": 1}}
    assert inside == [(0, True, True), (1, True, True)] and "[seed" not in capsys.readouterr().out


def test_experiments_ahead_runs_every_batch_the_experiments_run(monkeypatch, cfg, arm):
    """warm_experiments runs each of experiments()'s batches once (same place, scenario and
    cases) on the gains it is given, through the Evaluator experiments() then reuses."""
    import threading

    class Stop(Exception):
        pass

    calls = {"warm": [], "exp": []}
    lock = threading.Lock()

    class Ev:
        phase = "warm"

        def run(self, where, name, cases, gains, plants):
            with lock:
                calls[self.phase].append((where, name, len(cases), tuple(sorted(gains))))
            if self.phase == "exp":
                raise Stop

    args = argparse.Namespace(seed_list=[0, 1], noise_seeds=2, mass_list=[0.9, 1.0], fric_list=[1.0])
    gains = {"sim": {0: "g0", 1: "g1"}, "twin": {0: "t0", 1: "t1"}}
    ev = Ev()
    reproduce.warm_experiments(args, cfg, arm, ev, gains).join(timeout=60)
    ev.phase = "exp"
    with pytest.raises(Stop):
        reproduce.experiments(args, cfg, arm, gains, None, ev)
    assert sorted(calls["warm"]) == sorted(calls["exp"]) and len(calls["warm"]) >= 4
    assert {(w, n) for w, n, *_ in calls["warm"]} >= {("sim", "square"), ("twin", "square"), ("sim", "disturbance"),
                                                         ("twin", "disturbance")}


def test_on_a_gpu_the_network_is_made_beside_the_ideal_tunes(tmp_path, monkeypatch):
    """Where pipelines compile ahead, the twin's log and the network (only the network variant
    needs them) are made in a thread while the ideal variant tunes; the network variant waits
    for them. Elsewhere they come first."""
    import threading
    from drsmc_jax import tune as tune_mod

    class Stop(Exception):
        pass

    ideal_running, order = threading.Event(), []

    def fake_net(args, cfg, out):
        if beside[0]:
            assert ideal_running.wait(30), "the network waited for the ideal tunes"
        order.append(("net", threading.current_thread() is threading.main_thread()))
        return tmp_path / "net.npz"

    def fake_tunes(args, cfg, arm, sharding, folder, act=None, act_id=""):
        order.append(("tune", folder.name, act))
        if folder.name == "tune":
            ideal_running.set()
        return {s: {} for s in args.seed_list}

    monkeypatch.setattr(reproduce, "actuation_net", fake_net)
    monkeypatch.setattr(reproduce.tuning_cli, "load_actuator", lambda path, arm: ("NET", "id"))
    monkeypatch.setattr(reproduce, "first_ahead", lambda *a, **k: [])
    monkeypatch.setattr(reproduce, "tune_seeds", fake_tunes)
    monkeypatch.setattr(reproduce, "load_all", lambda arm, paths: {})
    monkeypatch.setattr(reproduce, "experiments", lambda *a, **k: (_ for _ in ()).throw(Stop()))
    monkeypatch.setattr(reproduce, "EXPERIMENTS_AHEAD", False)
    for on in (True, False):
        beside = [on]
        order.clear()
        ideal_running.clear()
        monkeypatch.setattr(tune_mod, "compiles_ahead", lambda: on)
        monkeypatch.setattr(reproduce, "merges_seeds", lambda args: False)
        with pytest.raises(Stop):
            reproduce.main(["--out", str(tmp_path / str(on)), "--seeds", "0"])
        if on:
            assert order == [("tune", "tune", None), ("net", False), ("tune", "tune_net", "NET")]
        else:
            assert order == [("net", True), ("tune", "tune", None), ("tune", "tune_net", "NET")]


def test_fig4_runs_beside_the_experiments_with_its_lines_labelled(capsys):
    """The transfer runs in a thread while the main thread goes on (TRANSFER_BESIDE): its lines
    carry its label, its result and seconds come back, its error is raised to the caller, and
    sys.stdout is put back, also when the main thread fails first."""
    import sys
    import threading
    started, go = threading.Event(), threading.Event()

    def job(x):
        started.set()
        assert go.wait(30)
        print(f"table\nrow {x}")
        if x == "bad":
            raise ValueError("transfer failed")
        return x * 2

    saved = sys.stdout
    with reproduce._labelled_stdout() as out:
        done = reproduce._beside_or_now(True, out, "transfer", job, "ab")
        assert started.wait(30)  # running while this thread goes on
        print("experiments line")
        go.set()
        (value, secs) = done()
    assert value == "abab" and secs >= 0 and sys.stdout is saved
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["experiments line", "[transfer] table", "[transfer] row ab"]
    with reproduce._labelled_stdout() as out:
        failed = reproduce._beside_or_now(True, out, "transfer", job, "bad")
        with pytest.raises(ValueError, match="transfer failed"):
            failed()
    assert capsys.readouterr().out.splitlines() == ["[transfer] table", "[transfer] row bad"]
    with pytest.raises(RuntimeError):
        with reproduce._labelled_stdout() as out:
            raise RuntimeError("experiments failed")
    assert sys.stdout is saved
    go.clear()
    go.set()
    with reproduce._labelled_stdout() as out:  # not beside: run when asked for, unlabelled
        started.clear()
        later = reproduce._beside_or_now(False, out, "transfer", job, "c")
        assert not started.is_set()
        assert later()[0] == "cc" and capsys.readouterr().out.splitlines() == ["table", "row c"]


def test_on_a_gpu_fig4_runs_while_the_experiments_run(tmp_path, monkeypatch):
    """main(): where pipelines compile ahead, the transfer (Fig. 4) starts in its own thread
    before the experiments end; elsewhere it waits for them."""
    import threading
    from drsmc_jax import tune as tune_mod

    class Stop(Exception):
        pass

    seen = []
    began = threading.Event()

    def fake_actuation(args, cfg, arm, settings, sharding, out, net, tuned):
        seen.append(("fig4", threading.current_thread() is threading.main_thread(), tuned))
        began.set()
        return {}

    def fake_experiments(*a, **k):
        seen.append(("experiments", began.wait(30 if on else 0.2)))
        raise Stop

    monkeypatch.setattr(reproduce, "actuation_net", lambda args, cfg, out: tmp_path / "net.npz")
    monkeypatch.setattr(reproduce.tuning_cli, "load_actuator", lambda path, arm: ("NET", "id"))
    monkeypatch.setattr(reproduce, "first_ahead", lambda *a, **k: [])
    loaded = []  # the ideal variant's gains load first, then the network's
    monkeypatch.setattr(reproduce, "tune_seeds", lambda args, cfg, arm, sh, folder, act=None, act_id="":
                        {s: {} for s in args.seed_list})
    monkeypatch.setattr(reproduce, "load_all", lambda arm, paths: loaded.append(1) or
                        {"drsmc": "tune" if len(loaded) % 2 else "tune_net"})
    monkeypatch.setattr(reproduce, "actuation", fake_actuation)
    monkeypatch.setattr(reproduce, "experiments", fake_experiments)
    monkeypatch.setattr(reproduce, "EXPERIMENTS_AHEAD", False)
    monkeypatch.setattr(reproduce, "merges_seeds", lambda args: False)
    for on in (True, False):
        seen.clear()
        began.clear()
        monkeypatch.setattr(tune_mod, "compiles_ahead", lambda: on)
        with pytest.raises(Stop):
            reproduce.main(["--out", str(tmp_path / str(on)), "--seeds", "0"])
        if on:
            assert sorted(seen, key=str) == [("experiments", True), ("fig4", False, {"ideal": "tune", "mlp": "tune_net"})]
        else:
            assert seen == [("experiments", False)]  # the experiments failed first: no Fig. 4


def test_the_experiments_warm_up_only_while_something_tunes(tmp_path, monkeypatch):
    """On a GPU warm_experiments overlaps the last variant's tunes; a resumed run whose every
    final gains file exists has nothing to overlap, and skips it."""
    from drsmc_jax import tune as tune_mod

    class Stop(Exception):
        pass

    warmed = []
    monkeypatch.setattr(reproduce, "actuation_net", lambda args, cfg, out: tmp_path / "net.npz")
    monkeypatch.setattr(reproduce.tuning_cli, "load_actuator", lambda path, arm: ("NET", "id"))
    monkeypatch.setattr(reproduce, "first_ahead", lambda *a, **k: [])
    monkeypatch.setattr(reproduce, "tune_seeds", lambda args, cfg, arm, sh, folder, act=None, act_id="":
                        {s: {} for s in args.seed_list})
    monkeypatch.setattr(reproduce, "load_all", lambda arm, paths: {"drsmc": None})
    monkeypatch.setattr(reproduce, "warm_experiments", lambda *a, **k: warmed.append(1) or threading_stub())
    monkeypatch.setattr(reproduce, "experiments", lambda *a, **k: (_ for _ in ()).throw(Stop()))
    monkeypatch.setattr(reproduce, "merges_seeds", lambda args: False)
    monkeypatch.setattr(tune_mod, "compiles_ahead", lambda: True)
    out = tmp_path / "run"
    for v in ("tune", "tune_net"):
        for s in (0, 1):
            for p in reproduce.gain_files(out / v / f"seed{s}").values():
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text("{}")
    last = out / "tune_net" / "seed1" / "drsmc.json"
    last.unlink()  # the network variant's last pipeline still to tune
    for finished, resume in ((False, True), (True, True), (True, False)):
        if finished:
            last.write_text("{}")
        warmed.clear()
        with pytest.raises(Stop):
            reproduce.main(["--out", str(out), "--seeds", "0,1"] + (["--resume"] if resume else []))
        assert warmed == ([] if finished and resume else [1]), (finished, resume)


def threading_stub():
    import threading
    t = threading.Thread(target=lambda: None)
    t.start()
    return t
