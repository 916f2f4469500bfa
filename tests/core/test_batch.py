"""Batches on Dask (bofr_core.batch): tiny virtual parts on a LocalCluster, and
on a real `dask scheduler` / `dask worker` pair on 127.0.0.1 with a worker
killed mid-run."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from bofr_core.batch import load_batch, read_scans, run_batch  # noqa: E402
from bofr_core.errors import InputError  # noqa: E402
from bofr_core.io import write_mesh  # noqa: E402
from bofr_core.mesh import Mesh  # noqa: E402
from bofr_core.pipeline import InspectionSettings  # noqa: E402

HOLE = (40.0, 30.0, 6.0)


def plate(h: float, shift: float = 0.0, sag: float = 0.0, noise: float = 0.0, seed: int = 0) -> Mesh:
    """A 100 x 60 mm plate with one hole (shifted along x by ``shift``), bent by ``sag``."""
    import triangle

    xs, ys = np.arange(0.0, 100.0, h), np.arange(0.0, 60.0, h)
    outer = np.r_[np.c_[xs, 0 * xs], np.c_[0 * ys + 100, ys], np.c_[100 - xs, 0 * xs + 60], np.c_[0 * ys, 60 - ys]]
    a = 2 * np.pi * np.arange(24) / 24
    hole = np.c_[HOLE[0] + shift + HOLE[2] * np.cos(a), HOLE[1] + HOLE[2] * np.sin(a)]
    n0 = len(outer)
    seg = np.r_[np.c_[np.arange(n0), (np.arange(n0) + 1) % n0], n0 + np.c_[np.arange(24), (np.arange(24) + 1) % 24]]
    t = triangle.triangulate({"vertices": np.r_[outer, hole], "segments": seg,
                              "holes": [[HOLE[0] + shift, HOLE[1]]]}, f"pq30a{0.5 * h * h:.6f}Q")
    uv = t["vertices"]
    z = sag * np.sin(np.pi * uv[:, 0] / 100.0) + noise * np.random.default_rng(seed).standard_normal(len(uv))
    return Mesh(np.c_[uv, z], t["triangles"])


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    write_mesh(d / "cad.ply", plate(6.0))
    scans = []
    for i, shift in enumerate((0.0, 0.1, 0.25)):
        p = d / f"sn{i + 1:03d}.ply"
        write_mesh(p, plate(4.0, shift=shift, sag=1.5, noise=0.005, seed=i))
        scans.append(p)
    bad = d / "sn900.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return {"cad": d / "cad.ply", "scans": scans, "bad": bad, "dir": d}


SETTINGS = dict(evals=1, seed=0)


def test_read_scans_from_list_folder_and_csv(parts, tmp_path):
    d = parts["dir"]
    by_list = read_scans(parts["scans"])
    assert [p.serial for p in by_list] == ["sn001", "sn002", "sn003"]
    assert [p.serial for p in read_scans([d])] == ["cad", "sn001", "sn002", "sn003", "sn900"]
    lst = tmp_path / "parts.csv"
    lst.write_text("# serials of the lot\nserial,scan\nA-17," + str(parts["scans"][0]) + "\nA-18,"
                   + os.path.relpath(parts["scans"][1], tmp_path) + "\n")
    got = read_scans([lst])
    assert [(p.serial, Path(p.scan).name) for p in got] == [("A-17", "sn001.ply"), ("A-18", "sn002.ply")]
    with pytest.raises(InputError, match="given twice"):
        read_scans([parts["scans"][0], parts["scans"][0]])
    (tmp_path / "bad.csv").write_text("name,file\nx,y\n")
    with pytest.raises(InputError, match="serial and scan"):
        read_scans([tmp_path / "bad.csv"])
    with pytest.raises(InputError, match="no such scan"):
        read_scans([tmp_path / "nothing.ply"])


def test_local_cluster_batch_then_rerun_skips(parts, tmp_path):
    events = []
    scans = parts["scans"] + [parts["bad"]]
    out = tmp_path / "lot"
    b = run_batch(parts["cad"], scans, out, InspectionSettings(**SETTINGS), workers=2, progress=events.append)
    assert b.scheduler == "LocalCluster(2 workers)"
    status = {p.serial: (p.status, p.verdict) for p in b.parts}
    assert status["sn900"] == ("failed", "ERROR") and "sn900.ply" in b.parts[3].error
    assert all(status[s][0] == "done" and status[s][1] in ("PASS", "FAIL") for s in ("sn001", "sn002", "sn003"))
    for s in ("sn001", "sn002", "sn003"):
        assert json.loads((out / s / "result.json").read_text())["inputs"]["scan"]["name"] == f"{s}.ply"
    assert json.loads((out / "sn900" / "error.json").read_text())["error"].startswith("InputError")
    # progress: parts done / total with an ETA, the last one at 4 of 4
    batch_ev = [e for e in events if e.stage == "batch" and "serial" in e.data]
    assert [e.done for e in batch_ev] == [1, 2, 3, 4] and all(e.total == 4 for e in batch_ev)
    assert "ETA" in batch_ev[0].message and batch_ev[-1].data["eta_s"] == 0
    # summary.csv: header comment with the units, one row per part, the hole's deviation growing with its shift
    text = (out / "summary.csv").read_text()
    assert text.startswith("# BOFR Inspect") and "units: mm" in text.splitlines()[1]
    rows = list(csv.DictReader(ln for ln in text.splitlines() if not ln.startswith("#")))
    assert [r["serial"] for r in rows] == ["sn001", "sn002", "sn003", "sn900"]
    dev = [float(r["H1_position_mm"]) for r in rows[:3]]
    assert dev[0] < 0.05 and dev[1] == pytest.approx(0.1, abs=0.05) and dev[2] == pytest.approx(0.25, abs=0.05)
    assert {"E1_median_mm", "E1_min_mm", "E1_max_mm", "surface_rms_mm", "wall_s", "method", "selected"} <= set(rows[0])
    assert rows[3]["verdict"] == "ERROR" and rows[3]["H1_position_mm"] == ""
    # the same batch again, from the command line: the complete parts are skipped, the failed one tried again
    from bofr_core.cli import main

    stamps = [(out / s / "result.json").stat().st_mtime_ns for s in ("sn001", "sn002", "sn003")]
    assert main(["batch", str(parts["cad"]), *map(str, scans), "-o", str(out), "--evals", "1", "--workers", "1",
                 "--quiet"]) == 3  # sn900 still cannot be inspected
    b2 = load_batch(out)
    assert [p.status for p in b2.parts] == ["skipped"] * 3 + ["failed"]
    assert [p.features for p in b2.parts[:3]] == [p.features for p in b.parts[:3]]
    assert [(out / s / "result.json").stat().st_mtime_ns for s in ("sn001", "sn002", "sn003")] == stamps
    assert (out / "trend.pdf").stat().st_size > 10_000 and (out / "trend.html").is_file()


def test_a_part_that_cannot_be_inspected_exits_3_and_the_verdicts_are_the_reports(parts, tmp_path, capsys):
    """Exit codes of ``bofr batch`` (0 all inspected, whatever the verdicts; 3 some part could not be);
    the summary's verdict is the report's on the same inspection, passing and failing."""
    from bofr_core.cli import EXIT_NOT_INSPECTED, main
    from bofr_core.session import load_inspection
    from bofr_report.tables import verdict

    d = tmp_path / "scans"
    d.mkdir()
    write_mesh(d / "good.ply", plate(4.0, sag=1.5, noise=0.005, seed=3))
    write_mesh(d / "moved.ply", plate(4.0, shift=1.0, sag=1.5, noise=0.005, seed=4))  # H1 1 mm off: FAIL
    (d / "broken.ply").write_bytes(parts["bad"].read_bytes())
    out = tmp_path / "lot"
    argv = ["batch", str(parts["cad"]), "-o", str(out), "--evals", "1", "--workers", "1"]
    code = main(argv + [str(d)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert code == EXIT_NOT_INSPECTED == 3
    assert last.startswith("3 parts: 1 passed, 1 failed, 1 could not be inspected (0 already complete)"), last
    rows = {r["serial"]: r for r in csv.DictReader(ln for ln in (out / "summary.csv").read_text().splitlines()
                                                    if not ln.startswith("#"))}
    assert rows["broken"]["verdict"] == "ERROR" and rows["broken"]["status"] == "failed"
    assert "broken.ply" in rows["broken"]["error"] and rows["broken"]["H1_position_mm"] == ""
    assert (rows["good"]["verdict"], rows["moved"]["verdict"]) == ("PASS", "FAIL")
    assert "H1 position" in rows["moved"]["failures"] and float(rows["moved"]["H1_position_mm"]) > 0.5
    for s in ("good", "moved"):  # the other parts are complete, and their report says the same
        assert (out / s / "result.json").is_file() and (out / s / "members.npz").is_file()
        part = next(p for p in load_batch(out).parts if p.serial == s)
        v = verdict(load_inspection(out / s))
        assert v.word == part.verdict == rows[s]["verdict"] and (v.n_out > 0) == bool(part.failures)
    assert (out / "trend.pdf").is_file() and (out / "trend.html").is_file()
    # every part inspected (the failing one is a result, not an error): exit 0, the parts already complete
    assert main(argv + [str(d / "good.ply"), str(d / "moved.ply")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith(
        "2 parts: 1 passed, 1 failed, 0 could not be inspected (2 already complete)")
    # bad input of the whole batch: the usual code 2
    assert main(argv + [str(d / "nothing.ply")]) == 2


def test_summary_and_report_verdicts_agree_on_a_tighter_tolerance(parts, tmp_path):
    """The one rule (bofr_core.measure.verdict) on the saved result and on the inspection."""
    import dataclasses

    from bofr_core.batch import part_features
    from bofr_core.files import to_json
    from bofr_core.measure import inspection_verdict, result_verdict
    from bofr_core.pipeline import run_inspection
    from bofr_core.session import result_dict
    from bofr_report.tables import verdict

    insp = run_inspection(parts["cad"], parts["scans"][2], InspectionSettings(evals=1, seed=0, workers=1))
    words = []
    for tol in (1.0, 0.02):  # passes; then the surface (and maybe more) is out of tolerance
        tight = dataclasses.replace(insp, settings=dataclasses.replace(insp.settings, tolerance=tol))
        d = json.loads(to_json(result_dict(tight)))  # as saved in result.json
        _, fails, word = part_features(d)
        v = verdict(tight)
        assert word == v.word and bool(fails) == (v.n_out > 0)
        assert result_verdict(d) == inspection_verdict(insp.defects, tol)  # every check, count and sentence
        words.append(word)
    assert words == ["PASS", "FAIL"] and any(f.startswith("surface reaches") for f in fails)


def test_a_finished_task_whose_notification_is_lost_is_read_from_its_folder(tmp_path, monkeypatch):
    """The last resort of the batch's wait (dask/distributed#6074): a future that never says it is
    done, of a task the scheduler holds finished, is taken from the part's own folder."""
    import bofr_core.batch as bb

    class Future:
        def __init__(self, key):
            self.key = key

        def done(self):
            return False  # the lost notification

    class Client:
        def run_on_scheduler(self, fn, keys):
            return {"a": "memory", "b": "processing"}

    monkeypatch.setattr(bb, "POLL_S", 0.0)
    a, b = Future("a"), Future("b")
    gen = bb._completed(Client(), [a, b], None)
    assert next(gen) == (a, True)  # b is still running: not yielded
    (tmp_path / "error.json").write_text(json.dumps({"error": "InputError: scan x.ply: corrupt"}))
    assert bb._outcome_on_disk(tmp_path) == {"status": "failed", "error": "InputError: scan x.ply: corrupt",
                                             "wall_s": pytest.approx(float("nan"), nan_ok=True)}
    assert "neither" in bb._outcome_on_disk(tmp_path / "none")["error"]


def _spawn(args, log):
    return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=str(Path(__file__).resolve().parents[2]))


@pytest.fixture
def dask_cluster(tmp_path):
    """`dask scheduler` and two single-threaded `dask worker`s on 127.0.0.1, killed after the test."""
    from distributed import Client

    sched_file = tmp_path / "scheduler.json"
    log = open(tmp_path / "dask.log", "w", buffering=1)
    procs = [_spawn(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(sched_file)], log)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), (tmp_path / "dask.log").read_text()
        for _ in range(2):
            procs.append(_spawn(["worker", "--scheduler-file", str(sched_file), "--nthreads", "1", "--no-nanny",
                                 "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "0",
                                 "--death-timeout", "30"], log))
        address = json.loads(sched_file.read_text())["address"]
        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield address, procs
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
        log.close()


def test_real_scheduler_survives_a_killed_worker(parts, tmp_path, dask_cluster):
    from distributed import Client

    address, procs = dask_cluster
    scans = parts["scans"] + [parts["scans"][0]]
    lst = tmp_path / "lot.csv"
    lst.write_text("serial,scan\n" + "".join(f"P{i},{s}\n" for i, s in enumerate(scans)))
    out = tmp_path / "lot"
    box: dict = {}

    def run():
        try:
            box["batch"] = run_batch(parts["cad"], [lst], out, InspectionSettings(**SETTINGS), scheduler=address)
        except BaseException as exc:  # noqa: BLE001 (reported below)
            box["error"] = exc

    th = threading.Thread(target=run)
    th.start()
    killed = None
    with Client(address, timeout=30) as c:
        deadline = time.time() + 120
        while killed is None and time.time() < deadline and th.is_alive():
            busy = {w: ts for w, ts in c.processing().items() if ts}
            if busy:
                w = sorted(busy)[0]
                pid = c.run(os.getpid, workers=[w])[w]
                time.sleep(0.2)  # let it get into the inspection
                serial = str((c.processing().get(w) or [""])[0]).split("-")[2:3]
                if serial and not (out / serial[0] / "result.json").exists():  # still mid-run: kill it
                    os.killpg(next(p for p in procs[1:] if p.pid == pid).pid, signal.SIGKILL)
                    killed = serial[0]
            time.sleep(0.05)
    th.join(240)
    log = (tmp_path / "dask.log").read_text()
    assert killed is not None, "no task was seen running\n" + log[-3000:]
    assert not th.is_alive() and "error" not in box, f"{box.get('error')}\n{log[-3000:]}"
    b = box["batch"]
    assert [p.status for p in b.parts] == ["done"] * 4, [(p.serial, p.error) for p in b.parts]
    assert b.scheduler == address
    rows = [ln for ln in (out / "summary.csv").read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == 5
    assert all((out / f"P{i}" / "result.json").is_file() for i in range(4))  # the killed part's too


def test_a_zone_under_an_occlusion_fails_as_not_measured_not_as_a_deviation():
    from bofr_core.measure.verdict import HoleOutcome, ZoneOutcome, judge, result_verdict

    zones = [ZoneOutcome("E1", False, 0.01, 0.02, "not measured"), ZoneOutcome("E2", True, -0.1, 0.1)]
    v = judge([HoleOutcome("H1", True, False, 0.1)], zones, [], 0.2, 1.0, 1.0)
    assert v.word == "FAIL"
    assert v.failures == ["zone E1 not measured (the scan's edge is cut there: occlusion or exclusion)"]
    # the same from a saved result.json
    doc = {"settings": {"tolerance": 1.0}, "surface": {"min": -0.2, "max": 0.2},
           "holes": [{"name": "H1", "pass": True, "deviation": 0.1}],
           "contours": [{"name": "E1", "pass": False, "min": 0.01, "max": 0.02, "status": "not measured"},
                        {"name": "E2", "pass": True, "min": -0.1, "max": 0.1, "status": "measured"}]}
    assert result_verdict(doc).failures == v.failures
