"""The report draws with the chosen colour scale, numbers the probes on its
maps with their table, and has one figure per cross-section."""
from __future__ import annotations

import io
import re
from types import SimpleNamespace

import numpy as np
import pypdf
import pytest

from bofr_core.measure.annotations import resolve, settings_entries
from bofr_core.measure.colour_scale import rgb_to_hex


def annotated(insp, scale=None, probes=(), sections=()):
    """The annotations an inspection with these requests resolves to."""
    settings = SimpleNamespace(tolerance=insp.settings.tolerance, **settings_entries(scale, list(probes), list(sections)))
    return resolve(SimpleNamespace(settings=settings, registered=insp.registered, cad=insp.cad,
                                   defects=insp.defects, criteria=insp.criteria))


@pytest.fixture(scope="module")
def annotated_report(report_case, tmp_path_factory, ):
    from bofr_report import render, write_report

    insp = report_case.insp
    ann = annotated(insp, {"preset": "surface"}, ["240,160,0", "dent=332.6,180.4,0"], ["x=240", "100,50,0:400,300,0"])
    labels = []
    draw = render._label
    mp = pytest.MonkeyPatch()
    mp.setattr(render, "_label", lambda pl, pts, texts, *a, **k: (labels.append(list(texts)), draw(pl, pts, texts, *a, **k)))
    out = tmp_path_factory.mktemp("annotated")
    try:
        paths = write_report(insp, out, annotations=ann)
    finally:
        mp.undo()
    return SimpleNamespace(ann=ann, paths=paths, labels=labels)


def _colours(png: bytes) -> dict[str, int]:
    """Pixel count per colour of a map, left of its scalar bar."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    a = a[:, : int(0.7 * a.shape[1])].reshape(-1, 3)
    u, n = np.unique(a, axis=0, return_counts=True)
    return {rgb_to_hex(c): int(k) for c, k in zip(u, n)}


def test_the_maps_use_the_chosen_scale(report_case):
    from bofr_report.render import render_3d

    insp = report_case.insp
    small = (600, 400)
    tol = annotated(insp)
    surf = annotated(insp, {"preset": "surface"})
    assert tol.scale.preset == "tolerance" and surf.scale.preset == "surface"
    seen_tol = _colours(render_3d(insp, window_size=small, annotations=tol)["deviation_top"])
    seen_surf = _colours(render_3d(insp, window_size=small, annotations=surf)["deviation_top"])

    def share(seen, scale):  # pixels drawn in the scale's band colours (flat: no lighting)
        return sum(seen.get(rgb_to_hex(c), 0) for c in scale.table()) / sum(seen.values())

    def bands_used(seen, scale):  # band colours covering at least 0.2 % of the picture
        total = sum(seen.values())
        return len({rgb_to_hex(c) for c in scale.table() if seen.get(rgb_to_hex(c), 0) > 0.002 * total})

    assert share(seen_surf, surf.scale) > 0.3 and bands_used(seen_surf, surf.scale) >= 8
    # the same deviations on the tolerance scale: (almost) one green, and none of the surface's colours
    assert bands_used(seen_tol, tol.scale) <= 4
    only_surface = {rgb_to_hex(c) for c in surf.scale.table()} - {rgb_to_hex(c) for c in tol.scale.table()}
    assert sum(seen_tol.get(h, 0) for h in only_surface) == 0


def test_probes_are_numbered_callouts_with_a_table(annotated_report):
    ann, labels = annotated_report.ann, annotated_report.labels
    expected = [f"{i} {p['deviation']:+.3f}" for i, p in enumerate(ann.probes, start=1)]
    assert sum(texts == expected for texts in labels) == 2  # top and iso maps
    assert any(texts == ["A-A"] for texts in labels) and any(texts == ["B-B"] for texts in labels)
    reader = pypdf.PdfReader(str(annotated_report.paths["report_pdf"]))
    full = "\n".join(p.extract_text() or "" for p in reader.pages)
    assert "Probes" in full and "Nearest region / hole / edge" in full
    for i, p in enumerate(ann.probes, start=1):
        xyz = ", ".join(f"{c:.3f}" for c in p["snapped"])
        row = next(ln for ln in full.splitlines() if ln.startswith(f"{i} {p['name']} "))
        assert xyz in row and f"{p['deviation']:+.3f}" in row
    assert "in R0" in full  # the dent probe is inside the defect region
    assert "Colour scale: surface preset, 10 bands" in full and "Colour scale (mm)" in full


def test_one_figure_per_section(annotated_report):
    ann, paths = annotated_report.ann, annotated_report.paths
    reader = pypdf.PdfReader(str(paths["report_pdf"]))
    assert sum(len(p.images) for p in reader.pages) == 6 + len(ann.sections)
    outline = reader.outline
    titles = [o.title for o in outline if not isinstance(o, list)]
    kids = [o.title for o in outline[1]] if isinstance(outline[1], list) else []
    assert re.sub(r"^\d+\s+", "", titles[0]) == "Surface deviation"
    assert kids == ["Probes", "Cross-sections", "Section A-A", "Section B-B"]
    full = "\n".join(p.extract_text() or "" for p in reader.pages)
    for s in ann.sections:
        e = s.extremes()
        row = next(ln for ln in full.splitlines() if ln.startswith(s.name + " "))
        assert f"{e['max']['deviation']:+.3f}" in row and f"{e['min']['deviation']:+.3f}" in row
    html = paths["report_html"].read_text()
    for key in ("table-probes", "table-sections", "fig-section_0", "fig-section_1"):
        assert f'id="{key}"' in html


def test_section_figure_draws_extremes_and_survives_an_empty_plane(report_case):
    from PIL import Image

    from bofr_core.measure.sections import section
    from bofr_report.section_figure import section_png

    insp = report_case.insp
    scale = annotated(insp).scale
    for spec in ("x=240", "x=9999"):
        im = Image.open(io.BytesIO(section_png(section(insp, spec), scale)))
        assert im.size[0] >= 600 and im.size[1] >= 300


def test_cli_inspect_with_scale_probe_and_section(tmp_path):
    """Issue 12's 'done when': bofr inspect ... --report --scale surface --probe X,Y,Z --section x=240."""
    import json

    from bofr_core.cli import main
    from reporttools import DEMO

    out = tmp_path / "cli"
    rc = main(["inspect", str(DEMO / "cad.ply"), str(DEMO / "scan.ply"), "-o", str(out), "--evals", "2",
               "--workers", "1", "--report", "--quiet", "--scale", "surface", "--probe", "240,160,0",
               "--section", "x=240"])
    assert rc == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["settings"]["colour_scale"] == {"preset": "surface"}
    assert doc["colour_scale"]["preset"] == "surface" and doc["colour_scale"]["high"] < 0.5
    (p,) = doc["probes"]
    assert p["name"] == "P1" and p["point"] == [240.0, 160.0, 0.0] and {"deviation", "strain", "snapped"} <= set(p)
    (s,) = doc["sections"]
    assert s["name"] == "A-A" and s["plane"]["axis"] == "x" and s["n_measured"] > 100
    reader = pypdf.PdfReader(str(out / "report.pdf"))
    assert sum(len(pg.images) for pg in reader.pages) == 7  # the six images and the section's figure
    full = "\n".join(pg.extract_text() or "" for pg in reader.pages)
    assert "Colour scale: surface preset" in full and f"{p['deviation']:+.3f}" in full and "Section A-A" in full
    assert main(["inspect", str(DEMO / "cad.ply"), str(DEMO / "scan.ply"), "-o", str(tmp_path / "bad"),
                 "--section", "w=3", "--quiet"]) == 2  # a bad request fails before any work
