"""CPD common
==========

Input checks and the BLAS thread limit shared by the CPD modules
(:mod:`.cpd`, :mod:`._cpd_estep`, :mod:`._cpd_kernel`).
"""
from __future__ import annotations

import math
import threading
from contextlib import contextmanager
from typing import Any, Iterator, Optional

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import InputError

_D = 3  # dimension of the points

# The CPD hot loop is many mid-sized, memory-bound BLAS calls; on a shared
# machine multi-threaded OpenBLAS made the E-step ~8x slower
# (docs/registration-cpd.md), so the CPD functions run BLAS single-threaded by
# default and restore the previous setting afterwards. If no OpenBLAS is found
# this is a no-op.
_BLAS_LOCK = threading.Lock()
_BLAS_STATE: dict[str, Any] = {"depth": 0, "limiter": None}


@contextmanager
def _blas_threads(n: Optional[int]) -> Iterator[None]:
    """Limit BLAS to ``n`` threads inside the block (None: leave as is).

    The E-step and M-step products are small; with several processes on two
    cores, multi-threaded BLAS was measured 8x slower than one thread.
    threadpoolctl's limit is process-wide, so it is taken under a lock and
    nested blocks keep the outermost limit.
    """
    if n is None:
        yield
        return
    with _BLAS_LOCK:
        if _BLAS_STATE["depth"] == 0:
            _BLAS_STATE["limiter"] = threadpool_limits(limits=int(n), user_api="blas")
        _BLAS_STATE["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["depth"] -= 1
            if _BLAS_STATE["depth"] == 0 and _BLAS_STATE.get("limiter") is not None:
                _BLAS_STATE["limiter"].restore_original_limits()
                _BLAS_STATE["limiter"] = None


def _as_points(name: str, a: Any) -> np.ndarray:
    """Validate a point set (array or Mesh) and return a float64 (n, 3) copy."""
    if hasattr(a, "vertices"):
        a = a.vertices
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot be read as an (n, 3) array of coordinates ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected an (n, 3) array of points in mm, got shape {arr.shape}")
    if arr.shape[0] < 1:
        raise InputError(f"{name}: the point set is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(arr), axis=1)))
        raise InputError(f"{name}: {bad} point(s) have NaN or infinite coordinates; clean the mesh first")
    return np.ascontiguousarray(arr)


def _check_real(name: str, v: Any, lo: float, hi: float = math.inf, lo_open: bool = True,
                hi_open: bool = True) -> float:
    """``v`` as a finite float within the given bounds, else InputError naming ``name``."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {v!r}") from None
    ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)
    if not ok:
        lo_s = "(" if lo_open else "["
        hi_s = ")" if hi_open else "]"
        raise InputError(f"{name} must be in {lo_s}{lo:g}, {hi:g}{hi_s}, got {v!r}")
    return x


def _check_int(name: str, v: Any, lo: int) -> int:
    """``v`` as an int >= ``lo`` (bools refused), else InputError naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
        raise InputError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)

