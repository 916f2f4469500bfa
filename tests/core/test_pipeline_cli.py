"""The CLI and the pipeline end to end, on the bundled demo case (small budgets); the user
mistakes of issue 15 (exit 2, one line, before any work) and the units of the inputs."""
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from bofr_core.cli import main
from bofr_core.data import demo_case
from bofr_core.errors import InputError
from bofr_core.io import read_mesh
from bofr_core.pipeline import InspectionSettings, run_inspection
from bofr_core.session import load_inspection

CAD = demo_case() / "cad.ply"
SCAN = demo_case() / "scan.ply"


def test_register_writes_same_mesh_and_json(tmp_path, capsys):
    out, js = tmp_path / "reg.ply", tmp_path / "reg.json"
    rc = main(["register", str(CAD), str(SCAN), "-o", str(out), "--json", str(js), "--max-iter", "5", "--tol", "0",
               "--quiet"])
    assert rc == 0
    scan, _ = read_mesh(SCAN)
    reg, _ = read_mesh(out)
    assert reg.n_vertices == scan.n_vertices
    np.testing.assert_array_equal(reg.faces, scan.faces)
    d = json.loads(js.read_text())
    assert d["units"] == "mm" and d["iterations"] == 5
    for k in ("hausdorff", "strain", "stretch", "qos", "alignment", "timing"):
        assert k in d
    assert np.asarray(d["alignment"]["transform"]).shape == (4, 4)
    assert capsys.readouterr().err == ""  # --quiet


@pytest.mark.parametrize(
    "args, needle",
    [
        (["register", "nope.ply", str(SCAN), "-o", "x.ply"], "nope.ply"),
        (["register", str(CAD), str(SCAN), "-o", "x.obj"], ".ply or .stl"),
        (["inspect", str(CAD), str(SCAN), "-o", "d", "--w", "1.5"], "--w"),
        (["inspect", str(CAD), str(SCAN), "-o", "d", "--bounds", "lam=3"], "NAME=LOW:HIGH"),
        (["inspect", str(CAD), str(SCAN), "-o", "d", "--method", "bofr2", "--bounds", "gamma=1:2"], "gamma"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, monkeypatch, capsys, args, needle):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("bofr: error:") and needle in err
    assert "Traceback" not in err


def test_refuses_to_overwrite_an_input(tmp_path, capsys):
    scan_copy = tmp_path / "scan.ply"
    shutil.copy(SCAN, scan_copy)
    before = scan_copy.read_bytes()
    assert main(["register", str(CAD), str(scan_copy), "-o", str(scan_copy), "--max-iter", "1", "--quiet"]) == 2
    assert scan_copy.read_bytes() == before


@pytest.fixture(scope="module")
def inspected(tmp_path_factory):
    out = tmp_path_factory.mktemp("inspect")
    rc = main(["inspect", str(CAD), str(SCAN), "-o", str(out), "--method", "bofr2", "--evals", "4", "--quiet"])
    assert rc == 0
    return out


def test_inspect_writes_every_file(inspected):
    d = json.loads((inspected / "result.json").read_text())
    assert d["format"] == "bofr-inspect-result" and d["units"] == "mm"
    for k in ("version", "inputs", "settings", "warnings", "alignment", "evaluations", "pareto", "selected",
              "timing", "holes", "contours", "defect_regions"):
        assert k in d, k
    assert len(d["inputs"]["scan"]["sha256"]) == 64
    assert len(d["evaluations"]) == 4
    for e in d["evaluations"]:
        for k in ("lam", "beta", "hausdorff", "strain", "stretch", "qos", "iterations", "seconds", "ok"):
            assert k in e
    assert d["selected"] in d["pareto"]
    assert d["timing"]["total_s"] > 0
    scan, _ = read_mesh(SCAN)
    reg, _ = read_mesh(inspected / "registered.ply")
    np.testing.assert_array_equal(reg.faces, scan.faces)
    assert set(reg.point_data) >= {"deviation", "strain"}
    assert len(d["holes"]) == 3


def test_inspect_is_deterministic(inspected, tmp_path):
    rc = main(["inspect", str(CAD), str(SCAN), "-o", str(tmp_path), "--method", "bofr2", "--evals", "4", "--quiet"])
    assert rc == 0
    a = json.loads((inspected / "result.json").read_text())
    b = json.loads((tmp_path / "result.json").read_text())
    strip = lambda evs: [{k: v for k, v in e.items() if not k.endswith("seconds")} for e in evs]  # noqa: E731
    assert strip(a["evaluations"]) == strip(b["evaluations"])
    assert a["pareto"] == b["pareto"] and a["selected"] == b["selected"]


def test_saved_inspection_reopens_without_search(inspected, monkeypatch):
    import bofr_core.search as search

    monkeypatch.setattr(search, "run_search", lambda *a, **k: pytest.fail("the search ran again"))
    insp = load_inspection(inspected)
    d = json.loads((inspected / "result.json").read_text())
    assert insp.selected == d["selected"]
    reg, _ = read_mesh(inspected / "registered.ply")
    np.testing.assert_allclose(insp.registered.vertices, reg.vertices, atol=1e-12)
    np.testing.assert_allclose(insp.defects.deviation, reg.point_data["deviation"], atol=1e-12)


def test_show_member_returns_a_new_complete_inspection(inspected):
    import dataclasses

    from bofr_core.errors import InputError
    from bofr_core.pipeline import show_member

    insp = load_inspection(inspected)
    first = insp.selected
    other = next(i for i in sorted(insp.member_vertices) if i != first)
    before = insp.defects.deviation.copy()
    shown = show_member(insp, other)
    assert shown is not insp and shown.selected == shown.member.index == shown.search.selected == other
    assert insp.selected == insp.search.selected == first  # the old one is unchanged
    np.testing.assert_array_equal(insp.defects.deviation, before)
    assert not np.allclose(shown.registered.vertices, insp.registered.vertices)
    assert shown.search.evaluations is insp.search.evaluations and shown.recommended == insp.recommended
    assert show_member(shown, first).criteria.scalars() == insp.criteria.scalars()  # deterministic
    with pytest.raises(dataclasses.FrozenInstanceError):
        shown.member = insp.member
    with pytest.raises(InputError, match="successful evaluations"):
        show_member(insp, 99)


def test_a_session_saved_without_recommended_gets_it_from_the_core(inspected, tmp_path):
    d = json.loads((inspected / "result.json").read_text())
    assert d["recommended"] is not None
    shutil.copytree(inspected, tmp_path / "old")
    del d["recommended"]  # as written before the search recorded it
    (tmp_path / "old" / "result.json").write_text(json.dumps(d))
    saved = json.loads((inspected / "result.json").read_text())["recommended"]
    insp = load_inspection(tmp_path / "old")
    assert insp.recommended == insp.search.recommended == saved


def test_cancel_before_any_evaluation_raises():
    from bofr_core.errors import Cancelled
    from bofr_core.progress import CancelToken

    tok = CancelToken()
    tok.cancel()
    with pytest.raises(Cancelled):
        run_inspection(CAD, SCAN, InspectionSettings(method="bofr2", evals=2), cancel=tok)


def test_cpd_evaluation_does_not_depend_on_earlier_ones():
    """Worker processes evaluate different subsets: a result must depend only on its own parameters."""
    from bofr_core.registration.cpd_registrar import CPDRegistrar
    from bofr_core.proximity import SurfaceQuery

    cad, _ = read_mesh(CAD)
    scan, _ = read_mesh(SCAN)
    q = SurfaceQuery(cad)

    def registrar():
        r = CPDRegistrar(max_iter=25, tol=0)
        r.prepare(scan, cad, q)
        return r

    warm = registrar()
    warm.register({"lam": 0.1, "beta": 1.0})  # weak regulariser: refines its kernel
    after = warm.register({"lam": 3.0, "beta": 1.0})
    fresh = registrar().register({"lam": 3.0, "beta": 1.0})
    np.testing.assert_array_equal(after.vertices, fresh.vertices)
    # nor on how many threads the search gave it (lone jobs get both cores)
    threaded = registrar().register({"lam": 3.0, "beta": 1.0}, threads=2)
    np.testing.assert_array_equal(threaded.vertices, fresh.vertices)


# ------------------------------------------------------------------ issue 15: user mistakes are exit 2, one line
DEEP = "[" * 100_000 + "]" * 100_000


@pytest.mark.parametrize("case, argv, needle", [
    ("zones vertex_ids 'abc'", ["--zones", {"name": "A", "vertex_ids": "abc"}], "vertex_ids must be a list"),
    ("zones vertex_ids 12", ["--zones", {"name": "A", "vertex_ids": 12}], "vertex_ids must be a list"),
    ("zones vertex_ids [null]", ["--zones", {"name": "A", "vertex_ids": [None]}], "vertex_ids must be a non-empty"),
    ("zones arc_interval [1]", ["--zones", {"name": "A", "arc_interval": [1]}], "arc_interval must be two numbers"),
    ("zones ragged polyline", ["--zones", {"name": "A", "polyline": [[0, 0, 0], [1, 2]]}], "point 1 must be 3"),
    ("zones 100,000-deep", ["--zones", DEEP], "nested too deeply"),
    ("-o under /proc", ["-o", "/proc/bofr-out"], "-o /proc/bofr-out: cannot write there"),
    ("-o parent is a file", ["-o", "FILE/out"], "is a file, so nothing can be made inside it"),
    ("-o 300-character name", ["-o", "x" * 300], "at most 255"),
    ("-o ''", ["-o", ""], "-o is empty"),
    ("-o is an input", ["-o", str(SCAN)], "is an input file"),
    ("--evals 0", ["--evals", "0"], "--evals must be an integer in [1, 10000]"),
    ("--cad-units m on a STEP", ["--cad-units", "m", "--cad-chord-tol", "-1"], "--cad-chord-tol must be"),
])
def test_inspect_mistakes_exit_2_with_one_line_before_any_work(tmp_path, monkeypatch, capsys, case, argv, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("x")
    args = []
    for a in argv:
        if not isinstance(a, str) or a == DEEP:
            (tmp_path / "zones.json").write_text(a if isinstance(a, str) else json.dumps([a]))
            a = "zones.json"
        args.append(a)
    if "-o" not in args:
        args += ["-o", "out"]
    t0 = time.perf_counter()
    assert main(["inspect", str(CAD), str(SCAN), *args, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bofr: error:") and needle in err, err
    assert "Please report" not in err and time.perf_counter() - t0 < 5  # refused before the search
    assert sorted(os.listdir(tmp_path)) == sorted(["FILE"] + ["zones.json"] * ("zones.json" in args))


@pytest.mark.parametrize("argv, needle", [
    (["synth", "A1", "-o", "d", "--seed", "-1"], "--seed must be an integer in [0, 2147483647], got -1"),
    (["synth", "A1", "-o", "FILE"], "-o FILE: exists and is a file"),
    (["register", str(CAD), str(SCAN), "-o", "r.ply", "--max-iter", "0"], "--max-iter must be an integer in [1,"),
    (["register", str(CAD), str(SCAN), "-o", "r.ply", "--lam", "-2"], "--lam must be a number"),
    (["register", str(CAD), str(SCAN), "-o", "FILE/r.ply"], "is a file, so nothing can be made inside it"),
])
def test_synth_and_register_mistakes_exit_2(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("x")
    assert main(argv + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bofr: error:") and needle in err, err
    assert os.listdir(tmp_path) == ["FILE"]


def test_only_a_bug_asks_to_be_reported(tmp_path, monkeypatch, capsys):
    import bofr_core.pipeline as pipeline

    monkeypatch.setattr(pipeline, "run_inspection", lambda *a, **k: [][1])
    monkeypatch.setattr("pathlib.Path.home", lambda: tmp_path)
    assert main(["inspect", str(CAD), str(SCAN), "-o", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("bofr: internal error (IndexError") and "Please report it" in err and err.count("\n") == 1


# ------------------------------------------------------------------ issue 15: units
@pytest.fixture(scope="module")
def metres_cad(tmp_path_factory):
    from bofr_core.io import write_mesh

    cad, _ = read_mesh(CAD)
    p = tmp_path_factory.mktemp("units") / "cad_m.ply"
    write_mesh(p, cad.copy(vertices=cad.vertices / 1000.0))
    return p


def test_a_metres_cad_is_named_as_such_in_under_2_s(metres_cad, tmp_path):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "bofr_core", "inspect", str(metres_cad), str(SCAN), "-o",
                        str(tmp_path / "o"), "--quiet"], capture_output=True, text=True, timeout=60)
    wall = time.perf_counter() - t0
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "cad_m.ply is in metres" in r.stderr and "--cad-units m" in r.stderr
    assert wall < 2.0, f"{wall:.2f} s"
    assert not (tmp_path / "o").exists()


def test_cad_units_converts_and_drops_the_read_time_warning(metres_cad):
    from bofr_core.units import UnitsMismatch

    with pytest.raises(UnitsMismatch) as err:
        run_inspection(metres_cad, SCAN, InspectionSettings(evals=1, workers=1))
    assert (err.value.cad_unit, err.value.scan_unit) == ("m", "mm")
    insp = run_inspection(metres_cad, SCAN, InspectionSettings(evals=1, workers=1, cad_units="m"))
    v = insp.cad_info.validation
    assert not any("is the file in" in w for w in v["warnings"]) and v["units"].startswith("m, converted")
    assert 590 < insp.cad.size < 600 and 590 < v["bbox_diagonal_mm"] < 600
    cad, _ = read_mesh(CAD)
    np.testing.assert_allclose(insp.cad.vertices, cad.vertices, rtol=1e-12, atol=1e-9)
    with pytest.raises(InputError, match="--scan-units must be one of mm, m, in"):
        run_inspection(metres_cad, SCAN, InspectionSettings(scan_units="cm"))


def test_register_takes_the_units_too(metres_cad, tmp_path, capsys):
    out = tmp_path / "r.ply"
    assert main(["register", str(metres_cad), str(SCAN), "-o", str(out), "--max-iter", "2", "--quiet"]) == 2
    assert "--cad-units m" in capsys.readouterr().err and not out.exists()
    assert main(["register", str(metres_cad), str(SCAN), "-o", str(out), "--max-iter", "2", "--cad-units", "m",
                 "--quiet"]) == 0
    assert read_mesh(out)[0].n_vertices == read_mesh(SCAN)[0].n_vertices
