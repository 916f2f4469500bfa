"""Vertices excluded by hand (``InspectionSettings.exclude_vertices``, the GUI's
box selection): left out of the part like clutter, recorded, saved and reopened."""
from __future__ import annotations

import numpy as np
import pytest

from bofr_core import pipeline, session
from bofr_core.data import demo_case
from bofr_core.errors import InputError
from bofr_core.isolate import REASONS, USER, select_part, submesh
from bofr_core.scan_part import registered_output, result_extras

DEMO = demo_case()


@pytest.fixture(scope="module")
def demo():
    cad, _ = pipeline.load_mesh(DEMO / "cad.ply")
    scan, _ = pipeline.load_mesh(DEMO / "scan.ply")
    return cad, scan


def corner(scan, size=60.0) -> list[int]:
    """Vertices of the scan's corner x, y < size (mm): what a user's box would catch."""
    v = scan.vertices
    return np.flatnonzero((v[:, 0] < size) & (v[:, 1] < size)).tolist()


def test_select_part_leaves_out_the_users_vertices_first(demo):
    cad, scan = demo
    ids = corner(scan)
    assert 50 < len(ids) < scan.n_vertices // 4
    sel = select_part(scan, cad, max_scan_triangles=3000, exclude=ids)
    iso = sel.isolation
    assert np.array_equal(np.flatnonzero(iso.reason == USER), ids)
    assert iso.n_excluded == len(ids) and iso.counts() == {REASONS[USER]: len(ids)}
    keep = np.ones(scan.n_vertices, bool)
    keep[ids] = False
    ref = submesh(scan, keep)
    assert np.array_equal(sel.part.vertices, ref.vertices) and np.array_equal(sel.part.faces, ref.faces)
    assert "excluded by the user" in iso.summary()
    none = select_part(scan, cad, max_scan_triangles=3000, exclude=[])
    assert none.part is scan and none.isolation.n_excluded == 0


@pytest.mark.parametrize("bad", [[10**7], [-1]])
def test_an_index_the_scan_does_not_have_is_an_input_error(demo, bad):
    cad, scan = demo
    with pytest.raises(InputError, match="exclude_vertices"):
        select_part(scan, cad, max_scan_triangles=3000, exclude=bad)


def test_settings_refuse_what_is_not_a_vertex_index():
    with pytest.raises(InputError, match="exclude_vertices"):
        pipeline.InspectionSettings(exclude_vertices=[1.5]).validate()
    s = pipeline.InspectionSettings(exclude_vertices=[3, 1])
    assert pipeline.InspectionSettings.from_dict(s.to_dict()).exclude_vertices == [3, 1]


def test_the_inspection_excludes_them_and_the_session_keeps_them(demo, tmp_path):
    _, scan = demo
    ids = corner(scan)
    s = pipeline.InspectionSettings(method="sheet", evals=3, workers=1, exclude_vertices=ids)
    insp = pipeline.run_inspection(DEMO / "cad.ply", DEMO / "scan.ply", s)
    assert insp.registered.n_vertices == scan.n_vertices - len(ids)
    assert insp.defects.deviation.shape == (scan.n_vertices - len(ids),)  # statistics on the part only
    # The CAD under the excluded corner is not covered: it no longer counts in
    # the Hausdorff distance (it made it 67 mm) nor in the contour zones.
    from bofr_core.criteria import hausdorff

    h = insp.criteria.hausdorff
    assert h < 3.0 and h == hausdorff(insp.registered, insp.cad).value
    assert hausdorff(insp.registered, insp.cad, covered_only=False).value > 20.0
    cov = insp.criteria.coverage
    assert 0.9 < cov < 1.0 and not insp.criteria.cad_covered[np.all(insp.cad.vertices[:, :2] < 50.0, axis=1)].any()
    assert any(f"covers {100 * cov:.1f} % of the CAD" in w for w in insp.warnings)
    assert session.result_dict(insp)["registered"]["coverage"] == cov
    status = {z.name: z.status for z in insp.defects.contours}
    assert status.pop("E1") == "not measured"  # the corner's fillet, excluded whole: no pass, no defect
    assert "partly measured" in status.values() and "not measured" not in status.values()
    assert max(abs(z.min) for z in insp.defects.contours if z.n_points) < 3.0
    ex = result_extras(insp)["excluded"]
    assert ex["count"] == len(ids) and ex["by_reason"] == {"excluded by the user": len(ids)}
    mesh, data = registered_output(insp, session.point_data(insp))
    assert mesh.n_vertices == scan.n_vertices
    assert np.array_equal(np.flatnonzero(data["excluded"]), ids) and np.isnan(data["deviation"][ids]).all()
    session.write_outputs(insp, tmp_path)
    back = session.load_inspection(tmp_path)
    assert back.settings.exclude_vertices == ids
    assert np.array_equal(back.isolation.reason, insp.isolation.reason)
