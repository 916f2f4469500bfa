"""Files
=====

Atomic writes and the one JSON encoder of every file the core writes
(strict JSON: NaN and infinities become null; numpy values become Python's).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Union

import numpy as np

from .errors import InputError

PathLike = Union[str, Path]
_CHUNK = 1 << 20


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values: dict keys as str, tuples and arrays as lists,
    numpy scalars as Python's, non-finite floats as None, paths as str."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def json_float(x: Any) -> Any:
    """One JSON number: None for None, NaN and infinities."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def to_json(d: Any, indent: Union[int, None] = 1) -> str:
    """Strict JSON text of ``d`` (see :func:`jsonable`) with a final newline."""
    return json.dumps(jsonable(d), indent=indent, allow_nan=False) + "\n"


def _umask() -> int:
    try:  # reading the umask without changing it (os.umask would race with threads)
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically.

    The bytes go to a temporary file in the same directory, are flushed to
    disk, then replace ``path`` in one ``os.replace``. On any failure the
    temporary file is removed and an existing ``path`` is left untouched.

    Raises
    ------
    InputError
        The file cannot be written (missing folder, permissions, disk full).
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode & 0o7777 if p.is_file() else 0o666 & ~_umask()
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as e:
        raise InputError(f"{p}: cannot write the file ({e.strerror}); check that the folder exists "
                         "and is writable") from e
    try:
        with os.fdopen(fd, "wb") as f:
            view = memoryview(data)
            for i in range(0, len(view), _CHUNK):
                f.write(view[i:i + _CHUNK])
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, p)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise InputError(f"{p}: writing failed ({e.strerror or e}); any previous version of the "
                             "file is unchanged") from e
        raise


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write_bytes`); no newline translation."""
    atomic_write_bytes(path, text.encode(encoding))
