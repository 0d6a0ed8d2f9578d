"""Tests run in float64 so blocks can be compared with NumPy/MuJoCo C references
to round-off; rollouts are compiled once per session and shared."""
import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "standard")

import os  # noqa: E402
import tempfile  # noqa: E402

from drsmc_jax import compile_cache  # noqa: E402

# One compilation cache for the run, shared by the pytest-xdist workers: the files build the
# same rollouts under their own closures, and a worker reads back what another compiled
# (DRSMC_COMPILE_CACHE=off: none; a folder: that one).
compile_cache.enable(os.path.join(tempfile.gettempdir(), f"drsmc-jax-tests-xla-{os.getuid()}"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import controllers  # noqa: E402


@pytest.fixture(scope="session")
def cfg():
    return cfglib.load_config()


@pytest.fixture(scope="session")
def arm(cfg):
    return cfglib.arm_from_config(cfg)


@pytest.fixture(scope="session")
def pid(arm):
    return controllers.make("pid", arm)


@pytest.fixture(scope="session")
def pid_gains(cfg, pid, arm):
    return cfglib.default_gains(cfg, pid, arm.nj, arm)


@pytest.fixture
def rng():
    # one fresh generator per test: its draws do not depend on which tests ran
    # before it in the same process (pytest-xdist splits the suite by file)
    return np.random.default_rng(1234)
