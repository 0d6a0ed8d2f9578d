"""The entry points on tiny budgets, and clear errors for bad input."""
import json
import os

import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax.gains import save_gains
from train import simulate


def test_simulate_default_writes_plot_and_metrics(tmp_path, capsys):
    m = simulate.main(["--set", "scenario.square.horizon_s=0.6", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "rise_time" in out and "elfin_joint6" in out
    # both conventions, each labelled, the paper's first
    i_paper, i_raw = out.index("errors: paper convention (e1 = law's reference - measured angle, Eq. 15)"), \
        out.index("errors: raw (q_d - true q)")
    assert i_paper < i_raw
    assert (tmp_path / "pid_square_default.png").stat().st_size > 10_000
    text = (tmp_path / "pid_square_default.json").read_text()
    js = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert set(js) == {"paper", "raw", "units", "conventions", "provenance"} and js["units"]["rise_time"] == "s"
    prov = js["provenance"]
    assert prov["controller"] == "pid" and prov["gains"] == "config [gains.pid]" and prov["scenario"] == "square"
    assert prov["joint_names"][5] == "elfin_joint6" and prov["plant_backend"] in ("mjx", "fused")
    assert js["units"]["ess"] == "deg" and "chattering" in js["units"] and js["units"]["J_e"] == "1"
    assert out.count(" J_e [1]") == 2  # the tuner's objective in both tables
    for conv in ("paper", "raw"):
        assert len(js[conv]["rise_time"]) == 6 and not m[conv]["diverged"]
        assert len(js[conv]["J_e"]) == 6 and np.all(np.asarray(m[conv]["J_e"]) > 0)
        assert np.all(np.asarray(m[conv]["rise_time"]) < 0.5)  # every joint reached 90% of the 15 deg step


def test_simulate_disturbance_scenario_reports_table2(tmp_path, capsys):
    m = simulate.main(["--scenario", "disturbance", "--controller", "ladrc",
                       "--set", "scenario.disturbance.horizon_s=3.0", "--out", str(tmp_path)])
    for conv in ("paper", "raw"):
        assert {"M_p", "M_pp", "M_a"} <= set(m[conv])
        assert np.all(m[conv]["M_p"] >= m[conv]["M_a"])
    # the TD-based law's raw error holds the TD's lag behind the sine; e1 does not
    assert np.mean(m["paper"]["M_a"]) < np.mean(m["raw"]["M_a"])


def test_bad_config_and_gains_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        simulate.main(["--set", "arm.substeps=2"])
    assert "unknown config field 'arm.substeps'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        simulate.main(["--set", "arm.mjcf='/no/such/arm.xml'"])
    assert "arm model not found: '/no/such/arm.xml'" in capsys.readouterr().err
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"schema": "drsmc-gains/1", "controller": "pid", "params": {"kp": 1}}))
    with pytest.raises(SystemExit):
        simulate.main(["--gains", str(g)])
    assert "missing field(s) ['ki', 'kd', 'tf']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        simulate.main(["--scenario", "nope"])
    assert "unknown scenario 'nope'" in capsys.readouterr().err
    with pytest.raises(cfglib.ConfigError, match="config field 'arm.q0_deg' has 2 values"):
        cfg = cfglib.load_config(overrides=["arm.q0_deg=[1, 2]"])
        cfglib.q0_from_config(cfg, cfglib.arm_from_config(cfg))


def test_cpu_flag_is_set_before_jax_starts():
    assert "--xla_cpu_use_fusion_emitters=false" in os.environ.get("XLA_FLAGS", "")


def test_compare_all_four_track_the_square_wave(tmp_path, capsys):
    per = simulate.main(["--compare", "--set", "scenario.square.horizon_s=1.0", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "DRSMC" in out and "ess (e_ss) [deg]" in out
    assert out.index("errors: paper convention") < out.index("errors: raw (q_d - true q)")
    assert set(per) == {"paper", "raw"}
    for conv in ("paper", "raw"):
        assert set(per[conv]) == {"pid", "ladrc", "smc", "drsmc"}
        for name, m in per[conv].items():
            assert not m["diverged"], name
            assert np.all(np.isfinite(m["rise_time"])), name  # every joint reached 90% of the step
            assert np.all(np.isfinite(m["J_e"])) and np.all(m["J_e"] > 0), name
        assert np.mean(per[conv]["drsmc"]["ess"]) < np.mean(per[conv]["pid"]["ess"])
    assert (tmp_path / "compare_square_default.png").is_file()
    js = json.loads((tmp_path / "compare_square_default.json").read_text())
    assert set(js["paper"]) == set(js["raw"]) == {"pid", "ladrc", "smc", "drsmc"}
    assert js["units"]["settling_time"] == "s"


def test_compare_compiled_ahead_takes_gains_files_without_a_recompile(tmp_path, capsys):
    # pipeline --controller all compiles the comparison while the tunes run: the files' gains
    # must reach that program with the defaults' shapes (no second trace) and score the same
    cfg = cfglib.load_config(overrides=["scenario.square.horizon_s=0.2"])
    arm = cfglib.arm_from_config(cfg)
    prog, task = simulate.compare_ahead(cfg, arm, ["square"])["square"]
    _, ahead, _ = task()
    for c in prog.ctrls:
        save_gains(tmp_path / f"{c.name}.json", c, cfglib.default_gains(cfg, c, arm.nj, arm), arm.joint_names)
    per = simulate.compare(cfg, arm, "square", out=tmp_path, gains_dir=tmp_path, program=prog)
    assert prog.run._cache_size() == 1
    assert "(compiled ahead)" in capsys.readouterr().out
    for conv in ("paper", "raw"):
        for name in prog.names:
            for k, v in per[conv][name].items():
                np.testing.assert_array_equal(np.asarray(v), np.asarray(ahead[conv][name][k]), err_msg=f"{name} {k}")


def test_gains_files_of_two_tuning_runs_get_distinct_output_names(tmp_path):
    # every tuning run writes <out>/<controller>.json, so the stem alone would collide
    a, b = tmp_path / "seed0" / "drsmc.json", tmp_path / "seed1" / "drsmc.json"
    assert simulate._origin(a) == "seed0-drsmc"
    assert simulate._origin(b) == "seed1-drsmc"
    assert simulate._origin(tmp_path / "my gains" / "x.json") == "my_gains-x"
    assert simulate._origin(None) == "default"


def test_simulate_takes_the_controller_from_the_gains_file(tmp_path):
    # the tuners' "to inspect: python -m train.simulate --gains FILE" must run the file's law
    names = ("pid", "ladrc", "smc", "drsmc")
    f = tmp_path / "drsmc.json"
    f.write_text(json.dumps({"schema": "drsmc-gains/1", "controller": "drsmc", "params": {}}))
    assert simulate.controller_for(None, str(f), names) == "drsmc"
    assert simulate.controller_for("ladrc", str(f), names) == "ladrc"  # asked wins; load_gains refuses the file
    assert simulate.controller_for(None, None, names) == "pid"
    for text in ("{not json", json.dumps([1, 2]), json.dumps({"controller": "nope"}), json.dumps({"controller": 3})):
        f.write_text(text)
        assert simulate.controller_for(None, str(f), names) == "pid"  # then load_gains says what is wrong
    assert simulate.controller_for(None, str(tmp_path / "missing.json"), names) == "pid"
