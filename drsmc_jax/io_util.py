"""Atomic file writes: a temp file in the target folder, then os.replace, so a crash
or Ctrl-C never leaves a half-written checkpoint, gains or weights file."""
from __future__ import annotations

import os
import pathlib
import tempfile

import numpy as np


def save_npz_atomic(path, **arrays) -> pathlib.Path:
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp.npz", dir=p.parent)
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p
