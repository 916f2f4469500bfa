"""BOFR Inspect core: fixtureless inspection of compliant parts.

A small facade over the modules that do the work, loaded lazily (a module
``__getattr__``, as pyvista does): ``import bofr_core`` imports neither
NumPy, SciPy, VTK nor NOMAD; ``bofr_core.run_inspection`` imports what an
inspection needs on first use.

>>> import bofr_core
>>> insp = bofr_core.run_inspection("cad.ply", "scan.ply")      # doctest: +SKIP
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_LAZY = {
    "run_inspection": "pipeline",
    "InspectionSettings": "settings",
    "Inspection": "pipeline",
    "show_member": "pipeline",
    "load_inspection": "session",
    "write_outputs": "session",
    "read_mesh": "io",
    "Mesh": "mesh",
    "BofrError": "errors",
    "InputError": "errors",
    "NotPreparedError": "errors",
    "Cancelled": "errors",
    "ConvergenceError": "errors",
    "CancelToken": "progress",
    "Progress": "progress",
}

__all__ = ["__version__", *_LAZY]

if TYPE_CHECKING:
    from .errors import BofrError, Cancelled, ConvergenceError, InputError, NotPreparedError
    from .io import read_mesh
    from .mesh import Mesh
    from .pipeline import Inspection, run_inspection, show_member
    from .progress import CancelToken, Progress
    from .session import load_inspection, write_outputs
    from .settings import InspectionSettings


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'bofr_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
