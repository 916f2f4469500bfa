"""A hole not found on the registered scan: the inspection says so, the accuracy benchmark counts a miss
======================================================================================================

A badly registered scan can leave a CAD hole with no matching loop: the
inspection marks it ``missing`` (no deviation, NaN), and
``benchmarks/accuracy.py`` must not turn that into a NaN worst error that
hides the row's maximum: the worst error is over the defects measured, the
hole is listed as not measured and its targets are missed.
"""
from __future__ import annotations

import dataclasses
import importlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from bofr_core.measure import identify_defects
from bofr_core.synthetic import contour_zones, make_case

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def accuracy():
    sys.path.insert(0, str(BENCH))  # accuracy.py imports its neighbour _common
    try:
        yield importlib.import_module("accuracy")
    finally:
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def case_and_defects():
    """Case A1 'registered' at its true shape, then with the rim of its hole of known amplitude 0
    (hole-A) moved 2.5 radii in-plane: that loop lands out of the hole's match radius."""
    case = make_case("A1", seed=0)
    zones = contour_zones(case)["zones"]
    exact = identify_defects(case.manufactured, case.cad, tolerance=1.0, zones=zones)
    hole = next(d for d in case.defects if d.kind == "hole" and d.amplitude_mm == 0)
    v = case.manufactured.vertices.copy()
    ids = case.defect_vertex_ids[hole.id]
    v[ids] += np.array([2.5 * hole.params["radius"], 0.0, 0.0])
    moved = identify_defects(case.manufactured.copy(vertices=v), case.cad, tolerance=1.0, zones=zones)
    return case, hole, exact, moved


def test_missing_hole_is_reported_by_the_inspection(case_and_defects):
    case, hole, exact, moved = case_and_defects
    assert not any(h.missing for h in exact.holes)
    gone = [h for h in moved.holes if h.missing]
    assert len(gone) == 1 and math.isnan(gone[0].deviation)
    assert f"{gone[0].name}: nominal" in moved.summary() and "MISSING on the scan" in moved.summary()


def test_benchmark_counts_a_missing_hole_as_a_miss_not_a_nan(accuracy, case_and_defects):
    case, hole, exact, moved = case_and_defects
    fit = np.zeros(case.scan.n_vertices)
    s0 = accuracy.score(case, exact, fit)
    s = accuracy.score(case, moved, fit)
    # The worst error is over the defects measured (finite), the hole is named as not measured.
    assert math.isfinite(s["worst_hole_contour_um"]) and math.isfinite(s["sae_um"])
    assert s0["not_measured"] == []
    assert math.isfinite(s["worst_zero_um"])  # contour-C, the other zero-amplitude defect
    others = [r["error_um"] for r in s["defects"] if r["kind"] != "dent" and r["id"] != hole.id]
    assert s["worst_hole_contour_um"] == pytest.approx(max(others))
    assert len(s["not_measured"]) == 1 and s["not_measured"][0].startswith(f"{hole.id}: hole H")
    assert "not found on the registered scan" in s["not_measured"][0]
    met = accuracy.targets_met(s)
    assert not met["hole_contour<=100um"] and not met["zero<50um"] and not met["sae<=50um"]
    row = {"case": case.name, "method": "test", "seconds": 0.0, **s, "targets": met}
    md = accuracy.table([row])
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {case.name} | test |"))
    assert "nan" not in line.lower() and f"NOT MEASURED: {hole.id}" in line
    assert "nan" not in md.lower() and "hole H" in md


def test_benchmark_counts_a_zone_with_no_sample_as_a_miss(accuracy, case_and_defects):
    """What case C's bofr1 registration gave: a contour zone with no sample of the registered contour
    (median NaN, ``"not measured"``, as :func:`bofr_core.measure.zones.zone_stats` returns it)."""
    case, hole, exact, moved = case_and_defects
    zone = next(d for d in case.defects if d.kind == "contour" and d.amplitude_mm > 0)
    name = zone.zone if zone.zone.startswith("contour") else f"contour-{zone.zone}"
    nan = float("nan")
    contours = [dataclasses.replace(z, n_points=0, median=nan, mean=nan, min=nan, max=nan, passed=False,
                                    status="not measured", measured_length=0.0) if z.name == name else z
                for z in exact.contours]
    s = accuracy.score(case, dataclasses.replace(exact, contours=contours), np.zeros(case.scan.n_vertices))
    others = [r["error_um"] for r in s["defects"] if r["kind"] != "dent" and r["id"] != zone.id]
    assert s["worst_hole_contour_um"] == pytest.approx(max(others))
    assert s["not_measured"] == [f"{zone.id}: zone {name} not measured: no contour sample on the registered scan"]
    assert not accuracy.targets_met(s)["hole_contour<=100um"]
