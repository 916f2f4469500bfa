"""Fixtures of the report tests (no Qt).

``report_case`` is built once per session from a real, small inspection of
the bundled demo case (4,026 scan vertices, 4 evaluations, default method):
``write_outputs`` then ``write_report`` into one directory, the way
``bofr inspect --report`` does. Every report test reads that directory.
"""
from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest

pytest.importorskip("reportlab")
pytest.importorskip("matplotlib")
pytest.importorskip("pypdf")

from reporttools import DEMO, EVALS  # noqa: E402


@pytest.fixture(scope="session")
def report_case(tmp_path_factory):
    from bofr_core.pipeline import InspectionSettings, run_inspection
    from bofr_core.session import write_outputs
    from bofr_report import write_report

    settings = InspectionSettings(evals=EVALS, workers=1, seed=0)
    insp = run_inspection(DEMO / "cad.ply", DEMO / "scan.ply", settings)
    out = tmp_path_factory.mktemp("report")
    paths = write_outputs(insp, out, inputs=(DEMO / "cad.ply", DEMO / "scan.ply"))
    timings: dict[str, float] = {}
    paths.update(write_report(insp, out, operator="Test Operator", part_name="Demo skin A1", timings=timings))
    return SimpleNamespace(insp=insp, out=out, paths=paths, timings=timings, python=sys.executable)
