"""deviations.csv round-trips against registered.ply and result.json."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from bofr_core import __version__


@pytest.fixture(scope="module")
def table(report_case):
    with open(report_case.paths["deviations_csv"], newline="", encoding="utf-8") as fh:
        first = fh.readline().rstrip("\n")
        rows = list(csv.DictReader(fh))
    return first, rows


def test_header(table):
    first, rows = table
    assert first == f"# units: mm; BOFR Inspect {__version__}"
    assert list(rows[0].keys()) == ["index", "x_mm", "y_mm", "z_mm", "deviation_mm", "strain", "region_id"]


def test_round_trip_against_registered_ply(table, report_case):
    from bofr_core.io import read_mesh

    _, rows = table
    mesh, _ = read_mesh(report_case.paths["registered"])
    n = mesh.n_vertices
    assert len(rows) == n == report_case.insp.scan.n_vertices
    assert [int(r["index"]) for r in rows] == list(range(n))
    xyz = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in rows])
    np.testing.assert_allclose(xyz, mesh.vertices, rtol=0, atol=1e-9)
    dev = np.array([float(r["deviation_mm"]) for r in rows])
    np.testing.assert_array_equal(dev, mesh.point_data["deviation"])
    strain = np.array([float(r["strain"]) for r in rows])
    np.testing.assert_array_equal(strain, mesh.point_data["strain"])
    rid = np.array([int(r["region_id"]) if r["region_id"] else -1 for r in rows])
    np.testing.assert_array_equal(rid, mesh.point_data["region_id"].astype(np.int64))


def test_consistent_with_result_json(table, report_case):
    _, rows = table
    doc = json.loads(report_case.paths["result"].read_text())
    assert doc["surface"]["n_vertices"] == len(rows)
    dev = np.array([float(r["deviation_mm"]) for r in rows])
    assert dev.min() == pytest.approx(doc["surface"]["min"], abs=1e-12)
    assert dev.max() == pytest.approx(doc["surface"]["max"], abs=1e-12)
    ids = [int(r["region_id"]) for r in rows if r["region_id"]]
    sizes = {rg["id"]: rg["size"] for rg in doc["defect_regions"]}
    assert {i: ids.count(i) for i in set(ids)} == sizes
    for rg in doc["defect_regions"]:
        members = [float(r["deviation_mm"]) for r in rows if r["region_id"] == str(rg["id"])]
        peak = max(members, key=abs)
        assert peak == pytest.approx(rg["peak_deviation"], abs=1e-12)
