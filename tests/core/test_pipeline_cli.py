"""The CLI and the pipeline end to end, on the bundled demo case (small budgets)."""
import json
import shutil

import numpy as np
import pytest

from bofr_core.cli import main
from bofr_core.data import demo_case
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
