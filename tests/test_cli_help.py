"""Every entry point answers --help at once: before JAX, MuJoCo, NumPy or drsmc_jax load,
with `python -m train.<name>` in its usage line and every option's default shown."""
import argparse
import importlib
import pathlib
import subprocess
import sys
import time

import pytest

from drsmc_jax import controllers
from train import common

ROOT = pathlib.Path(__file__).resolve().parent.parent
ENTRY_POINTS = ("simulate", "bench", "reproduce", "report", "tune_eso", "tune_controller", "pipeline", "sweep",
                "transfer", "train_actuator", "collect_actuator_data", "compare_optimizers",
                "grad_check")
HEAVY = ("jax", "jaxlib", "mujoco", "numpy", "drsmc_jax")

# runs the module as `python -m` does, then lists what it had imported when --help exited
_PROBE = """
import runpy, sys
sys.argv = [{name!r}, "--help"]
try:
    runpy.run_module("train.{name}", run_name="__main__", alter_sys=True)
    code = "returned"
except SystemExit as exc:
    code = exc.code
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {heavy!r})
print("PROBE", repr(code), ",".join(heavy), file=sys.stderr)
"""


def _run(args):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60, cwd=ROOT)
    return r, time.perf_counter() - t0


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_help_is_fast_and_imports_nothing_heavy(name):
    r, wall = _run(["-m", f"train.{name}", "--help"])
    print(f"python -m train.{name} --help: {wall:.3f} s")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: python -m train.{name}"), r.stdout[:200]
    assert "(default:" in r.stdout
    assert wall < 5.0  # about 0.05 s on a laptop; the margin is for slow, loaded CI machines

    p, _ = _run(["-c", _PROBE.format(name=name, heavy=HEAVY)])
    line = [ln for ln in p.stderr.splitlines() if ln.startswith("PROBE ")]
    assert p.returncode == 0 and line, p.stderr
    _, code, heavy = line[-1].split(" ", 2)
    assert code == "0"
    assert heavy == "", f"train.{name} --help imported {heavy}"


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_every_option_shows_its_default(name):
    p = importlib.import_module(f"train.{name}").build_parser()
    opts = [a for a in p._actions if not isinstance(a, argparse._HelpAction)]
    assert opts and all(a.help for a in opts), [a.dest for a in opts if not a.help]
    assert p.format_help().count("(default:") == len(opts)
    assert p.prog == f"python -m train.{name}"


def test_controller_constant_matches_the_registry():
    assert common.CONTROLLERS == tuple(controllers.names())


@pytest.mark.parametrize("argv,want", [
    (["-h"], True), (["--help"], True), (["--he"], True), (["--h"], True), (["--controller", "pid", "-h"], True),
    ([], False), (["--helpx"], False), (["-"], False), (["--", "-h"], False), (["--set", "a.b=1"], False),
])
def test_help_requested(argv, want):
    assert common.help_requested(argv) is want
