"""The one settings schema (issue 15): CLI flags, zone files, GUI fields and saved settings are
checked by bofr_core.schema -- types, ranges, sizes, nesting -- and a mistake is one InputError
line naming the setting."""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from bofr_core.data import demo_case
from bofr_core.errors import InputError
from bofr_core.pipeline import InspectionSettings
from bofr_core.schema import check_depth, check_settings, check_zones, parse_json, read_json, read_zones


@pytest.mark.parametrize("key, value, needle", [
    ("evals", 0, "--evals must be an integer in [1, 10000], got 0"),
    ("evals", 2.5, "--evals must be an integer"),
    ("evals", True, "--evals must be an integer"),
    ("tolerance", -1.0, "--tolerance must be a number in (0, 10000] mm, got -1.0"),
    ("tolerance", "1", "--tolerance must be a number"),
    ("tolerance", float("nan"), "--tolerance must be a number"),
    ("tolerance", 10**400, "--tolerance must be a number"),
    ("noise", 0.0, "--noise must be a number in (0, 1000] mm"),
    ("w", 1.0, "--w must be a number in [0, 1)"),
    ("seed", -1, "--seed must be an integer in [0, 2147483647], got -1"),
    ("seed", 2**31, "--seed must be an integer"),
    ("align", "yes", "--no-align must be true or false"),
    ("select", -1, "--select must be an integer"),
    ("max_scan_triangles", 99, "--max-scan-triangles must be an integer in [100,"),
    ("workers", 0, "--workers must be an integer in [1, 64]"),
    ("alpha", 0.5, "alpha must be a number in (0, 0.5)"),
    ("time_limit", 0, "--time-limit must be a number in (0,"),
    ("cad_chord_tol", -0.1, "--cad-chord-tol must be a number in (0, 100] mm"),
    ("cad_units", "cm", "--cad-units must be one of mm, m, in, got 'cm'"),
    ("scan_units", None, "--scan-units must be one of mm, m, in, got None"),
    ("method", [1], "--method must be one of sheet, bofr2, bofr1, got [1]"),
    ("cad_side", "up", "--cad-side must be one of"),
    ("yield_strength_mpa", 0, "yield_strength_mpa must be a number in (0,"),
    ("bounds", {"lam": [3]}, "--bounds lam must be two numbers [LOW, HIGH]"),
    ("bounds", {"lam": [3, 1]}, "--bounds lam: LOW must be below HIGH"),
    ("bounds", "lam=1:2", "--bounds must be a JSON object"),
    ("zones", {"name": "A"}, "--zones must be a list of zones"),
    ("probes", [{"point": [1, 2]}], "--probe 0: point must be [x, y, z] in mm"),
    ("sections", [{"axis": "w", "value": 1}], "--section 0: axis must be x, y or z"),
    ("sections", [{"axis": "x", "value": "a"}], "--section 0: value must be a number"),
    ("colour_scale", {"low": "0"}, "colour_scale.low must be a number"),
    ("colour_scale", {"gamma": 1}, "colour_scale: unknown keys ['gamma']"),
    ("exclude_vertices", [1, -2], "exclude_vertices must be vertex indices of the scan"),
])
def test_each_setting_is_checked_and_named(key, value, needle):
    s = InspectionSettings()
    setattr(s, key, value)
    with pytest.raises(InputError) as err:
        s.validate()
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_values_from_the_gui_and_numpy_are_accepted_and_normalised():
    s = InspectionSettings(evals=np.int64(4), tolerance=np.float32(0.5), seed=3, workers=1,
                           zones=[{"name": "A", "polyline": ((0, 0, 0), (1.5, 0, 0))}],
                           bounds={"stiffness": (3e3, 1e4)})
    s.validate()
    assert s.zones == [{"name": "A", "polyline": [[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]]}]
    assert InspectionSettings.from_dict(s.to_dict()).to_dict() == s.to_dict()


def test_saved_settings_are_read_strictly_and_named_by_file():
    d = InspectionSettings().to_dict()
    d["not a setting"] = 1  # settings of a later version: ignored
    assert InspectionSettings.from_dict(d) == InspectionSettings()
    for key, bad in (("tolerance", -1.0), ("evals", "8"), ("bounds", [1, 2]), ("zones", [{"name": 3}])):
        with pytest.raises(InputError, match=rf"^out/result.json: settings\.{key}"):
            InspectionSettings.from_dict({**d, key: bad}, "out/result.json: settings")
    with pytest.raises(InputError, match="must be a JSON object"):
        InspectionSettings.from_dict([d], "x.json")


@pytest.mark.parametrize("zones, needle", [
    ([{"name": "A", "vertex_ids": "abc"}], "vertex_ids must be a list of CAD vertex numbers, got 'abc'"),
    ([{"name": "A", "vertex_ids": 12}], "vertex_ids must be a list of CAD vertex numbers, got 12"),
    ([{"name": "A", "vertex_ids": [None]}], "vertex_ids must be a non-empty list of CAD vertex numbers"),
    ([{"name": "A", "vertex_ids": [1, True]}], "vertex_ids must be a non-empty list"),
    ([{"name": "A", "arc_interval": [1]}], "arc_interval must be two numbers [s0, s1]"),
    ([{"name": "A", "arc": [0, "1"]}], "arc must be two numbers"),
    ([{"name": "A", "polyline": [[0, 0, 0], [1, 2]]}], "polyline: point 1 must be 3 finite numbers like point 0"),
    ([{"name": "A", "polyline": [[0, 0, 0], [1, 2, None]]}], "point 1 must be 3 finite numbers"),
    ([{"name": "A", "polyline": []}], "polyline must hold at least one point"),
    ([{"name": "A"}], "give exactly one of polyline, arc_interval or vertex_ids (got none)"),
    ([{"name": "A", "vertex_ids": [1], "arc_interval": [0, 1]}], "give exactly one of"),
    ([{"name": "", "vertex_ids": [1]}], '"name" must be a text of 1 to 200 characters'),
    ([{"vertex_ids": [1]}], '"name" must be a text'),
    ([{"name": "A", "vertex_ids": [1], "colour": "red"}], "unknown keys ['colour']"),
    ([{"name": "A", "vertex_ids": [1], "width": -1}], "width must be a number in (0, 10000] mm"),
    (["A"], "zone 0 must be a JSON object"),
    ("A", "must be a list of zones"),
])
def test_zone_mistakes_are_named(zones, needle):
    with pytest.raises(InputError) as err:
        check_zones(zones, "--zones z.json")
    assert needle in str(err.value) and str(err.value).startswith("--zones z.json")


def test_zone_files(tmp_path):
    zones = read_zones(demo_case() / "zones.json")  # {"units": "mm", "zones": [...]}, as bofr synth writes
    assert [z["name"] for z in zones] == ["contour-A", "contour-B", "contour-C", "contour-D"]
    p = tmp_path / "z.json"
    p.write_text(json.dumps({"units": "in", "zones": []}))
    with pytest.raises(InputError, match='units must be "mm"'):
        read_zones(p)
    p.write_text(json.dumps([{"name": "A", "arc_interval": [10, 20.5], "width": 2}]))
    assert read_zones(p) == [{"name": "A", "arc_interval": [10.0, 20.5], "width": 2.0}]


@pytest.mark.parametrize("text, needle", [
    ('{"a": NaN}', "NaN is not a JSON number"),
    ('{"a": -Infinity}', "-Infinity is not a JSON number"),
    ('{"a": 1e400}', "the number 1e400 is out of range"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ("[" * 40 + "]" * 40, "nested too deeply"),
    ('{"a": ' + "9" * 5000 + "}", "not valid JSON"),
    ('{"a": 1', "not valid JSON"),
])
def test_json_is_parsed_strictly(text, needle):
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="^f.json: ") as err:
        parse_json(text, "f.json")
    assert needle in str(err.value) and time.perf_counter() - t0 < 1.0


def test_nesting_is_measured_without_recursion():
    deep: list = []
    for _ in range(100_000):
        deep = [deep]
    with pytest.raises(InputError, match="nested too deeply"):
        check_depth({"a": deep}, "x")
    check_depth({"a": [[1, 2], {"b": [3]}]}, "x", max_depth=4)


def test_json_files_that_are_not_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_json(tmp_path / "none.json", "--zones none.json")
    with pytest.raises(InputError, match="not a regular file"):
        read_json(tmp_path, "--zones dir")
    fifo = tmp_path / "z.json"
    os.mkfifo(fifo)
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="not a regular file"):
        read_json(fifo, "--zones z.json")  # refused unopened: a FIFO would block forever
    assert time.perf_counter() - t0 < 1.0
    bad = tmp_path / "b.json"
    bad.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match="not UTF-8"):
        read_json(bad, "b.json")
    big = tmp_path / "big.json"
    big.write_bytes(b" " * 2048)
    with pytest.raises(InputError, match="too large"):
        read_json(big, "big.json", max_bytes=1024)


def test_check_settings_keeps_only_known_settings():
    out = check_settings({"tolerance": 2, "evals": None, "colour": "red"})
    assert out == {"tolerance": 2.0, "evals": None} and isinstance(out["tolerance"], float)
