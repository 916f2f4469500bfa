"""Bi-objective parameter search
=============================

BOFR Steps 1-5 (paper Algorithm 1): NOMAD 4's DMultiMads minimises two
criteria of a registration over the registrar's parameters; the Pareto front
of the evaluations and the optimality heuristic pick one member. Objectives
and selection rule per method come from :mod:`bofr_core.registration.methods`.
Design, NOMAD settings, parallel blocks and measurements: ``docs/search.md``.

Modules: :mod:`.records` (evaluations, settings, result and their JSON),
:mod:`.selection` (front and heuristic), :mod:`.run` (:func:`run_search`),
``_nomad`` (NOMAD parameters, unit box, black box), ``_pool`` (process pool
and NOMAD's callback).
"""
from __future__ import annotations

from ._nomad import nomad_parameters, validate_settings
from ._pool import ProcessCancelToken
from .records import (
    AL7050_T7451_YIELD_MPA,
    AL7050_T7451_YOUNGS_MPA,
    CRITERIA_NAMES,
    CRITERIA_RESOLUTION,
    DEFAULT_BUDGET,
    SEED,
    Evaluation,
    SearchResult,
    SearchSettings,
)
from .run import run_search
from .selection import pareto_front, select_member

__all__ = [
    "AL7050_T7451_YIELD_MPA",
    "AL7050_T7451_YOUNGS_MPA",
    "CRITERIA_NAMES",
    "CRITERIA_RESOLUTION",
    "DEFAULT_BUDGET",
    "SEED",
    "Evaluation",
    "ProcessCancelToken",
    "SearchResult",
    "SearchSettings",
    "nomad_parameters",
    "pareto_front",
    "run_search",
    "select_member",
    "validate_settings",
]
