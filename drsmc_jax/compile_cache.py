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

The folder is kept under MAX_BYTES by `prune` when a command starts (the oldest written go
first), not by JAX's own size limit: that one takes a lock on the folder for every read and
write, gives up after 10 s, and each write lists the whole folder under it. In session 39's
reproduce on an H100 (16 threads compiling) the lock timed out five times: entries were not
written, and in the resumed call a read of the network guard's kernel failed, which then
compiled again for 143 s (benchmarks/reproduce_paper_h100_s39/).
"""
from __future__ import annotations

import contextlib
import os
import pathlib

ENV = "DRSMC_COMPILE_CACHE"
MAX_BYTES = 2 * 1024 ** 3  # the oldest written entries go beyond this (prune)
SUFFIX = "-cache"  # JAX's name for an entry's file (the others beside it: "-atime")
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
    prune(folder)
    return str(folder)


def prune(folder: str | os.PathLike, max_bytes: int | None = None) -> int:
    """Delete the oldest written entries of the cache `folder` until the rest hold at most
    `max_bytes` (default MAX_BYTES); returns how many went. An entry another process deletes
    or writes meanwhile is skipped: at worst that program compiles again."""
    max_bytes = MAX_BYTES if max_bytes is None else max_bytes
    entries = []
    for path in pathlib.Path(folder).glob(f"*{SUFFIX}"):
        try:
            st = path.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, path, st.st_size))
    total = sum(size for _, _, size in entries)
    removed = 0
    for _, path, size in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        for stale in (path, path.with_name(path.name[:-len(SUFFIX)] + "-atime")):
            with contextlib.suppress(OSError):
                stale.unlink()
        total -= size
        removed += 1
    return removed
