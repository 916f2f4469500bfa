"""BOFR Inspect core: fixtureless inspection of compliant parts.

The public API is re-exported lazily so that ``import bofr_core`` stays cheap
(no VTK, no NOMAD until used).
"""
from __future__ import annotations

__version__ = "0.1.0"

from .errors import BofrError, Cancelled, ConvergenceError, InputError  # noqa: F401
from .mesh import Mesh  # noqa: F401
from .progress import CancelToken, Progress  # noqa: F401
