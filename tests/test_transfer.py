"""train.transfer's bookkeeping: which tunes it runs, resumes or keeps, and that gains tuned
elsewhere go straight to the comparison (the rollouts themselves are train.simulate's, tested
in test_reproduce)."""
import jax
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers
from drsmc_jax.gains import save_gains
from train import transfer, tuning_cli


def _stub(monkeypatch, calls, ran):
    """Every expensive step recorded instead of run."""
    monkeypatch.setattr(tuning_cli, "load_actuator", lambda net, arm: ("NET", "net-id"))
    monkeypatch.setattr(transfer.tune, "law_stage", lambda *a, **k: "STAGE")

    def run_stage(cfg, arm, settings, st, controller, tag, label, base, *, resume, **k):
        calls.append((tag, resume))
        return {"params": f"tuned-{tag}"}
    monkeypatch.setattr(tuning_cli, "run_stage", run_stage)

    def square_run(arm, plant, ctrl, params, actuator, cfg):
        ran.append((params, actuator))
        m = dict.fromkeys(("rise_time", "settling_time", "overshoot", "ess"), 0.1) | {"diverged": False}
        return m, {"q": np.zeros((2, arm.nj)), "q_ref": np.zeros((2, arm.nj)), "tau": np.zeros((2, arm.nj))}
    monkeypatch.setattr(transfer, "square_run", square_run)


def test_resume_keeps_a_finished_tune_and_starts_one_that_never_ran(tmp_path, cfg, arm, monkeypatch):
    calls, ran = [], []
    _stub(monkeypatch, calls, ran)
    c = controllers.make("drsmc", arm)
    g = cfglib.default_gains(cfg, c, arm.nj, arm)
    save_gains(tmp_path / "drsmc_ideal.json", c, g, arm.joint_names)  # the ideal tune had finished
    rows = transfer.run(cfg, arm, None, None, "drsmc", "net.npz", tmp_path, resume=True, progress=False)
    # the network's tune had written no checkpoint: it runs afresh, not as a resume
    assert calls == [("drsmc_mlp", False)]
    kept = [p for p, _ in ran if not isinstance(p, str)]  # the runs go in threads: any order
    assert len(kept) == 2
    for a, b in zip(jax.tree_util.tree_leaves(kept[0]), jax.tree_util.tree_leaves(g), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b))  # the kept file's gains
    assert sorted(p for p, _ in ran if isinstance(p, str)) == ["tuned-drsmc_mlp"] * 2
    assert ("tuned-drsmc_mlp", "NET") in ran
    assert set(rows) == {"ideal", "mlp"} and (tmp_path / "transfer.json").is_file()
    # with a checkpoint on disk the same tune resumes
    calls.clear()
    (tmp_path / "drsmc_mlp.ckpt.npz").write_bytes(b"")
    transfer.run(cfg, arm, None, None, "drsmc", "net.npz", tmp_path, resume=True, progress=False)
    assert calls == [("drsmc_mlp", True)]


def test_gains_tuned_elsewhere_are_compared_without_tuning(tmp_path, cfg, arm, monkeypatch):
    calls, ran = [], []
    _stub(monkeypatch, calls, ran)
    transfer.run(cfg, arm, None, None, "drsmc", "net.npz", tmp_path, tuned={"ideal": "A", "mlp": "B"})
    assert calls == []
    assert sorted(p for p, _ in ran) == ["A", "A", "B", "B"] and ("B", "NET") in ran and ("A", "NET") not in ran
