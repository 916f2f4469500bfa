"""Sessions (issue 15): the output set is written as one unit -- SIGKILL at any moment
leaves the complete old set or the complete new one, stale files go, temporary
files never stay -- and a saved session is reopened as untrusted input: hostile
result.json / members.npz variants are refused with one line naming the file,
with bounded memory."""
from __future__ import annotations

import io
import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import textwrap
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from bofr_core.data import demo_case
from bofr_core.errors import InputError
from bofr_core.pipeline import InspectionSettings, run_inspection, show_member
from bofr_core.session import load_inspection, write_outputs
from bofr_core.staging import STAGE_PREFIX, check_output_dir

DEMO = demo_case()
SET = {"registered.ply", "result.json", "members.npz"}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One small inspection of the demo case, saved."""
    insp = run_inspection(DEMO / "cad.ply", DEMO / "scan.ply", InspectionSettings(evals=3, workers=1))
    out = tmp_path_factory.mktemp("session") / "out"
    write_outputs(insp, out)
    return insp, out


def fake_report(text: bytes):
    """An ``extra`` writer standing for the report: one report.pdf holding ``text``."""
    def write(d: Path) -> dict:
        (d / "report.pdf").write_bytes(text)
        return {"report_pdf": d / "report.pdf"}
    return write


def leftovers(parent: Path) -> list[str]:
    return sorted(n for n in os.listdir(parent) if n.startswith(".bofr-"))


# ------------------------------------------------------------------ one unit
def test_the_set_replaces_the_old_one_whole(saved, tmp_path):
    insp, _ = saved
    out = tmp_path / "o"
    paths = write_outputs(insp, out, extra=fake_report(b"A"))
    assert set(os.listdir(out)) == SET | {"report.pdf"} and paths["report_pdf"] == out / "report.pdf"
    (out / "notes.txt").write_text("the user's")  # not an output: kept
    (out / ".registered.ply.x1y2.tmp").write_bytes(b"half")  # an older version's leftover: dropped
    paths = write_outputs(insp, out)  # no report this time: the old one is stale
    assert set(os.listdir(out)) == SET | {"notes.txt"}
    assert (out / "notes.txt").read_text() == "the user's"
    assert all(p.parent == out and p.is_file() for p in paths.values())
    d = json.loads((out / "result.json").read_text())
    assert set(d["files"]) == {"registered.ply", "members.npz"}
    assert leftovers(tmp_path) == []


def test_a_failed_or_cancelled_write_leaves_the_old_set(saved, tmp_path):
    from bofr_core.errors import Cancelled
    from bofr_core.progress import CancelToken

    insp, _ = saved
    out = tmp_path / "o"
    write_outputs(insp, out, extra=fake_report(b"old"))
    before = {n: (out / n).read_bytes() for n in os.listdir(out)}

    def broken(d: Path) -> dict:
        (d / "report.pdf").write_bytes(b"new")
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError):
        write_outputs(insp, out, extra=broken)
    tok = CancelToken()
    tok.cancel()
    with pytest.raises(Cancelled):
        write_outputs(insp, out, cancel=tok)
    assert {n: (out / n).read_bytes() for n in os.listdir(out)} == before
    assert leftovers(tmp_path) == []


def test_an_input_in_the_folder_is_never_replaced(saved, tmp_path):
    insp, _ = saved
    victim = tmp_path / "o" / "registered.ply"
    victim.parent.mkdir()
    victim.write_bytes(b"precious")
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        write_outputs(insp, victim.parent, inputs=(victim,))
    assert victim.read_bytes() == b"precious"


KILLER = textwrap.dedent('''
    import json, os, random, signal, sys, time
    from pathlib import Path
    from bofr_core.pipeline import show_member
    from bofr_core.session import _check_fingerprints, load_inspection, write_outputs

    src, target, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    a = load_inspection(src)
    b = show_member(a, next(i for i in sorted(a.member_vertices) if i != a.selected))

    def report(d):
        (d / "report.pdf").write_bytes(b"A")
        return {}

    t0 = time.perf_counter()
    write_outputs(a, target, extra=report)
    write_outputs(b, target)
    cycle = time.perf_counter() - t0  # the time to write both sets, on this machine now
    rng = random.Random(15)
    states, staged = [], 0
    for k in range(n):
        pid = os.fork()
        if pid == 0:  # the writer: new sets, one after the other, until killed
            first, second = ((a, report), (b, None)) if k % 2 else ((b, None), (a, report))
            while True:
                write_outputs(first[0], target, extra=first[1])
                write_outputs(second[0], target, extra=second[1])
        time.sleep(rng.uniform(0.0, 2.0 * cycle))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        staged += any(x.startswith(".bofr-stage-") and "-%d-" % pid in x for x in os.listdir(target.parent))
        names = sorted(os.listdir(target))
        d = json.loads((target / "result.json").read_text())
        _check_fingerprints(d, target, target / "result.json")  # raises on a mixed folder
        has_report = "report.pdf" in names
        ok = (names == sorted(["members.npz", "registered.ply", "result.json"] + ["report.pdf"] * has_report)
              and d["selected"] == (a.selected if has_report else b.selected)
              and (not has_report or (target / "report.pdf").read_bytes() == b"A"))
        states.append({"names": names, "selected": d["selected"], "ok": ok})
    write_outputs(b, target)  # a write after the kills removes what they left beside
    back = load_inspection(target)
    print(json.dumps({"states": states, "staged": staged, "final": back.selected,
                      "left": [x for x in os.listdir(target.parent) if x.startswith(".bofr-")]}))
''')


def test_sigkill_at_any_moment_leaves_the_old_or_the_new_set(saved, tmp_path):
    insp, src = saved
    target = tmp_path / "o"
    n = 12
    r = subprocess.run([sys.executable, "-c", KILLER, str(src), str(target), str(n)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert all(s["ok"] for s in res["states"]), res["states"]
    assert res["staged"] >= n // 2  # the kills did land in the middle of writes
    assert len({s["selected"] for s in res["states"]}) == 2  # both sets were seen, never a mix
    assert res["left"] == [] and not any(n.startswith(".") for n in os.listdir(target))


@pytest.mark.parametrize("case", ["empty", "file", "parent-file", "proc", "long", "cwd", "subfolder"])
def test_output_folders_that_cannot_work_are_refused_before_any_work(tmp_path, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "f").write_text("x")
    (tmp_path / "d" / "sub").mkdir(parents=True)
    path, needle = {"empty": ("", "is empty"), "file": ("f", "is a file"), "parent-file": ("f/out", "is a file"),
                    "proc": ("/proc/bofr-out", "cannot write"), "long": ("x" * 300, "at most 255"),
                    "cwd": (".", "working folder"), "subfolder": ("d", "holds folders")}[case]
    with pytest.raises(InputError, match=needle):
        check_output_dir(path)
    assert sorted(os.listdir(tmp_path)) == ["d", "f"]


# ------------------------------------------------------------------ sessions are input
def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _members(out: Path) -> dict:
    with np.load(out / "members.npz") as z:
        return {k: z[k] for k in z.files}


def _zip_with_bomb(arrays: dict, name: str, shape: tuple) -> bytes:
    """An npz whose member ``name`` declares ``shape`` float64 zeros, stored compressed in kilobytes:
    the deflate stream of one zero block (full flush) repeated, so nothing big is ever made here."""
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False, "shape": shape})
    size = len(hdr.getvalue()) + 8 * int(np.prod(shape))
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    head = c.compress(hdr.getvalue()) + c.flush(zlib.Z_FULL_FLUSH)
    block = 1 << 20
    body = c.compress(bytes(block)) + c.flush(zlib.Z_FULL_FLUSH)
    reps, rest = divmod(size - len(hdr.getvalue()), block)
    data = head + body * reps + c.compress(bytes(rest)) + c.flush()
    members = [(f"{k}.npy", None, v) for k, v in arrays.items() if k != name] + [(f"{name}.npy", data, size)]
    out, central = io.BytesIO(), io.BytesIO()
    for fname, raw, value in members:
        if raw is None:  # an ordinary member, deflated here
            b = io.BytesIO()
            np.lib.format.write_array(b, np.asarray(value), allow_pickle=False)
            plain = b.getvalue()
            crc, usize = zlib.crc32(plain), len(plain)
            co = zlib.compressobj(6, zlib.DEFLATED, -15)
            raw = co.compress(plain) + co.flush()
        else:
            crc, usize = 0, value  # never read: a correct reader refuses it from its header
        offset = out.tell()
        n = fname.encode()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(raw), usize, len(n), 0) + n)
        out.write(raw)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(raw), usize,
                                  len(n), 0, 0, 0, 0, 0, offset) + n)
    cd = central.getvalue()
    out.write(cd + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(cd), out.tell(), 0))
    return out.getvalue()


def _write_npz(path: Path, arrays: dict, raw: dict) -> None:
    """An npz of ``arrays`` with the members in ``raw`` (name -> .npy bytes) as given."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in arrays.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, v, allow_pickle=False)
            z.writestr(f"{k}.npy", raw.get(k, b.getvalue()))


def hostile(case: str, out: Path) -> None:
    """Turn the saved session in ``out`` into hostile variant ``case``."""
    rj, npz = out / "result.json", out / "members.npz"
    d = json.loads(rj.read_text())
    d.pop("files", None)  # the variants change members.npz: no fingerprints, so the reader's own checks act
    arr = _members(out)
    first_eval = min(k for k in arr if k.startswith("eval_"))
    if case == "header 2**40 floats":  # an evaluation's header declaring 2**40 floats over a few bytes
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                                   "shape": (2**40 // 3, 3)})
        _write_npz(npz, arr, {first_eval: buf.getvalue() + bytes(64)})
        arr = None
    elif case == "wrong shape":
        arr[first_eval] = arr[first_eval][:, :2]
    elif case == "face index out of range":
        arr["cad_faces"] = arr["cad_faces"].copy()
        arr["cad_faces"][5, 1] = len(arr["cad_vertices"])
    elif case == "NaN vertices":
        arr["scan_vertices"] = arr["scan_vertices"].copy()
        arr["scan_vertices"][7, 2] = np.nan
    elif case == "object member (pickle)":
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
        _write_npz(npz, arr, {"work_faces": buf.getvalue()})
        arr = None
    elif case == "1 GiB member matching result.json":  # consistent shapes: only the size cap refuses it
        n = (1 << 30) // 24
        d["inputs"]["cad"]["n_vertices"] = n
        npz.write_bytes(_zip_with_bomb(arr, "cad_vertices", (n, 3)))
        arr = None
    elif case == "compressed 1 GiB member":
        npz.write_bytes(_zip_with_bomb(arr, first_eval, ((1 << 30) // 24, 3)))
        arr = None
    elif case == "truncated members.npz":
        npz.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])
        arr = None
    elif case.startswith("selected "):
        d["selected"] = {"selected 'abc'": "abc", "selected [1]": [1], "selected NaN": "NaN",
                         "selected 1e400": "1e400"}[case]
    elif case == "negative tolerance":
        d["settings"]["tolerance"] = -1.0
    elif case == "deep nesting":
        d["timing"] = "DEEP"
    elif case == "list instead of an object":
        d = [d]
    elif case == "mixed folder":
        d["files"] = json.loads(rj.read_text())["files"]
        reg = out / "registered.ply"
        reg.write_bytes(reg.read_bytes()[:-8] + b"\0" * 8)  # another run's registered.ply, same size
    text = json.dumps(d)
    text = text.replace('"NaN"', "NaN").replace('"1e400"', "1e400").replace('"DEEP"', "[" * 100_000 + "]" * 100_000)
    rj.write_text(text)
    if arr is not None:
        npz.write_bytes(_npz_bytes(arr))


HOSTILE = {
    "header 2**40 floats": "members.npz: array eval_0000 declares 8796093022200 bytes",
    "wrong shape": "expected floats of shape",
    "face index out of range": "refers to vertices outside",
    "NaN vertices": "NaN or infinite coordinates",
    "object member (pickle)": "which no session holds",
    "compressed 1 GiB member": "members.npz: array eval_0000 is float64 of shape (44739242, 3); expected",
    "1 GiB member matching result.json": "members.npz: its arrays declare 1025 MB for a 1.6 MB file",
    "truncated members.npz": "members.npz: not a members.npz archive",
    "selected 'abc'": '"selected" must be the number',
    "selected [1]": '"selected" must be the number',
    "selected NaN": "NaN is not a JSON number",
    "selected 1e400": "out of range",
    "negative tolerance": "settings.tolerance must be a number in (0, 10000] mm, got -1.0",
    "deep nesting": "nested too deeply",
    "list instead of an object": "must be a JSON object",
    "mixed folder": "registered.ply does not belong to result.json",
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_sessions_are_refused_with_one_line(saved, tmp_path, case):
    _, src = saved
    out = tmp_path / "s"
    shutil.copytree(src, out)
    hostile(case, out)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(InputError) as err:
        load_inspection(out)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    msg = str(err.value)
    assert HOSTILE[case] in msg and "\n" not in msg and str(out) in msg
    assert grown_mb < 150, f"{grown_mb:.0f} MB to refuse it"
    if "1 GiB" in case:
        assert (out / "members.npz").stat().st_size < 3_000_000


def test_a_session_reopens_as_saved(saved):
    insp, out = saved
    back = load_inspection(out)
    assert back.selected == insp.selected and back.settings == insp.settings
    np.testing.assert_array_equal(back.registered.vertices, insp.registered.vertices)
