"""The batch trend report (bofr_report.trend) on a hand-made batch: the
individuals-chart statistics, Cp/Cpk, the failed parts, the PDF and HTML."""
from __future__ import annotations

import io
import math

import numpy as np
import pytest

from bofr_core.batch import BatchResult, PartResult
from bofr_report.trend import capability, feature_trends, individuals, write_trend

H1 = [0.10, 0.12, 0.09, 0.14, 0.11, 0.62]  # the last part's hole is out of its zone (0.5)
E1 = [0.02, -0.01, 0.03, 0.00, 0.01, 0.02]


def _batch(tmp_path) -> BatchResult:
    parts = []
    for i, (h, e) in enumerate(zip(H1, E1)):
        feats = {"H1_position_mm": h, "E1_median_mm": e, "E1_min_mm": e - 0.05, "E1_max_mm": e + 0.05,
                 "surface_absmax_mm": 0.2 + 0.01 * i, "surface_rms_mm": 0.02, "regions": 0.0}
        fails = [f"H1 position {h:.3f} mm > 0.500"] if h > 0.5 else []
        parts.append(PartResult(f"SN{i + 1:03d}", f"/scans/sn{i}.ply", str(tmp_path / f"SN{i + 1:03d}"), "done",
                                "FAIL" if fails else "PASS", "", 1.0, "sheet", 3, feats, fails))
    parts.append(PartResult("SN999", "/scans/bad.ply", str(tmp_path / "SN999"), "failed", "ERROR",
                            "InputError: bad.ply: the file ends early"))
    return BatchResult(str(tmp_path / "panel.step"), str(tmp_path), parts, 1.0, 1.0, {"tolerance": 1.0})


def test_individuals_chart_statistics_by_hand():
    mean, sigma = individuals(np.array(H1 + [float("nan")]))
    mr = np.mean(np.abs(np.diff(H1)))
    assert mean == pytest.approx(np.mean(H1)) and sigma == pytest.approx(mr / 1.128)
    cp, cpk = capability(0.0, 0.1, -0.5, 0.5)
    assert cp == pytest.approx(1 / 0.6) and cpk == pytest.approx(1 / 0.6)
    cp, cpk = capability(0.2, 0.1, None, 0.5)  # one-sided: Cpk only
    assert cp is None and cpk == pytest.approx(1.0)
    assert capability(0.2, 0.0, -0.5, 0.5) == (None, None)
    assert individuals(np.array([0.3]))[1] != individuals(np.array([0.3]))[1]  # NaN sigma from one part


def test_feature_trends_and_limits(tmp_path):
    trends = {t.column: t for t in feature_trends(_batch(tmp_path))}
    assert list(trends) == ["H1_position_mm", "E1_median_mm", "surface_absmax_mm"]
    h = trends["H1_position_mm"]
    assert h.serials[-1] == "SN006" and len(h.values) == 6  # the part not inspected is left out
    assert h.lsl is None and h.usl == 0.5 and h.out_of_tolerance == [5]
    e = trends["E1_median_mm"]
    assert (e.lsl, e.usl) == (-0.5, 0.5) and e.cp == pytest.approx(1.0 / (6 * e.sigma))
    assert e.ucl == pytest.approx(e.mean + 3 * e.sigma) and not e.out_of_control
    assert math.isclose(trends["surface_absmax_mm"].usl, 0.5)


def test_trend_pdf_and_html(tmp_path):
    pypdf = pytest.importorskip("pypdf")
    paths = write_trend(_batch(tmp_path))
    pdf = pypdf.PdfReader(io.BytesIO(paths["trend_pdf"].read_bytes()))
    text = "".join(p.extract_text() for p in pdf.pages)
    for s in ("Batch trend report", "7 parts: 5 pass, 1 fail, 1 not inspected", "Cpk", "SN006",
              "H1 position 0.620 mm > 0.500", "SN999", "the file ends early", "Individuals control charts"):
        assert s in text, s
    assert len(pdf.pages) >= 2
    html = paths["trend_html"].read_text()
    assert html.count('<img src="data:image/png;base64,') == 3 and "SN999" in html and "Cpk" in html
