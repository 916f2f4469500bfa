"""report.pdf: pages, sections, tables, images."""
from __future__ import annotations

import json
import re

import pypdf
import pytest


@pytest.fixture(scope="module")
def pdf(report_case):
    reader = pypdf.PdfReader(str(report_case.paths["report_pdf"]))
    texts = [p.extract_text() or "" for p in reader.pages]
    return reader, texts


def _squash(s: str) -> str:
    return re.sub(r"\s+", "", s)


def test_files_written_where_the_cli_expects(report_case):
    for key, name in (("report_pdf", "report.pdf"), ("report_html", "report.html"),
                      ("deviations_csv", "deviations.csv")):
        p = report_case.paths[key]
        assert p == report_case.out / name and p.stat().st_size > 0
    assert report_case.paths["report_pdf"].read_bytes()[:5] == b"%PDF-"
    # atomic writes leave no temporary files behind
    assert not [p.name for p in report_case.out.iterdir() if p.name.endswith(".tmp")]


def test_pages_and_sections(pdf, report_case):
    reader, texts = pdf
    n = len(reader.pages)
    assert n >= 4
    for i, t in enumerate(texts, start=1):
        assert f"page {i} of {n}" in t
        assert "all lengths in mm" in t
    assert "Dimensional inspection report" in texts[0]
    assert "Demo skin A1" in texts[0] and "Test Operator" in texts[0]
    assert "Surface deviation" in texts[1]
    assert "Defect regions" in texts[2]
    outline = [o.title for o in reader.outline]
    assert [re.sub(r"^\d+\s+", "", t) for t in outline] == [
        "Surface deviation", "Defect regions", "Holes", "Contour zones", "Registration", "Search evaluations"]


def test_summary_page_has_verdict_inputs_and_settings(pdf, report_case):
    from bofr_report.tables import verdict

    _, texts = pdf
    v = verdict(report_case.insp)
    first = texts[0]
    assert v.word in first
    assert f"{v.n_out} of {v.n_inspected} features out of tolerance" in first
    flat = _squash(first)
    for info in (report_case.insp.cad_info, report_case.insp.scan_info):
        assert info.sha256 and info.sha256 in flat  # the hash may wrap over two lines
        assert info.name in first
    for label in ("Holes", "Contour zones", "Defect regions", "Surface profile", "Settings", "Input files",
                  "Profile tolerance (mm)", "BOFR Inspect"):
        assert label in first


def test_hole_and_zone_rows_match_result_json(pdf, report_case):
    _, texts = pdf
    doc = json.loads(report_case.paths["result"].read_text())
    full = "\n".join(texts)
    assert "Nominal centre" in full and "Measured centre" in full and "Position" in full
    assert doc["holes"], "the demo part has holes"
    for h in doc["holes"]:
        nom = ", ".join(f"{c:.3f}" for c in h["nominal_center"])
        line = next(ln for ln in full.splitlines() if ln.startswith(h["name"] + " ") and nom in ln)
        assert ("PASS" if h["pass"] else "FAIL") in line
        if not h["missing"]:
            assert f"{h['deviation']:.3f}" in line
            assert ", ".join(f"{c:.3f}" for c in h["measured_center"]) in line
    for z in doc["contours"]:
        line = next(ln for ln in full.splitlines() if ln.startswith(z["name"] + " "))
        assert ("PASS" if z["pass"] else "FAIL") in line
    assert "Region" in full and "Peak dev." in full
    for r in doc["defect_regions"]:
        assert re.search(rf"^R{r['id']} ", full, flags=re.M)


def test_registration_figures(pdf, report_case):
    _, texts = pdf
    insp = report_case.insp
    full = "\n".join(texts)
    for label in ("Hausdorff distance (mm)", "Strain", "QoS (%)", "Iterations", "Registration runtime (s)"):
        assert label in full
    for name in insp.search.evaluations[insp.selected].params:
        assert f"Parameter {name}" in full
    assert f"{insp.criteria.hausdorff:.4f}" in full


def test_images_on_the_image_pages(pdf):
    reader, _ = pdf
    counts = [len(p.images) for p in reader.pages]
    assert counts[0] == 0
    assert counts[1] == 3  # deviation top, iso, histogram
    assert counts[2] >= 1  # defect regions
    assert sum(counts) == 6
    for page in reader.pages:
        for im in page.images:
            assert im.image.size[0] >= 300 and im.image.size[1] >= 200
