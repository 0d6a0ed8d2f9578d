"""CPU backend setting applied before JAX starts.

XLA:CPU's fusion emitters make MJX about 1000x slower on jax >= 0.7
(measured: ~17.7 ms vs ~1.4 ms for one jitted mjx.step on the 6-DOF arm).
The flag only touches the CPU backend. jaxlib 0.11 no longer knows it (an
unknown XLA flag aborts the process), so it is set only for the jaxlib
releases measured to need and accept it. Set DRSMC_KEEP_XLA_FLAGS=1 to leave
XLA_FLAGS alone.
"""
from __future__ import annotations

import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
FLAG_RANGE = ((0, 7), (0, 11))  # jaxlib [0.7, 0.11): slow MJX without it, flag known


def _jaxlib_version() -> tuple[int, int] | None:
    from importlib import metadata
    try:
        parts = metadata.version("jaxlib").split(".")
        return int(parts[0]), int(parts[1])
    except (metadata.PackageNotFoundError, ValueError, IndexError):
        return None


def flag_applies(version: tuple[int, int] | None) -> bool:
    return version is not None and FLAG_RANGE[0] <= version < FLAG_RANGE[1]


def apply_cpu_flag() -> bool:
    """Add CPU_FLAG to XLA_FLAGS unless the user opted out. Returns True if set."""
    if os.environ.get("DRSMC_KEEP_XLA_FLAGS") == "1" or not flag_applies(_jaxlib_version()):
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return True
    if _backend_started():
        warnings.warn(
            "drsmc_jax was imported after JAX started its CPU backend, so "
            f"XLA_FLAGS={CPU_FLAG} could not be applied; MJX on the CPU may be "
            "~1000x slower. Import drsmc_jax before running any JAX computation.",
            RuntimeWarning, stacklevel=3)
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
    return True


def _backend_started() -> bool:
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(xb is not None and getattr(xb, "_backends", None))
