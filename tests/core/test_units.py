"""Tests of bofr_core.units: unit conversion, and a CAD and a scan in different
units (or not of the same part) recognised in well under 2 s."""
from __future__ import annotations

import time

import numpy as np
import pytest

from bofr_core.errors import InputError
from bofr_core.io import read_mesh, write_mesh
from bofr_core.mesh import Mesh
from bofr_core.units import UNITS, UnitsMismatch, check_units, convert, part_size


def plate(a: float = 480.0, b: float = 350.0, n: int = 40, sag: float = 0.0, seed: int = 0) -> Mesh:
    """An a x b mm plate of about 2 n**2 triangles, jittered, optionally sagging (mm at the centre)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, a, n + 1), np.linspace(0, b, n + 1), indexing="ij")
    x = x + rng.uniform(-0.2, 0.2, x.shape) * a / n
    y = y + rng.uniform(-0.2, 0.2, y.shape) * b / n
    z = -sag * np.sin(np.pi * x / a) * np.sin(np.pi * y / b)
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    p, q, r, s = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    faces = np.vstack([np.c_[p, q, r], np.c_[p, r, s]])
    return Mesh(np.c_[x.ravel(), y.ravel(), z.ravel()], faces, "plate")


def rotated(m: Mesh, seed: int = 1) -> Mesh:
    """``m`` rotated and moved arbitrarily (a scan is in the scanner's frame)."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return m.copy(vertices=m.vertices @ q.T + [1000.0, -200.0, 55.0])


CAD = plate()
SCAN = rotated(plate(n=90, sag=6.0, seed=2))  # finer, sagging, elsewhere: the same part


def test_convert():
    m = Mesh(CAD.vertices / 1000.0, CAD.faces, "cad", {"t": np.arange(CAD.n_vertices, dtype=float)})
    out = convert(m, "m")
    assert np.allclose(out.vertices, CAD.vertices) and np.array_equal(out.faces, CAD.faces)
    assert out.name == "cad" and np.array_equal(out.point_data["t"], m.point_data["t"])
    assert np.array_equal(convert(m, "in").vertices, m.vertices * 25.4)
    assert convert(m, "mm") is m and m.vertices.max() < 1.0  # the input is not touched
    with pytest.raises(InputError, match="unknown unit 'cm'.*mm, m, in"):
        convert(m, "cm")


def test_part_size_ignores_frame_and_triangulation():
    rms, spread = part_size(CAD)
    rms2, spread2 = part_size(SCAN)
    # a uniform a x b rectangle: spreads a/sqrt(12), b/sqrt(12); RMS radius sqrt(a^2 + b^2)/sqrt(12)
    assert spread[:2] * np.sqrt(12) == pytest.approx([480, 350], rel=0.01) and spread[2] < 1e-9
    assert rms == pytest.approx(np.hypot(480, 350) / np.sqrt(12), rel=0.01)
    assert rms2 == pytest.approx(rms, rel=0.01) and spread2[:2] == pytest.approx(spread[:2], rel=0.01)


def test_same_part_same_units_passes():
    check_units(CAD, SCAN, "cad.stl", "scan.ply")
    check_units(CAD, plate(430, 330, seed=3))  # a scan a little short of the part is still the part


@pytest.mark.parametrize("cad_unit,scan_unit", [("m", "mm"), ("mm", "m"), ("in", "mm"), ("mm", "in"),
                                                ("m", "in"), ("in", "m")])
def test_unit_mismatch_names_unit_and_fix(cad_unit, scan_unit):
    cad = CAD.copy(vertices=CAD.vertices / UNITS[cad_unit])
    scan = SCAN.copy(vertices=SCAN.vertices / UNITS[scan_unit])
    with pytest.raises(UnitsMismatch) as exc:
        check_units(cad, scan, "cad.stl", "scan.ply")
    e = exc.value
    assert isinstance(e, InputError) and (e.cad_unit, e.scan_unit) == (cad_unit, scan_unit)
    msg = str(e)
    names = {"m": "metres", "in": "inches"}
    for who, unit in (("cad", cad_unit), ("scan", scan_unit)):
        if unit != "mm":
            name = "cad.stl" if who == "cad" else "scan.ply"
            assert f"--{who}-units {unit}" in msg and f"{name} is in {names[unit]}" in msg
        else:
            assert f"--{who}-units" not in msg
    assert "\n" not in msg
    check_units(convert(cad, e.cad_unit), convert(scan, e.scan_unit))  # the fix it names works


def test_micrometres_is_named_when_plausible():
    with pytest.raises(UnitsMismatch, match=r"--cad-units m.*or scan\.ply is in micrometres"):
        check_units(CAD, SCAN.copy(vertices=SCAN.vertices * 1000), "cad.stl", "scan.ply")


@pytest.mark.parametrize("factor", [0.2, 5.0, 100.0, 3000.0])
def test_sizes_no_unit_explains_are_not_the_same_part(factor):
    with pytest.raises(UnitsMismatch, match="not the same part") as exc:
        check_units(CAD, SCAN.copy(vertices=SCAN.vertices * factor), "cad.stl", "scan.ply")
    assert exc.value.cad_unit is None and exc.value.scan_unit is None


def test_different_proportions_are_not_the_same_part():
    strip = plate(900, 120)  # about the same RMS size as the 480 x 350 plate, another shape
    assert 0.5 < part_size(strip)[0] / part_size(CAD)[0] < 2
    with pytest.raises(UnitsMismatch, match="proportions differ"):
        check_units(CAD, strip, "cad.stl", "strip.ply")


def test_metres_cad_is_recognised_in_under_2_s(tmp_path):
    big = rotated(plate(n=300, sag=5.0, seed=4))  # 180k triangles, as a real scan
    write_mesh(tmp_path / "cad.ply", CAD.copy(vertices=CAD.vertices / 1000.0))
    write_mesh(tmp_path / "scan.ply", big)
    t0 = time.perf_counter()
    cad, _ = read_mesh(tmp_path / "cad.ply")
    scan, _ = read_mesh(tmp_path / "scan.ply")
    with pytest.raises(UnitsMismatch, match="cad.ply is in metres; convert with --cad-units m"):
        check_units(cad, scan, "cad.ply", "scan.ply")
    assert time.perf_counter() - t0 < 2.0
