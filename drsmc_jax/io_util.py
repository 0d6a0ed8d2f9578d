"""Atomic file writes and strict JSON.

Atomic: a temp file in the target folder, then os.replace, so a crash or Ctrl-C never
leaves a half-written checkpoint, gains or weights file. The temporary is removed when
the write fails; one left by a process that was killed (SIGKILL, power loss) is removed
by the next write of the same target (`clear_stale_temps`). Files get the mode a plain
open() would give them (0666 less the umask), not mkstemp's 0600.

Strict JSON: `dumps_strict` / `write_json_atomic` never write NaN or Infinity (which
strict parsers reject): a non-finite float becomes null, and inside an object a sibling
"<key>_reason" says what it was (e.g. "never" for an infinite rise time).
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import re
import socket
import tempfile
import time
import zipfile
from typing import Any, Callable

import numpy as np

STALE_S = 600.0  # a temporary whose writer cannot be identified is stale after this long
REASON_SUFFIX = "_reason"
DEFAULT_REASONS = {"inf": "infinite", "-inf": "negative infinite", "nan": "not a number"}


# ------------------------------------------------------------------ modes, temporaries
def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-wide and racy)
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def default_file_mode() -> int:
    """The mode open(path, "w") gives a new file: 0666 less the umask."""
    return 0o666 & ~_umask()


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname().split(".")[0]) or "host"


def _temp_prefix(p: pathlib.Path) -> str:
    return f"{p.name}.{_host()}.{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return True
    return True


def clear_stale_temps(path, *, max_age_s: float = STALE_S) -> list[pathlib.Path]:
    """Remove temporaries of `path` ('<name>.*.tmp*' beside it) that no live writer owns.

    A temporary written by this module names its host and process id: on this host it is
    stale once that process is gone. Others (another host, or the older naming without
    them) are stale after max_age_s. Returns the removed paths.
    """
    p = pathlib.Path(path)
    if not p.parent.is_dir():
        return []
    ours = re.compile(rf"^{re.escape(p.name)}\.(?P<host>[A-Za-z0-9-]+)\.(?P<pid>\d+)\.[^.]+\.tmp")
    any_tmp = re.compile(rf"^{re.escape(p.name)}\.[^/]*\.tmp(\.[A-Za-z0-9]+)?$")
    host, now, removed = _host(), time.time(), []
    for q in p.parent.iterdir():
        if not any_tmp.match(q.name) or not q.is_file():
            continue
        m = ours.match(q.name)
        if m and m["host"] == host:
            stale = int(m["pid"]) != os.getpid() and not _pid_alive(int(m["pid"]))
        else:
            try:
                stale = now - q.stat().st_mtime > max_age_s
            except OSError:
                continue
        if stale:
            try:
                q.unlink()
                removed.append(q)
            except FileNotFoundError:
                pass
    return removed


def _write_atomic(path, suffix: str, write: Callable[[str], None]) -> pathlib.Path:
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    clear_stale_temps(p)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(p), suffix=suffix, dir=p.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


def save_npz_atomic(path, **arrays) -> pathlib.Path:
    return _write_atomic(path, ".tmp.npz", lambda tmp: np.savez(tmp, **arrays))


def load_npz(path):
    """np.load of an .npz archive, without pickles. A file that is no zip archive gets that
    reason, not numpy's pickle fallback ("contains pickled (object) data")."""
    if not zipfile.is_zipfile(path):
        raise ValueError("not an .npz (zip) archive")
    return np.load(path, allow_pickle=False)


def write_text_atomic(path, text: str) -> pathlib.Path:
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return _write_atomic(path, ".tmp", write)


# ------------------------------------------------------------------ strict JSON
def _kind(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if hasattr(v, "__array__") and not isinstance(v, (str, bytes, dict, list, tuple)):
        return np.asarray(v).tolist()  # jax arrays
    return v


def strict_json(obj: Any, reasons: dict | None = None) -> Any:
    """A copy of `obj` (dicts, lists, numbers, NumPy/JAX arrays) valid as strict JSON.

    Non-finite floats become None. Inside a dict, key k holding any gets a sibling
    "k_reason": the reason text (reasons["inf" | "-inf" | "nan"], defaults in
    DEFAULT_REASONS) for a scalar, or a list of the value's shape with None where finite.
    """
    rs = {**DEFAULT_REASONS, **(reasons or {})}

    def conv(v):  # -> (clean value, reason structure or None)
        v = _plain(v)
        if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
            return v, None
        if isinstance(v, float):
            return (v, None) if math.isfinite(v) else (None, rs[_kind(v)])
        if isinstance(v, dict):
            return conv_dict(v), None
        if isinstance(v, (list, tuple)):
            pairs = [conv(x) for x in v]
            why = [r for _, r in pairs]
            return [x for x, _ in pairs], (why if any(r is not None for r in why) else None)
        raise TypeError(f"strict_json: cannot write {type(v).__name__} {v!r} as JSON")

    def conv_dict(d):
        out = {}
        for k, v in d.items():
            if isinstance(k, (bool, int, np.integer)) and not isinstance(k, str):
                k = json.dumps(_plain(k))  # as json.dumps writes such keys
            if not isinstance(k, str):
                raise TypeError(f"strict_json: object key {k!r} is not a string")
            out[k], why = conv(v)
            if why is not None:
                rk = k + REASON_SUFFIX
                if rk in d:
                    raise ValueError(f"strict_json: field '{k}' is not finite but '{rk}' is taken")
                out[rk] = why
        return out

    return conv(obj)[0]


def restore_nonfinite(obj: Any, reasons: dict | None = None) -> Any:
    """The inverse of strict_json for reading back: null entries that a "<key>_reason"
    sibling explains become inf / -inf / nan again, and the reason keys go."""
    back = {"infinite": math.inf, "negative infinite": -math.inf, "not a number": math.nan, "never": math.inf,
            "undefined": math.nan}
    for kind, text in (reasons or {}).items():
        back[text] = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}[kind]

    def fill(v, why):
        if isinstance(why, list) and isinstance(v, list):
            return [fill(x, w) for x, w in zip(v, why)]
        if v is None and isinstance(why, str) and why in back:
            return back[why]
        return v

    def walk(v):
        if isinstance(v, list):
            return [walk(x) for x in v]
        if not isinstance(v, dict):
            return v
        out = {}
        for k, x in v.items():
            if k.endswith(REASON_SUFFIX) and k[: -len(REASON_SUFFIX)] in v:
                continue
            rk = k + REASON_SUFFIX
            out[k] = fill(walk(x), v[rk]) if rk in v else walk(x)
        return out

    return walk(obj)


def dumps_strict(obj: Any, *, reasons: dict | None = None, **kw) -> str:
    """json.dumps of strict_json(obj) with allow_nan=False (so nothing non-finite gets out)."""
    return json.dumps(strict_json(obj, reasons), allow_nan=False, **kw)


def write_json_atomic(path, obj: Any, *, reasons: dict | None = None, indent: int | None = 2) -> pathlib.Path:
    """Write strict JSON (dumps_strict) atomically, with a trailing newline."""
    return write_text_atomic(path, dumps_strict(obj, reasons=reasons, indent=indent) + "\n")


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not valid in strict JSON")


def no_duplicate_keys(pairs):
    """json object_pairs_hook refusing a key given twice (ValueError naming it)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate field {k!r}")
        out[k] = v
    return out


def _finite_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"number {s} does not fit a float64")
    return v


def loads_strict(text: str) -> Any:
    """json.loads that refuses NaN/Infinity, numbers beyond float64 and duplicate keys
    (ValueError naming them)."""
    return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float,
                      object_pairs_hook=no_duplicate_keys)
