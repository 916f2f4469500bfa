"""Registration
============

The flexible registrars behind one small interface (:mod:`.base`): the
paper's nonrigid Coherent Point Drift (:mod:`.cpd`, :mod:`.cpd_registrar`;
docs/registration-cpd.md) and the thin-sheet registrar (:mod:`.sheet`;
docs/registration-sheet.md); the method registry (:mod:`.methods`).
"""
from __future__ import annotations

from .base import Parameter, Registrar, RegistrationOutput
from .methods import DEFAULT_METHOD, METHODS, Method, apply_bounds, get_method, make_registrar

__all__ = ["DEFAULT_METHOD", "METHODS", "Method", "Parameter", "Registrar", "RegistrationOutput", "apply_bounds",
           "get_method", "make_registrar"]
