"""drsmc-jax: DRSMC and its baselines for a 6-DOF arm, simulated and tuned in JAX/MJX."""
from drsmc_jax._xla import apply_cpu_flag as _apply_cpu_flag

_apply_cpu_flag()

import contextlib as _contextlib  # noqa: E402
import io as _io  # noqa: E402

with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: E402,F401  (its optional-Warp probe prints to stdout)

__version__ = "0.1.0"

from drsmc_jax.plant import Arm, PlantState, load_arm  # noqa: E402
from drsmc_jax import controllers  # noqa: E402
from drsmc_jax.loop import Scenario, Trace, rollout  # noqa: E402

__all__ = ["Arm", "PlantState", "load_arm", "controllers", "Scenario", "Trace", "rollout", "__version__"]
