"""The report's maps grey the scan vertices the inspection left out (here, a
corner excluded by hand), in the colour scale's *excluded* colour, with a
legend entry; a clean inspection's maps have none of it."""
from __future__ import annotations

import io

import numpy as np
import pytest

from reporttools import DEMO


@pytest.fixture(scope="module")
def excluded_case():
    from bofr_core import pipeline

    scan, _ = pipeline.load_mesh(DEMO / "scan.ply")
    v = scan.vertices
    ids = np.flatnonzero((v[:, 0] < 60.0) & (v[:, 1] < 60.0)).tolist()
    s = pipeline.InspectionSettings(method="sheet", evals=2, workers=1, exclude_vertices=ids)
    return pipeline.run_inspection(DEMO / "cad.ply", DEMO / "scan.ply", s), ids


def _grey_pixels(png: bytes, grey: tuple[int, int, int]) -> int:
    """Pixels of exactly ``grey`` (the maps are drawn without lighting)."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3)
    return int(np.all(a == np.asarray(grey, dtype=np.uint8), axis=1).sum())


def test_the_excluded_mesh_is_what_the_gui_greys(excluded_case):
    from bofr_report.render import excluded_mesh

    insp, ids = excluded_case
    poly, n = excluded_mesh(insp)
    assert n == len(ids) == insp.isolation.n_excluded
    assert poly.n_points == insp.isolation.n_input and poly.n_cells > 0
    faces = poly.regular_faces
    assert np.isin(faces, ids).any(axis=1).all()  # every face drawn touches an excluded vertex
    assert set(np.unique(faces[np.isin(faces, ids)]).tolist()) == set(ids)  # and every excluded vertex is drawn


def test_the_maps_grey_the_excluded_vertices_with_a_legend(excluded_case, report_case, monkeypatch):
    import pyvista as pv

    from bofr_core.measure.colour_scale import EXCLUDED
    from bofr_report.render import render_3d

    insp, ids = excluded_case
    legends = []
    real = pv.Plotter.add_legend
    monkeypatch.setattr(pv.Plotter, "add_legend",
                        lambda self, labels=None, **k: legends.append(labels) or real(self, labels, **k))
    small = (600, 400)
    imgs = render_3d(insp, window_size=small)
    assert legends and all(lb == [[f"excluded ({len(ids)} vertices)", tuple(c / 255 for c in EXCLUDED)]]
                           for lb in legends)
    assert len(legends) == 4  # top, iso, strain, defects
    # The corner (60 x 60 of a 480 x 350 part) is grey on every map; the
    # clean demo's maps have (almost) none of that grey (callout edges).
    legends.clear()
    clean = render_3d(report_case.insp, window_size=small)
    assert not legends
    for key in ("deviation_top", "strain", "defects"):
        assert _grey_pixels(imgs[key], EXCLUDED) > 1000 + 2 * _grey_pixels(clean[key], EXCLUDED), key


def test_a_zone_excluded_whole_is_not_measured_in_the_table(excluded_case):
    from bofr_report.tables import contour_table, fmt_mm

    insp, _ = excluded_case
    rows = {r[0]: r for r in contour_table(insp.defects).rows}
    assert rows["E1"][-1] == "NOT MEASURED"  # the corner's fillet: no pass, and no deviation either
    assert rows["E1"][4] == fmt_mm(float("nan"))
    assert all(r[-1] in ("PASS", "FAIL") for k, r in rows.items() if k != "E1")
