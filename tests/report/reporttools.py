"""Helpers shared by the report tests (importable: not a conftest)."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from bofr_core.data import demo_case

ROOT = Path(__file__).resolve().parents[2]
DEMO = demo_case()
EVALS = 4


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for a child interpreter: no display, the repo importable."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.update(extra)
    return env


def picklable(insp):
    """A copy of an Inspection without the in-memory displacement fields
    (closures), so it can be handed to a child process."""
    evs = [dataclasses.replace(e, field=None) for e in insp.search.evaluations]
    return dataclasses.replace(insp, search=dataclasses.replace(insp.search, evaluations=evs))
