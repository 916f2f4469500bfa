"""Registration
============

The flexible registrars behind one small interface (:mod:`.base`): the
paper's nonrigid Coherent Point Drift (:mod:`.cpd`, :mod:`.cpd_registrar`)
and the thin-sheet registrar (:mod:`.sheet`).
"""
from __future__ import annotations

from .base import Parameter, Registrar, RegistrationOutput

__all__ = ["Parameter", "Registrar", "RegistrationOutput"]
