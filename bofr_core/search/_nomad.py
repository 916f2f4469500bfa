"""NOMAD side of the search
=========================

What NOMAD is handed, built and validated in one place (NOMAD segfaults on a
bad parameter line): the settings check, the searched parameters, the NOMAD
parameter lines, the log-scaled unit box, and the black box that turns one
point into a registration and its criteria.
"""
from __future__ import annotations

import inspect
import math
import pickle
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np

from .. import criteria as _criteria
from ..errors import Cancelled, InputError
from ..mesh import Mesh
from ..progress import CancelToken
from ..proximity import SurfaceQuery
from ..registration.base import Parameter
from ..registration.methods import apply_bounds, get_method
from ._guard import EvaluationTimeout, guarded
from .records import CRITERIA_NAMES, RECORD_KEYS, SearchSettings

_MAX_BUDGET = 100_000
_MAX_BLOCK = 64
_MAX_WORKERS = 64


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(float(v))


def _search_parameters(registrar: Any, settings: SearchSettings) -> list[Parameter]:
    """The registrar's parameters with the settings' bounds applied (validated)."""
    params = list(getattr(registrar, "parameters", ()) or ())
    if not params:
        raise InputError(f"registrar {getattr(registrar, 'name', registrar)!r} has no searchable parameters")
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise InputError(f"registrar parameters have duplicate names: {names}")
    clash = set(RECORD_KEYS).intersection(names)
    if clash:
        raise InputError(f"registrar parameter names {sorted(clash)} clash with evaluation record keys")
    params = list(apply_bounds(params, settings.bounds))
    for p in params:
        if not (math.isfinite(p.lower) and math.isfinite(p.upper) and p.lower < p.upper):
            raise InputError(f"parameter {p.name}: bounds ({p.lower}, {p.upper}) are not finite and increasing")
    return params


def validate_settings(settings: SearchSettings) -> None:
    """Check every setting's type and range; raise :class:`InputError` naming the bad one."""
    s = settings
    get_method(s.method)
    if not _is_int(s.budget) or not (1 <= s.budget <= _MAX_BUDGET):
        raise InputError(f"search budget must be an integer in [1, {_MAX_BUDGET}], got {s.budget!r}")
    if not _is_int(s.seed) or not (0 <= s.seed <= 2**31 - 1):
        raise InputError(f"search seed must be an integer in [0, 2**31 - 1], got {s.seed!r}")
    if not _is_real(s.noise) or s.noise <= 0:
        raise InputError(f"scanner noise must be a positive number of mm, got {s.noise!r}")
    if not _is_int(s.workers) or not (1 <= s.workers <= _MAX_WORKERS):
        raise InputError(f"workers must be an integer in [1, {_MAX_WORKERS}], got {s.workers!r}")
    if not _is_int(s.block_size) or not (1 <= s.block_size <= _MAX_BLOCK):
        raise InputError(f"block_size must be an integer in [1, {_MAX_BLOCK}], got {s.block_size!r}")
    for name in ("elastic_limit", "warm_start", "model_search"):
        if not isinstance(getattr(s, name), (bool, np.bool_)):
            raise InputError(f"{name} must be True or False, got {getattr(s, name)!r}")
    if s.time_limit is not None and (not _is_real(s.time_limit) or s.time_limit <= 0):
        raise InputError(f"--time-limit must be a positive number of seconds, got {s.time_limit!r}")
    for name in ("eval_time_factor", "eval_time_floor"):
        if not _is_real(getattr(s, name)) or getattr(s, name) <= 0:
            raise InputError(f"{name} must be a positive number, got {getattr(s, name)!r}")
    for name in ("yield_strength_mpa", "youngs_modulus_mpa"):
        v = getattr(s, name)
        if not _is_real(v) or v <= 0:
            raise InputError(f"{name} must be a positive number (MPa), got {v!r}")
    if s.select is not None and (not _is_int(s.select) or not (0 <= s.select < s.budget)):
        raise InputError(f"select must be None or an evaluation index in [0, {s.budget - 1}], got {s.select!r}")
    if s.objectives is not None:
        try:
            a, b = s.objectives
        except (TypeError, ValueError):
            raise InputError(f"objectives must be a pair of criteria names, got {s.objectives!r}") from None
        if a not in CRITERIA_NAMES or b not in CRITERIA_NAMES or a == b:
            raise InputError(f"objectives must be two different names from {CRITERIA_NAMES}, got {s.objectives!r}")


def nomad_parameters(settings: SearchSettings, dimension: int) -> list[str]:
    """The NOMAD parameter lines of a search (the only place they are built).

    Parameters
    ----------
    settings : SearchSettings
        Validated here first (NOMAD segfaults on bad parameters).
    dimension : int
        Number of searched parameters, 1 .. 50.

    Returns
    -------
    list of str
        Lines for ``PyNomad.optimize`` (bounds and start point are passed separately).
    """
    validate_settings(settings)
    if not _is_int(dimension) or not (1 <= dimension <= 50):
        raise InputError(f"the search needs 1 to 50 parameters, got {dimension!r}")
    outputs = "OBJ OBJ" + (" PB" if settings.elastic_limit else "")
    lines = [
        f"DIMENSION {int(dimension)}",
        f"BB_OUTPUT_TYPE {outputs}",
        "DMULTIMADS_OPTIMIZATION yes",
        "DIRECTION_TYPE ORTHO 2N",
        f"MAX_BB_EVAL {int(settings.budget)}",
        f"BB_MAX_BLOCK_SIZE {int(settings.block_size)}",
        f"SEED {int(settings.seed)}",
        "DISPLAY_DEGREE 0",
    ]
    if not settings.model_search:
        lines += ["QUAD_MODEL_SEARCH no", "NM_SEARCH no"]
    return lines


class _Space:
    """Registrar parameters <-> NOMAD's unit box (log10 scale for log parameters)."""

    def __init__(self, params: Sequence[Parameter]) -> None:
        self.params = list(params)
        self.lo = np.array([math.log10(p.lower) if p.log else p.lower for p in params])
        self.hi = np.array([math.log10(p.upper) if p.log else p.upper for p in params])

    def to_unit(self, values: dict[str, float]) -> list[float]:
        u = []
        for k, p in enumerate(self.params):
            t = math.log10(values[p.name]) if p.log else float(values[p.name])
            u.append(float(np.clip((t - self.lo[k]) / (self.hi[k] - self.lo[k]), 0.0, 1.0)))
        return u

    def from_unit(self, u: Sequence[float]) -> dict[str, float]:
        out = {}
        for k, p in enumerate(self.params):
            t = self.lo[k] + float(np.clip(u[k], 0.0, 1.0)) * (self.hi[k] - self.lo[k])
            v = 10.0**t if p.log else t
            out[p.name] = float(np.clip(v, p.lower, p.upper))
        return out


def failed_result(error: Optional[str]) -> dict[str, Any]:
    """A black-box result that failed with ``error`` (the shape every result has)."""
    return {"status": "failed", "error": error, "iterations": 0, "vertices": None, "field": None,
            "scalars": None, "max_vertex_strain": math.nan, "seconds": 0.0}


class _BlackBox:
    """What one evaluation needs; shared with forked workers through memory."""

    def __init__(
        self,
        registrar: Any,
        scan: Mesh,
        cad: Mesh,
        cad_query: SurfaceQuery,
        noise: float,
        strain_limit: Optional[float],
        warm: bool,
    ) -> None:
        self.registrar = registrar
        self.scan = scan
        self.cad = cad
        self.cad_query = cad_query
        self.noise = float(noise)
        self.strain_limit = strain_limit
        self.warm = warm
        self.takes_threads = _accepts(registrar, "threads")
        self.takes_budget = self.takes_threads and _accepts(registrar, "thread_budget")
        self.cancel: Optional[CancelToken] = None  # the token workers check
        self.pending: Any = None  # the pool's count of a block's unfinished jobs (shared memory), if any
        self.workers = 1

    def __call__(
        self,
        params: dict[str, float],
        initial: Optional[np.ndarray],
        cancel: Optional[CancelToken],
        keep_field: str = "always",
        threads: int = 1,
        limits: tuple[Optional[float], Optional[float]] = (None, None),
        thread_budget: Optional[Callable[[], int]] = None,
    ) -> dict[str, Any]:
        """Register and measure. Exceptions become data: status ``ok``, ``failed`` or ``cancelled``.

        ``threads`` is passed to registrars whose ``register`` accepts it (a
        speed hint: results must not depend on it), and ``thread_budget`` (how
        many of them may run now) to those that also accept that. ``limits`` are the time
        guard's ``(seconds, search deadline)``: over them the evaluation
        fails with a ``"time limit: ..."`` error.
        """
        t0 = time.perf_counter()
        res = failed_result(None)
        try:
            kwargs: dict[str, Any] = {"progress": None, "cancel": guarded(cancel, limits)}
            if initial is not None:
                kwargs["initial"] = initial
            if threads > 1 and self.takes_threads:
                kwargs["threads"] = int(threads)
                if thread_budget is not None and self.takes_budget:
                    kwargs["thread_budget"] = thread_budget
            out = self.registrar.register(dict(params), **kwargs)
            t_reg = time.perf_counter()
            res["register_seconds"] = t_reg - t0
            res["iterations"] = int(getattr(out, "iterations", 0) or 0)
            res["converged"] = bool(getattr(out, "converged", True))
            v = np.asarray(out.vertices, dtype=np.float64)
            if v.shape != self.scan.vertices.shape:
                raise ValueError(f"registrar returned vertices of shape {v.shape}, expected {self.scan.vertices.shape}")
            if not np.all(np.isfinite(v)):
                raise FloatingPointError("registrar returned non-finite vertices (diverged)")
            ref = getattr(self.registrar, "strain_reference", None)  # the rest shape a sheet registrar assumes
            c = _criteria.evaluate(self.scan if ref is None else self.scan.copy(vertices=ref), v, self.cad,
                                   noise=self.noise, cad_query=self.cad_query)
            res["criteria_seconds"] = time.perf_counter() - t_reg
            sc = c.scalars()
            mvs = float(np.max(c.vertex_strain)) if c.vertex_strain.size else 0.0
            if not all(math.isfinite(x) for x in sc.values()) or not math.isfinite(mvs):
                raise FloatingPointError(f"non-finite criteria {sc}")
            res.update(status="ok", vertices=v, scalars=sc, max_vertex_strain=mvs)
            f = getattr(out, "field", None)
            if f is not None and keep_field == "picklable":
                try:
                    pickle.dumps(f)
                except Exception:
                    f = None
            res["field"] = f
        except EvaluationTimeout as e:  # the time guard: a failed evaluation, not a cancelled search
            res["error"] = str(e)
        except Cancelled:
            res["status"] = "cancelled"
        except Exception as e:  # a failing black box is data, not a crash
            res["error"] = f"{type(e).__name__}: {e}"
        res["seconds"] = time.perf_counter() - t0
        return res


def _accepts(registrar: Any, keyword: str) -> bool:
    """Whether ``registrar.register`` takes the optional keyword ``keyword``."""
    try:
        sig = inspect.signature(registrar.register)
    except (TypeError, ValueError):
        return False
    return keyword in sig.parameters
