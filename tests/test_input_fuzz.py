"""Bad input is refused with the field named, nothing silent: malformed gains files,
configs and --set values (no rollouts are built), plus file modes, temporaries and
strict JSON of the writers."""
import copy
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, gains, io_util
from drsmc_jax.controllers import base as cbase
from drsmc_jax.gains import GainsError, load_gains, save_gains


@pytest.fixture(scope="module")
def good(tmp_path_factory, cfg, arm, pid):
    """A valid PID gains document (written by save_gains from the default gains)."""
    p = save_gains(tmp_path_factory.mktemp("g") / "pid.json", pid, cfglib.default_gains(cfg, pid, arm.nj, arm),
                   arm.joint_names, objective={"J": [1.0, float("inf")]})
    return json.loads(p.read_text())


def _set(path, value):
    def mod(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return mod


def _pop(*path):
    def mod(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node.pop(path[-1])
    return mod


NAMES6 = [f"j{i}" for i in range(6)]
# (id, change to the good document or raw text, regex naming the field, dtype of the run)
GAINS_CASES = [
    ("kp-string", _set(("params", "kp"), "800"), r"field 'params\.kp': got \"800\" \(a string\)", None),
    ("kp-bool", _set(("params", "kp"), True), r"field 'params\.kp': got true \(a boolean\)", None),
    ("kp-abc", _set(("params", "kp"), "abc"), r"field 'params\.kp'.*expected a number", None),
    ("kp-object", _set(("params", "kp"), {"a": 1}), r"field 'params\.kp': got \{.*\(an object\)", None),
    ("kp-nested", _set(("params", "kp"), [[1, 2, 3, 4, 5, 6]]), r"field 'params\.kp\[0\]'.*expected a number", None),
    ("kp-3-values", _set(("params", "kp"), [1, 2, 3]), r"field 'params\.kp': got 3 values, expected one per joint", None),
    ("kp-empty", _set(("params", "kp"), []), r"field 'params\.kp'", None),
    ("kp-string-item", _set(("params", "kp"), [1, 2, 3, 4, 5, "x"]), r"field 'params\.kp\[5\]'", None),
    ("kp-1e39-f32", _set(("params", "kp"), 1e39), r"field 'params\.kp'.*largest float32", np.float32),
    ("kp-1e-50-f32", _set(("params", "ki"), [1e-50] * 6), r"field 'params\.ki\[0\]'.*smallest normal float32", np.float32),
    ("kp-nan", _set(("params", "kp"), float("nan")), r"field 'params\.kp': got nan, expected a finite", None),
    ("kp-inf", _set(("params", "kd"), [1, 2, 3, 4, 5, float("inf")]), r"field 'params\.kd\[5\]': got inf", None),
    ("kp-1e400", '"kp": 1e400', r"field 'params\.kp': got inf", None),
    ("kp-huge-int", '"kp": 1' + "0" * 400, r"field 'params\.kp'.*beyond float64", None),
    ("kp-negative", _set(("params", "kp"), -1), r"field 'params'.*'kp' must be >= 0", None),
    ("params-list", _set(("params",), [1, 2]), r"field 'params': got \[1, 2\] \(a list\), expected an object", None),
    ("params-empty", _set(("params",), {}), r"field 'params'", None),
    ("params-missing-ki", _pop("params", "ki"), r"field 'params': missing field\(s\) \['ki'\]", None),
    ("params-unknown", _set(("params", "kq"), 1.0), r"field 'params': unknown field\(s\) \['kq'\]", None),
    ("params-bad-name", _set(("params", ""), 1.0), r"field 'params': parameter name ''", None),
    ("params-missing", _pop("params"), r"missing field 'params'", None),
    ("joints-string", _set(("joints",), "abcdef"), r"field 'joints': got \"abcdef\" \(a string\), expected a list", None),
    ("joints-int", _set(("joints",), 6), r"field 'joints': got 6 \(a number\)", None),
    ("joints-wrong-names", _set(("joints",), NAMES6), r"field 'joints\[0\]': got 'j0', expected 'elfin_joint1'", None),
    ("joints-swapped", lambda d: d["joints"].reverse(), r"field 'joints\[0\]': got 'elfin_joint6'", None),
    ("joints-repeated", _set(("joints",), ["a"] * 6), r"field 'joints'.*no name twice", None),
    ("joints-five", lambda d: d.update(joints=d["joints"][:5]), r"field 'joints': the file has 5 joints but the arm has 6", None),
    ("joints-number-item", _set(("joints",), [1, 2, 3, 4, 5, 6]), r"field 'joints\[0\]'.*expected a string", None),
    ("joints-missing", _pop("joints"), r"missing field 'joints'", None),
    ("unknown-top", _set(("extra",), 1), r"unknown field 'extra'", None),
    ("schema-version", _set(("schema",), "drsmc-gains/2"), r"field 'schema': got \"drsmc-gains/2\"", None),
    ("schema-missing", _pop("schema"), r"missing field 'schema'", None),
    ("controller-other", _set(("controller",), "drsmc"), r"field 'controller'.*for controller 'drsmc', not 'pid'", None),
    ("controller-int", _set(("controller",), 5), r"field 'controller': got 5", None),
    ("units-number", _set(("units", "kp"), 5), r"field 'units\.kp': got 5", None),
    ("meta-string", _set(("meta",), "x"), r"field 'meta': got \"x\"", None),
    ("objective-number", _set(("objective",), 3), r"field 'objective': got 3", None),
    ("top-level-list", lambda d: [d], r"field '\(top level\)'.*expected an object", None),
    ("duplicate-key", '"kp": [1, 2, 3, 4, 5, 6], "kp"', r"duplicate field 'kp'", None),
    ("not-json", "{not json", r"not valid JSON", None),
]


@pytest.mark.parametrize("change,match,dtype", [c[1:] for c in GAINS_CASES], ids=[c[0] for c in GAINS_CASES])
def test_malformed_gains_file_is_refused(tmp_path, good, arm, pid, change, match, dtype):
    if isinstance(change, str):  # raw text: splice into the serialised good document
        text = json.dumps(good)
        if change.startswith('"kp"'):
            i = text.index('"kp": [')
            j = text.index("]", i) + 1
            text = text[:i] + change + (": 1" if change.endswith('"kp"') else "") + text[j:]
        else:
            text = change
    else:
        d = copy.deepcopy(good)
        d = change(d) or d
        text = json.dumps(d)
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(GainsError, match=match):
        load_gains(p, pid, arm, dtype=dtype)


def test_gains_range_follows_the_run_dtype(tmp_path, good, arm, pid):
    d = copy.deepcopy(good)
    d["params"]["kp"] = 1e39
    p = tmp_path / "g.json"
    p.write_text(json.dumps(d))
    assert np.all(np.asarray(load_gains(p, pid, arm, dtype=np.float64).law.kp) == 1e39)
    with pytest.raises(GainsError, match="largest float32"):
        load_gains(p, pid, arm, dtype=np.float32)


def _defaults(cfg, ctrl, nj):
    """The config's default gains with r0 = "auto" replaced by a number (no nominal-model build)."""
    g = dict(cfg["gains"][ctrl.name])
    if isinstance(g.get("r0"), str):
        g["r0"] = 40.0
    return controllers.params_from_dict(ctrl, g, nj)


def test_names_are_checked_only_when_the_arm_is_given(tmp_path, good, arm, pid):
    d = copy.deepcopy(good)
    d["joints"] = NAMES6
    p = tmp_path / "g.json"
    p.write_text(json.dumps(d))
    load_gains(p, pid, arm.nj)  # a count alone cannot tell the names
    with pytest.raises(GainsError, match=r"field 'joints\[0\]'"):
        load_gains(p, pid, arm.nj, joint_names=arm.joint_names)
    with pytest.raises(GainsError, match=r"field 'joints\[0\]'"):
        load_gains(p, pid, arm)


def test_old_gains_file_without_kf_names_the_field(tmp_path, cfg, arm):
    ladrc = controllers.make("ladrc", arm)
    p = save_gains(tmp_path / "ladrc.json", ladrc, _defaults(cfg, ladrc, arm.nj), arm.joint_names)
    d = json.loads(p.read_text())
    d["params"].pop("kf")
    p.write_text(json.dumps(d))
    with pytest.raises(GainsError, match=r"missing field\(s\) \['kf'\]"):
        load_gains(p, ladrc, arm)


def test_save_refuses_what_load_would_refuse(tmp_path, arm, pid, pid_gains):
    bad = cbase.replace(pid_gains, kp=np.full(arm.nj, np.nan))
    with pytest.raises(GainsError, match=r"not writing .*field 'params\.kp\[0\]': got nan"):
        save_gains(tmp_path / "g.json", pid, bad, arm.joint_names)
    assert list(tmp_path.iterdir()) == []


def test_schema_is_published_and_matches_what_is_written(tmp_path, cfg, arm):
    import jsonschema
    schema = gains.json_schema()
    jsonschema.validators.validator_for(schema).check_schema(schema)
    assert schema["properties"]["schema"]["const"] == gains.SCHEMA
    for name in controllers.names():
        c = controllers.make(name, arm)
        p = save_gains(tmp_path / f"{name}.json", c, _defaults(cfg, c, arm.nj), arm.joint_names,
                       objective={"J": [float("inf")] * arm.nj})
        doc = json.loads(p.read_text(), parse_constant=lambda s: pytest.fail(f"non-strict JSON {s}"))
        jsonschema.validate(doc, schema)
        back = load_gains(p, c, arm)
        assert type(back) is c.params_type


# ------------------------------------------------------------------ configs
SET_CASES = [
    ("scenario.sqare.amp_deg=5", r"scenario\.sqare"),
    ("arm.n_substeps=1.5", r"'arm\.n_substeps': got 1\.5.*expected an integer"),
    ("arm.n_substeps=true", r"'arm\.n_substeps'.*expected an integer"),
    ("scenario.square.horizon_s=0", r"'scenario\.square\.horizon_s': got 0"),
    ("scenario.square.horizon_s=0.0001", r"'scenario\.square\.horizon_s'.*one control step"),
    ("scenario.disturbance.horizon_s=0.6", r"'scenario\.disturbance\.horizon_s'.*disturbance cycle"),
    ("scenario.square.t0=3.0", r"'scenario\.square\.horizon_s'.*t0 = 3\.0"),
    ("scenario.square.freq=0", r"'scenario\.square\.freq'"),
    ("scenario.square.form='sqaure'", r"'scenario\.square\.form': got 'sqaure'"),
    ("scenario.square.ref_ff=1", r"'scenario\.square\.ref_ff'"),
    ("scenario.square.t0=[0.0, 1.0]", r"'scenario\.square\.t0'.*one number"),
    ("scenario.new={amp_deg=5}", r"'scenario\.new\.horizon_s' is missing"),
    ("scenario.square=5", r"'scenario\.square': got 5"),
    ("tune.population=-4", r"'tune\.population': got -4.*>= 1"),
    ("tune.elite=1.0", r"'tune\.elite'.*expected an integer"),
    ("tune.checkpoint_every=0", r"'tune\.checkpoint_every'"),
    ("tune.crossover_fraction=1.5", r"'tune\.crossover_fraction'.*\[0, 1\]"),
    ("tune.horizon_s=0.0001", r"'tune\.horizon_s'"),
    ("tune.train.amp_deg=[1, 'x']", r"'tune\.train\.amp_deg\[1\]'"),
    ("tune.bounds.pid.kp.lo=abc", r"'tune\.bounds\.pid\.kp\.lo'"),
    ("tune.bounds.pid.kp={lo=1}", r"'tune\.bounds\.pid\.kp\.hi' is missing"),
    ("tune.bounds.pdi.kp={lo=1, hi=2}", r"tune\.bounds\.pdi"),
    ("gains.pid.kp='800'", r"'gains\.pid\.kp': got '800' \(a string\)"),
    ("gains.pid.kp=abc", r"'gains\.pid\.kp'"),
    ("gains.pid.kp=[1, 2, true]", r"'gains\.pid\.kp\[2\]'"),
    ("gains.pdi.kp=1", r"gains\.pdi"),
    ("gains.ladrc.r0='manual'", r"'gains\.ladrc\.r0'"),
    ("arm.dt=nan", r"'arm\.dt'.*finite"),
    ("arm.dt=0", r"'arm\.dt'.*> 0"),
    ("arm.fc1=[1, true]", r"'arm\.fc1\[1\]'"),
    ("arm.friction=3", r"'arm\.friction'.*a string"),
    ("sensor.delay_steps=-1", r"'sensor\.delay_steps'"),
    ("tune.population=1" + "0" * 30, r"'tune\.population'.*32 bits"),
    ("arm.dt=1" + "0" * 400, r"'arm\.dt'.*finite"),
    ("arm.substeps=2", r"unknown config field 'arm\.substeps'"),
    ("arm.dt", r"'arm\.dt' must look like"),
]


@pytest.mark.parametrize("item,match", SET_CASES, ids=[c[0][:40] for c in SET_CASES])
def test_bad_set_value_is_refused(item, match):
    with pytest.raises(cfglib.ConfigError, match=match):
        cfglib.load_config(overrides=[item])


FILE_CASES = [
    ("[scenario.custom]\namp_deg = 5.0\n", r"'scenario\.custom\.horizon_s' is missing"),
    ("[arm]\nn_substeps = 2.5\n", r"'arm\.n_substeps'"),
    ("[tune]\npopulation = 0\n", r"'tune\.population'"),
    ("[scenario.square]\nbogus = 1\n", r"scenario\.square\.bogus"),
    ("[tune.bounds.pid]\nkp = { lo = 1.0, hi = 2.0, lg = true }\n", r"tune\.bounds\.pid\.kp\.lg"),
    ("[sensor]\nnoise_std_deg = -1.0\n", r"'sensor\.noise_std_deg'"),
    ("[arm\n", r"not valid TOML"),
]


@pytest.mark.parametrize("text,match", FILE_CASES, ids=[f"file{i}" for i in range(len(FILE_CASES))])
def test_bad_config_file_is_refused(tmp_path, text, match):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(cfglib.ConfigError, match=match):
        cfglib.load_config(p)


def test_shipped_configs_and_new_scenarios_from_files_still_load(tmp_path):
    cfglib.load_config(cfglib.DEFAULT_CONFIG.parent / "paper.toml")
    p = tmp_path / "c.toml"
    p.write_text('[scenario.slow]\nhorizon_s = 4.0\nform = "sine"\namp_deg = [5.0, 6.0, 7.0, 8.0, 9.0, 10.0]\n')
    cfg = cfglib.load_config(p, ["scenario.slow.freq=0.25", "arm.n_substeps=2", "arm.dt=1e-3"])
    assert cfg["scenario"]["slow"]["freq"] == 0.25 and cfg["arm"]["n_substeps"] == 2


# ------------------------------------------------------------------ CLI level
def _bad_gains_file(tmp_path, good, mod):
    d = copy.deepcopy(good)
    mod(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    return str(p)


CLI_CASES = [
    pytest.param(lambda t, g: ["--set", "arm.n_substeps=1.5"], "'arm.n_substeps'", id="set-float-int"),
    pytest.param(lambda t, g: ["--set", "scenario.sqare.amp_deg=5"], "scenario.sqare", id="set-new-scenario"),
    pytest.param(lambda t, g: ["--set", "scenario.square.horizon_s=0"], "'scenario.square.horizon_s'",
                 id="set-zero-horizon"),
    pytest.param(lambda t, g: ["--gains", _bad_gains_file(t, g, _set(("params", "kp"), "abc"))], "'params.kp'",
                 id="gains-abc"),
    pytest.param(lambda t, g: ["--gains", _bad_gains_file(t, g, _pop("joints"))], "'joints'", id="gains-no-joints"),
    pytest.param(lambda t, g: ["--gains", _bad_gains_file(t, g, _set(("joints", 2), "elbow"))], "'joints[2]'",
                 id="gains-joint-name"),
    pytest.param(lambda t, g: ["--controller", "smc", "--gains", _bad_gains_file(t, g, lambda d: None)],
                 "the file is for controller 'pid', not 'smc'", id="gains-other-controller"),
]


@pytest.mark.parametrize("argv,field", CLI_CASES)
def test_simulate_cli_refuses(tmp_path, good, capsys, argv, field):
    from train import simulate
    with pytest.raises(SystemExit) as exc:
        simulate.main(argv(tmp_path, good) + ["--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and field in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_tune_cli_refuses_population_before_the_elite(tmp_path, capsys):
    from train import tune_controller
    with pytest.raises(SystemExit):
        tune_controller.main(["--controller", "pid", "--out", str(tmp_path), "--set", "tune.population=-4"])
    err = capsys.readouterr().err
    assert "'tune.population'" in err and "elite" not in err


# ------------------------------------------------------------------ files
@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


def test_written_files_get_the_normal_mode(tmp_path, umask, arm, pid, pid_gains):
    for m, want in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
        umask(m)
        g = save_gains(tmp_path / f"g{m}.json", pid, pid_gains, arm.joint_names)
        n = io_util.save_npz_atomic(tmp_path / f"c{m}.npz", a=np.arange(3))
        t = io_util.write_json_atomic(tmp_path / f"m{m}.json", {"a": 1})
        for p in (g, n, t):
            assert os.stat(p).st_mode & 0o777 == want, (p, oct(os.stat(p).st_mode))
    assert io_util.default_file_mode() == 0o664


def test_failed_write_leaves_no_temporary(tmp_path, monkeypatch):
    def boom(path, **kw):
        open(path, "wb").write(b"half")
        raise KeyboardInterrupt
    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        io_util.save_npz_atomic(tmp_path / "ckpt.npz", a=np.zeros(2))
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_are_cleared_on_the_next_write(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = io_util._host()
    d = tmp_path
    stale_dead = d / f"ckpt.npz.{host}.{dead.pid}.abc123.tmp.npz"  # killed writer on this host
    live = d / f"ckpt.npz.{host}.{os.getppid()}.def456.tmp.npz"  # a live writer: kept
    legacy_old = d / "ckpt.npz.q1w2e3r4.tmp.npz"  # old naming, an hour old: stale
    legacy_new = d / "ckpt.npz.z9x8c7v6.tmp.npz"  # old naming, just written: kept
    other = d / "other.npz.x1y2z3.tmp.npz"  # another target: not ours to touch
    for p in (stale_dead, live, legacy_old, legacy_new, other):
        p.write_bytes(b"x")
    hour_ago = time.time() - 3600
    os.utime(legacy_old, (hour_ago, hour_ago))
    os.utime(other, (hour_ago, hour_ago))
    io_util.save_npz_atomic(d / "ckpt.npz", a=np.zeros(2))
    left = sorted(p.name for p in d.iterdir())
    assert left == sorted(["ckpt.npz", live.name, legacy_new.name, other.name])
    assert io_util.clear_stale_temps(d / "ckpt.npz", max_age_s=0) == [d / legacy_new.name]


def test_strict_json_has_no_nan_or_infinity(tmp_path):
    doc = {"rise_time": np.array([0.1, np.inf]), "J": float("-inf"), "x": [[1.0, float("nan")]],
           "n": np.int64(3), "ok": np.float32(0.5), "flag": np.bool_(True), "nested": {"v": float("inf")}}
    text = io_util.dumps_strict(doc, reasons={"inf": "never"})
    back = json.loads(text, parse_constant=lambda s: pytest.fail(f"non-strict JSON constant {s}"))
    assert back["rise_time"] == [0.1, None] and back["rise_time_reason"] == [None, "never"]
    assert back["J"] is None and back["J_reason"] == "negative infinite"
    assert back["x"] == [[1.0, None]] and back["x_reason"] == [[None, "not a number"]]
    assert back["n"] == 3 and back["ok"] == 0.5 and back["flag"] is True
    assert back["nested"] == {"v": None, "v_reason": "never"}
    with pytest.raises(ValueError, match="'J_reason' is taken"):
        io_util.dumps_strict({"J": float("inf"), "J_reason": "x"})
    p = io_util.write_json_atomic(tmp_path / "m.json", doc)
    assert "Infinity" not in p.read_text() and "NaN" not in p.read_text()
    with pytest.raises(ValueError, match="NaN is not valid"):
        io_util.loads_strict('{"a": NaN}')
    with pytest.raises(ValueError, match="does not fit a float64"):
        io_util.loads_strict('{"a": 1e400}')


def test_gains_objective_inf_is_written_as_null_with_reason(tmp_path, arm, pid, pid_gains):
    p = save_gains(tmp_path / "g.json", pid, pid_gains, arm.joint_names,
                   objective={"name": "J_e", "per_joint": [1.0, float("inf")] + [1.0] * 4})
    doc = io_util.loads_strict(p.read_text())
    assert doc["objective"]["per_joint"][1] is None and doc["objective"]["per_joint_reason"][1] == "infeasible"
    load_gains(p, pid, arm)


def test_strict_json_round_trip_restores_non_finite_values():
    from drsmc_jax import io_util
    obj = {"t_s": [0.1, float("inf"), 0.3], "best": float("nan"), 7: {"x": -float("inf"), "y": 2}}
    text = io_util.dumps_strict(obj)
    assert "Infinity" not in text and "NaN" not in text
    back = io_util.restore_nonfinite(json.loads(text))
    assert back["t_s"][:1] == [0.1] and back["t_s"][1] == float("inf") and np.isnan(back["best"])
    assert back["7"] == {"x": -float("inf"), "y": 2} and set(back) == {"t_s", "best", "7"}
