"""Atomic writes: a file or a directory appears whole under its final name, or not at all.

Every long job in rlaif may be SIGKILLed; what it writes goes through these
helpers, so a rerun finds either the previous version or the new one.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write_text", "atomic_write_bytes", "atomic_save_tensors", "atomic_dir"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same directory, fsynced, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_tensors(path: str | os.PathLike, tensors: dict) -> Path:
    """Save a ``{name: tensor}`` dict as safetensors at ``path``, atomically (no pickle on the way back)."""
    from safetensors.torch import save

    return atomic_write_bytes(path, save({k: v.detach().contiguous() for k, v in tensors.items()}))


def atomic_dir(target: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Write a directory through ``write(tmp)`` and swap it in, so a kill leaves the old one or the new one."""
    target = Path(target)
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write(tmp)
    old = target.with_name(target.name + ".old")
    if target.exists():
        shutil.rmtree(old, ignore_errors=True)
        target.rename(old)
    tmp.rename(target)
    shutil.rmtree(old, ignore_errors=True)
    return target
