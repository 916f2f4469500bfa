"""Finding the part without aligning what cannot be it: the table ring skipped, the tab cut with
refinements instead of a second best fit, the clean scan's path unchanged."""
from __future__ import annotations

import numpy as np
import pytest

import bofr_core.isolate as isolate
from bofr_core.isolate import BEYOND, SEPARATE, select_part
from bofr_core.proximity import SurfaceQuery
from bofr_core.simplify import simplify
from bofr_core.synthetic import make_case
from bofr_core.synthetic.conditions import conditions_from_options, resolve_case

SMALL = 3000  # triangles the part is simplified to before it is aligned: keeps these tests quick
_CACHE: dict = {}


def case(name: str, clutter: str | None = None, seed: int = 0):
    key = (name, clutter, seed)
    if key not in _CACHE:
        cond = conditions_from_options(resolve_case(name)[1], clutter, None, None, None)
        _CACHE[key] = make_case(name, seed=seed, conditions=cond)
    return _CACHE[key]


@pytest.fixture
def best_fits(monkeypatch) -> list:
    """The meshes every full (multi-hypothesis) best fit of ``select_part`` ran on."""
    calls: list = []
    full = isolate._align

    def counted(mesh, *a, **k):
        calls.append(mesh.n_vertices)
        return full(mesh, *a, **k)

    monkeypatch.setattr(isolate, "_align", counted)
    return calls


def test_a_table_ring_as_large_as_the_part_is_not_aligned(best_fits):
    # B at seed 2: the table ring around the part has 57 % of the CAD's area, a candidate by area, but is
    # twice as wide; before, it got a full best fit of its own, and the part a second one after the tab
    c = case("B", "table,touching", seed=2)
    labels, k = isolate.vertex_pieces(c.scan)
    areas = np.bincount(labels[c.scan.faces[:, 0]], weights=c.scan.face_areas(), minlength=k)
    assert k == 2 and areas[1] > isolate.SEED_CAD_SHARE * c.cad.area  # the ring passes the area test
    assert isolate._seeds(c.scan, labels, k, areas, c.cad) == [0]
    sel = select_part(c.scan, c.cad, max_scan_triangles=SMALL)
    assert np.array_equal(sel.isolation.excluded, c.clutter_mask())
    assert np.all(sel.isolation.reason[c.clutter_vertex_ids["table"]] == SEPARATE)
    assert np.all(sel.isolation.reason[c.clutter_vertex_ids["touching"]] == BEYOND)
    assert len(best_fits) == 1


def test_a_tab_on_a_one_piece_scan_is_cut_with_one_best_fit(best_fits):
    c = case("R1", "touching")
    clean = case("R1")
    q = SurfaceQuery(c.cad)
    sel = select_part(c.scan, c.cad, cad_query=q, max_scan_triangles=SMALL)
    assert np.array_equal(sel.isolation.excluded, c.clutter_mask())
    assert np.all(sel.isolation.reason[c.clutter_mask()] == BEYOND)
    assert len(best_fits) == 1
    chosen = next(h for h in sel.alignment.hypotheses if h.get("chosen"))
    assert "refined again after" in chosen["refined_on_part"]
    ref = select_part(clean.scan, clean.cad, cad_query=q, max_scan_triangles=SMALL)
    assert np.array_equal(sel.part.faces, ref.part.faces)
    x = clean.scan.vertices
    assert np.abs(sel.alignment.apply(x) - ref.alignment.apply(x)).max() < 0.002  # mm
    assert sel.alignment.rms_mm == pytest.approx(ref.alignment.rms_mm, rel=1e-3)


def test_the_clean_scan_is_aligned_exactly_by_the_full_best_fit(best_fits):
    from bofr_core.align import align_scan
    from bofr_core.align._tiebreak import break_tie

    c = case("R1")
    q = SurfaceQuery(c.cad)
    sel = select_part(c.scan, c.cad, cad_query=q, max_scan_triangles=SMALL)
    mesh = simplify(c.scan, SMALL)
    al = break_tie(align_scan(mesh, c.cad, "best-fit", cad_query=q), mesh, c.cad, q)
    assert sel.part is c.scan and np.array_equal(sel.aligned_mesh.vertices, mesh.vertices)
    assert np.array_equal(sel.alignment.transform, al.transform)
    assert sel.alignment.hypotheses == al.hypotheses and len(best_fits) == 1


def test_residuals_moved_with_the_pose_agree_with_a_full_query_at_the_thresholds():
    from bofr_core.align._tiebreak import _polyline_samples

    c = case("R3")
    q = SurfaceQuery(c.cad)
    part = isolate.submesh(c.scan, isolate.vertex_pieces(c.scan)[0] == 0)  # the part and its tab
    v = part.vertices
    T0 = np.eye(4)
    a = np.deg2rad(0.3)
    T1 = np.array([[np.cos(a), -np.sin(a), 0, 3.0], [np.sin(a), np.cos(a), 0, -1.5], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    tang0, _, foot0 = isolate._residuals(v, q)
    tree = isolate.cKDTree(_polyline_samples(c.cad, c.cad.vertices, isolate._OUTLINE_STEP))
    low = 2.5
    tang, foot = isolate._moved_residuals(v, (tang0, foot0), T0, T1, q, low, tree)
    full, _, _ = isolate._residuals(isolate._apply(T1, v), q)
    redone = tang != tang0
    assert 0 < redone.sum() < 0.5 * len(v)  # only the band along the outline is queried again
    assert np.array_equal(tang > low, full > low)
    assert np.array_equal(tang[full > low], full[full > low])
    assert np.array_equal(isolate._beyond_outline(part, tang, 5.0), isolate._beyond_outline(part, full, 5.0))


def test_the_tie_break_runs_on_the_refined_part_only_without_a_verdict(monkeypatch):
    from bofr_core.align import _tiebreak, align_scan

    c = case("R1")
    q = SurfaceQuery(c.cad)
    mesh = simplify(c.scan, SMALL)
    raw = align_scan(mesh, c.cad, "best-fit", cad_query=q)  # occlusions: near-ambiguous on this outline
    assert not any(h.get("chosen_by") for h in raw.hypotheses)
    T, d = _tiebreak.refine(mesh, raw.transform, c.cad, q)
    runs = []
    full = _tiebreak.break_tie
    monkeypatch.setattr(_tiebreak, "break_tie", lambda *a, **k: runs.append(1) or full(*a, **k))
    again = isolate._refined_fit(raw, T, d, mesh, 7, c.cad, q, None)  # no verdict yet: the tie-break runs
    assert len(runs) == 1 and any(h.get("chosen_by") for h in again.hypotheses)
    kept = isolate._refined_fit(again, T, d, mesh, 7, c.cad, q, None)  # a verdict: it stands
    assert len(runs) == 1 and np.array_equal(kept.transform, T)
    assert "refined again after 7" in next(h for h in kept.hypotheses if h.get("chosen"))["refined_on_part"]
    area = mesh.vertex_areas()
    assert kept.rms_mm == pytest.approx(np.sqrt((area * d * d).sum() / area.sum()))
