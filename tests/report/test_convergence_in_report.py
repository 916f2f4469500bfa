"""The report says plainly when registrations did not converge or the time guard stopped the search
(issue 10), and lists the time limit and the vertices excluded by hand among the settings."""
from __future__ import annotations

import dataclasses

from bofr_report.html import build_html
from bofr_report.tables import report_data


def troubled(insp):
    """``insp`` as if its selected registration hit its iteration cap and the search its time limit."""
    sr = insp.search
    evs = [dataclasses.replace(e, converged=False) if e.index == insp.selected else e for e in sr.evaluations]
    guard = {"search_limit_s": 30.0, "evaluation_limit_s": 12.0, "timed_out": [], "search_time_up": True}
    settings = dataclasses.replace(insp.settings, time_limit=30.0, exclude_vertices=[0, 1, 2])
    return dataclasses.replace(insp, search=dataclasses.replace(sr, evaluations=evs, time_guard=guard),
                               settings=settings)


def row(table, label):
    return next(r for r in table.rows if r[0] == label)


def test_a_clean_search_says_it_converged(report_case):
    data = report_data(report_case.insp, created="2024-01-01")
    assert row(data.registration, "Converged")[1] == "yes"
    assert not any("converge" in w for w in data.warnings)


def test_no_convergence_and_the_time_limit_are_said_plainly(report_case):
    data = report_data(troubled(report_case.insp), created="2024-01-01")
    conv = row(data.registration, "Converged")
    assert conv[1].startswith("NO") and "1 of" in conv[2] and "time limit (30 s)" in conv[2]
    assert any("did NOT converge" in w for w in data.warnings)
    assert any("stopped at its time limit" in w for w in data.warnings)
    assert row(data.settings, "Search time limit (s)")[1] == "30"
    assert row(data.settings, "Scan vertices excluded by hand")[1] == "3"
    html = build_html(data, {})
    assert "did NOT converge" in html and "NO: stopped at its iteration cap" in html
