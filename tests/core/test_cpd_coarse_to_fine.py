"""Coarse-to-fine with a registrar that does not warm-start (CPD, issue 11): when a CPD method
searches a simplified copy of the scan (not the default: methods.py says why), the selected
member is registered once more, cold (CPD starts from the scan), on the full registration
mesh, and the other members are carried."""
import dataclasses

import numpy as np
import pytest

from bofr_core.data import demo_case
from bofr_core.pipeline import InspectionSettings, run_inspection
from bofr_core.proximity import SurfaceQuery
from bofr_core.registration import methods
from bofr_core.registration.cpd_registrar import CPDRegistrar

CAD = demo_case() / "cad.ply"
SCAN = demo_case() / "scan.ply"


@pytest.fixture(scope="module")
def inspected():
    # The demo scan (7,708 triangles) simplified to 2,400 for the registration mesh and 900 for
    # the search, so that the test is quick; the registry's figure is for real scans.
    mp = pytest.MonkeyPatch()
    mp.setitem(methods.METHODS, "bofr2", dataclasses.replace(methods.METHODS["bofr2"], search_triangles=900))
    try:
        s = InspectionSettings(method="bofr2", evals=3, workers=2, max_scan_triangles=2400)
        yield s, run_inspection(CAD, SCAN, s), run_inspection(CAD, SCAN, s)
    finally:
        mp.undo()


def test_search_on_the_simplified_scan_refine_on_the_full_mesh(inspected):
    s, insp, _ = inspected
    work = insp.work_scan
    assert "refine_s" in insp.timing
    ev = [e for e in insp.search.evaluations if e.ok]
    assert len(ev) >= 2
    n_searched = {e.vertices.shape[0] for e in ev}
    assert len(n_searched) == 1 and n_searched.pop() < 0.6 * work.n_vertices
    for e in ev:  # every member is shown on the registration mesh
        assert insp.member_vertices[e.index].shape == work.vertices.shape
    # The selected member is a cold CPD run on the full registration mesh with its (lam, beta):
    # bit for bit what a fresh registrar gives there (one thread here, two in the refinement).
    reg = CPDRegistrar(w=s.w)
    reg.prepare(work, insp.cad, SurfaceQuery(insp.cad))
    sel = insp.selected
    cold = reg.register(dict(insp.search.evaluations[sel].params)).vertices
    np.testing.assert_array_equal(insp.member_vertices[sel], cold)
    # The other members are only carried from the search's mesh, not registered again.
    other = next(e for e in ev if e.index != sel)
    assert not np.array_equal(insp.member_vertices[other.index],
                              reg.register(dict(other.params)).vertices)


def test_coarse_to_fine_is_deterministic(inspected):
    _, a, b = inspected
    assert a.selected == b.selected
    assert sorted(a.member_vertices) == sorted(b.member_vertices)
    for i in a.member_vertices:
        np.testing.assert_array_equal(a.member_vertices[i], b.member_vertices[i])
    np.testing.assert_array_equal(a.member.registered.vertices, b.member.registered.vertices)
