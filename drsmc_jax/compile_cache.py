"""JAX's persistent compilation cache for the project's commands.

A tuning pipeline rebuilds its scorers for every stage, restart and seed, and most of what
they compile is the same program again (the validation and guard rollouts, the excitation,
the next seed's stages). Keyed by the compiled program itself (JAX's cache: HLO, compile
options, device, jax version), a repeat is read back instead of compiled: a second tiny
DRSMC pipeline in one process took 61-68 s instead of 163 s on the 2-core CPU, 17 of its 19
compiles read back (2026-12-20, results in BENCHMARKS.md). Commands enable it at start
(train.common.entry); benchmarks, which time compiles, do not.

DRSMC_COMPILE_CACHE: a folder for the cache, or "off"; default ~/.cache/drsmc-jax/xla
($XDG_CACHE_HOME respected). JAX_COMPILATION_CACHE_DIR, if set, wins.

The commands keep every program, not only those over JAX's default 1 s of compile: a
pipeline also compiles about 240 small ones (eager array ops, the draws, the decode), which a
new process would compile again. A tiny DRSMC pipeline in a new process with the cache warm
(2-core CPU, 2026-12-20, two runs each): 12.0-14.4 s of compiles and reads with every program
kept, 17.7-19.5 s with the default; the first run wrote them at no visible cost (136.5 s
against 136.4). JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS, if set, wins.
"""
from __future__ import annotations

import importlib.util
import os
import pathlib

ENV = "DRSMC_COMPILE_CACHE"
MAX_BYTES = 2 * 1024 ** 3  # least recently used entries go beyond this (needs filelock)
OFF = ("off", "0", "none", "false")


def default_dir() -> pathlib.Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(root) / "drsmc-jax" / "xla"


def enable(default: str | os.PathLike | None = None, min_compile_secs: float | None = None) -> str | None:
    """Point JAX's persistent compilation cache at the folder DRSMC_COMPILE_CACHE names, else at
    `default` (else default_dir()), unless a folder is already set or the variable says off;
    with `min_compile_secs`, keep programs that took at least that long to compile (JAX's
    default: 1 s) unless JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise.
    Call before the first compile: JAX reads the setting once. Returns the folder in use, or None."""
    import jax
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    choice = os.environ.get(ENV, "").strip()
    if choice.lower() in OFF:
        return None
    folder = pathlib.Path(choice or default or default_dir()).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK):
            raise PermissionError(f"{folder} is not writable")
    except OSError as exc:  # a read-only home: compile as before, say why once
        print(f"note: no compilation cache ({exc}); set {ENV} to a writable folder or 'off'")
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if min_compile_secs is not None and "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    if importlib.util.find_spec("filelock") is not None:  # JAX's size limit locks the folder with it
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return str(folder)
