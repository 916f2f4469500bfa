"""The report's data: verdict and tables agree with the inspection."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bofr_report.tables import region_out_of_tolerance, report_data, verdict


def test_verdict_follows_the_rules(report_case):
    insp = report_case.insp
    df = insp.defects
    tol = insp.settings.tolerance
    v = verdict(insp)
    by = {c.kind: c for c in v.checks}
    assert by["Holes"].inspected == len(df.holes)
    assert by["Holes"].out_of_tolerance == sum(not h.passed for h in df.holes)
    assert by["Contour zones"].out_of_tolerance == sum(not z.passed for z in df.contours)
    assert by["Defect regions"].out_of_tolerance == sum(abs(r.peak_deviation) > tol / 2 for r in df.regions)
    assert by["Surface profile"].out_of_tolerance == int(np.max(np.abs(df.deviation)) > tol / 2)
    assert v.passed == (v.n_out == 0)
    assert v.word in ("PASS", "FAIL")
    assert v.provisional == insp.search.cancelled


def test_a_tighter_tolerance_fails_regions_and_surface(report_case):
    # Same measured deviations, a tolerance zone tighter than the largest one:
    # the surface profile and every region whose peak is beyond it must fail.
    insp = report_case.insp
    peak = float(np.max(np.abs(insp.defects.deviation)))
    assert peak > 0
    tight = dataclasses.replace(insp, settings=dataclasses.replace(insp.settings, tolerance=peak))
    v = verdict(tight)
    by = {c.kind: c for c in v.checks}
    assert by["Surface profile"].out_of_tolerance == 1
    assert not v.passed and v.word == "FAIL"
    expected = sum(region_out_of_tolerance(r.peak_deviation, peak) for r in insp.defects.regions)
    assert by["Defect regions"].out_of_tolerance == expected


def test_tables_have_one_row_per_feature(report_case):
    insp = report_case.insp
    d = report_data(insp, operator="X", part_name="P", created="2024-01-01 00:00:00")
    assert len(d.holes.rows) == len(insp.defects.holes)
    assert len(d.contours.rows) == len(insp.defects.contours)
    assert len(d.regions.rows) == len(insp.defects.regions)
    assert len(d.evaluations.rows) == len(insp.search.evaluations)
    for t in (d.holes, d.contours, d.regions):
        assert all(len(r) == len(t.columns) for r in t.rows)
        assert all(r[-1] in ("PASS", "FAIL") for r in t.rows)
        assert [r[-1] == "PASS" for r in t.rows] == t.status
    # units are stated on every length column
    assert all("(mm" in c for c in d.holes.columns[1:7])
    assert d.header.rows[0] == ["Part", "P"]
    assert ["Operator", "X"] in d.header.rows
    sel = [r for r in d.evaluations.rows if r[-1] == "selected"]
    assert len(sel) == 1 and sel[0][0] == str(insp.selected)


def test_report_data_is_deterministic(report_case):
    a = report_data(report_case.insp, created="2024-01-01 00:00:00")
    b = report_data(report_case.insp, created="2024-01-01 00:00:00")
    assert a == b
    assert a.part_name == "cad"  # default: the CAD file's stem


def test_refuses_to_overwrite_an_input(report_case, tmp_path):
    from bofr_core.errors import InputError
    from bofr_report import write_report

    victim = tmp_path / "report.pdf"
    victim.write_bytes(b"precious")
    insp = report_case.insp
    fake = dataclasses.replace(insp, scan_info=dataclasses.replace(insp.scan_info, path=str(victim)))
    with pytest.raises(InputError, match="refusing to overwrite"):
        write_report(fake, tmp_path)
    assert victim.read_bytes() == b"precious"
