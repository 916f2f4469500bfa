"""Fuzz test of the mesh readers (issue 15).

A seeded corpus of corrupt inputs is made from small valid meshes of every
format (truncations, bit flips, hostile numbers such as NaN, 1e300, 2**63 or
10**30 in place of coordinates, indices and counts, huge declared counts,
wrong extensions, FIFOs, devices, folders, sockets and broken links). A child
interpreter reads every case (so that a crash, an abort or a hang is a failure
of this test, not the end of the test run) and reports, per case, what escaped
``read_mesh``, how long it took and how much it allocated. The test asserts
that only :class:`~bofr_core.errors.BofrError` subclasses escape, each a single
printable line naming the file, within a time and a memory budget.
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from bofr_core.errors import InputError
from bofr_core.io import read_mesh, write_mesh
from bofr_core.mesh import Mesh

SEED = 15
CASE_SECONDS = 3.0  # any one case
BUDGET_MB = 200.0  # tracemalloc peak of any one case, and peak RSS growth over the whole corpus
MIN_PER_FORMAT = 50
EXTS = (".stl", ".ply", ".off", ".obj", ".vtk", ".vtp")
#: What a corrupt file may hold in place of a number (a count, an index, a coordinate).
HOSTILE = (b"-1", b"-5", b"0", b"1", b"255", b"2147483647", b"2147483648", b"4294967296",
           b"9223372036854775807", b"9223372036854775808", b"-9223372036854775809", b"1" + b"0" * 30,
           b"nan", b"inf", b"-inf", b"1e300", b"-1e300", b"1e999", b"abc", b"", b"0x10", b"3.5", b"1e5")
HOSTILE_INTS = (-1, 0, 1, 2 ** 16 - 1, 2 ** 30, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1)
_NUMBER = re.compile(rb"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")

CHILD = r"""
import json, os, resource, signal, sys, time, tracemalloc, traceback
from bofr_core.errors import BofrError
from bofr_core.io import read_mesh

class Hang(BaseException):
    pass

def alarm(*_):
    raise Hang()

signal.signal(signal.SIGALRM, alarm)
cases = json.load(open(sys.argv[1]))
out = open(sys.argv[2], "w")
try:  # warm up (imports, caches) outside the measured cases
    read_mesh(cases[0]["path"])
except BofrError:
    pass
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tracemalloc.start()
for case in cases:
    out.write(json.dumps({"start": case["name"]}) + "\n")
    out.flush()
    rec = {"name": case["name"]}
    base = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    signal.alarm(int(float(sys.argv[3])) + 2)
    t0 = time.perf_counter()
    try:
        mesh, rep = read_mesh(case["path"])
        rec.update(result="ok", warnings=rep.warnings, n_faces=mesh.n_faces)
    except BofrError as e:
        rec.update(result="error", type=type(e).__name__, message=str(e))
    except BaseException as e:
        rec.update(result="raw", type=type(e).__name__, message=str(e)[:300],
                   where=traceback.format_exc().splitlines()[-3:])
    finally:
        signal.alarm(0)
    rec["seconds"] = time.perf_counter() - t0
    rec["peak_mb"] = (tracemalloc.get_traced_memory()[1] - base) / 2 ** 20
    out.write(json.dumps(rec) + "\n")
    out.flush()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out.write(json.dumps({"rss_growth_mb": (rss - rss0) / 1024}) + "\n")
"""


# ====================================================================== valid base files
def _grid(nx: int = 6, ny: int = 5) -> Mesh:
    x, y = np.meshgrid(np.arange(nx) * 10.0, np.arange(ny) * 10.0, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), 0.02 * x.ravel() * y.ravel()])
    i = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return Mesh(v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]), "g")


def _written(tmp: Path, name: str, mesh: Mesh, **kw) -> bytes:
    write_mesh(tmp / name, mesh, **kw)
    return (tmp / name).read_bytes()


def _vtk_files(mesh: Mesh, tmp: Path) -> dict[str, bytes]:
    """Legacy VTK (4.2 ASCII, 5.1 binary) and VTP variants written by VTK itself."""
    pv = pytest.importorskip("pyvista")
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = pv.PolyData(mesh.vertices, faces=np.c_[np.full(mesh.n_faces, 3), mesh.faces].ravel())
    poly.point_data["h"] = mesh.vertices[:, 2].copy()
    out = {}
    single = poly.copy()
    single.points = single.points.astype(np.float32)  # "float" data, parsed as float32
    for version, binary in ((42, False), (51, True), (51, False)):
        w = vtkPolyDataWriter()
        w.SetInputData(single if version == 51 and not binary else poly)
        w.SetFileName(str(tmp / "l.vtk"))
        w.SetFileVersion(version)
        (w.SetFileTypeToBinary if binary else w.SetFileTypeToASCII)()
        w.Write()
        out[f"vtk-{version}-{'bin' if binary else 'ascii'}"] = (tmp / "l.vtk").read_bytes()
    for mode, comp in (("ascii", "none"), ("binary", "zlib"), ("raw", "none"), ("raw", "zlib"), ("base64", "lzma")):
        w = vtkXMLPolyDataWriter()
        w.SetInputData(single if mode == "ascii" else poly)
        w.SetFileName(str(tmp / "x.vtp"))
        if mode == "ascii":
            w.SetDataModeToAscii()
        elif mode == "binary":
            w.SetDataModeToBinary()
        else:
            w.SetDataModeToAppended()
            w.SetEncodeAppendedData(mode == "base64")
        {"none": w.SetCompressorTypeToNone, "zlib": w.SetCompressorTypeToZLib,
         "lzma": w.SetCompressorTypeToLZMA}[comp]()
        w.SetBlockSize(256)  # several compressed blocks per array
        w.Write()
        out[f"vtp-{mode}-{comp}"] = (tmp / "x.vtp").read_bytes()
    return out


def base_files(tmp: Path) -> dict[str, dict[str, bytes]]:
    """Small valid files of every format, by extension then variant name."""
    m = _grid()
    v, f = m.vertices, m.faces
    quad = "4 0 5 6 1"  # one extra polygon over two of the triangles' vertices
    ascii_stl = "solid g\n" + "".join(
        "facet normal 0 0 1\n outer loop\n" + "".join(f"  vertex {x!r} {y!r} {z!r}\n" for x, y, z in v[t].tolist())
        + " endloop\nendfacet\n" for t in f) + "endsolid g\n"
    ply_head = ["ply", "format ascii 1.0", "comment fuzz", f"element vertex {len(v)}", "property double x",
                "property double y", "property double z", "property float q", f"element face {len(f) + 1}",
                "property list uchar int vertex_indices", "end_header"]
    ply_ascii = "\n".join(ply_head + [f"{x!r} {y!r} {z!r} {i}" for i, (x, y, z) in enumerate(v.tolist())]
                          + [f"3 {a} {b} {c}" for a, b, c in f.tolist()] + [quad]) + "\n"
    be = ["ply", "format binary_big_endian 1.0", f"element vertex {len(v)}", "property float x",
          "property float y", "property float z", f"element face {len(f) + 1}",
          "property list uchar uint vertex_indices", "end_header"]
    ply_be = ("\n".join(be) + "\n").encode() + b"".join(struct.pack(">3f", *row) for row in v)
    ply_be += b"".join(struct.pack(">B3I", 3, *t) for t in f.tolist()) + struct.pack(">B4I", 4, 0, 5, 6, 1)
    off_text = "\n".join(["OFF", "# fuzz base", f"{len(v)} {len(f) + 1} 0"]
                         + [f"{x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
                         + [f"3 {a} {b} {c}" for a, b, c in f.tolist()] + [quad]) + "\n"
    obj = "\n".join(["# fuzz", "o g"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()] + ["vn 0 0 1"]
                    + [f"f {a + 1}//1 {b + 1} {c + 1}" for a, b, c in f.tolist()] + ["f -30 -25 -24 -29", "l 1 2"])
    vtk = _vtk_files(m, tmp)
    return {
        ".stl": {"stl-binary": _written(tmp, "b.stl", m), "stl-ascii": ascii_stl.encode()},
        ".ply": {"ply-binary-le": _written(tmp, "b.ply", m, point_data={"d": v[:, 0].copy()}),
                 "ply-ascii": ply_ascii.encode(), "ply-binary-be": ply_be},
        ".off": {"off-exact": _written(tmp, "b.off", m), "off-polygons": off_text.encode()},
        ".obj": {"obj": obj.encode()},
        ".vtk": {k: b for k, b in vtk.items() if k.startswith("vtk")},
        ".vtp": {k: b for k, b in vtk.items() if k.startswith("vtp")},
    }


# ====================================================================== mutations
def _ply_body(data: bytes) -> int:
    """Where the data of a PLY file begin."""
    return data.find(b"end_header\n") + len(b"end_header\n")


def _text_part(data: bytes) -> tuple[int, int]:
    """The span where numbers are text: the whole file, or the header of a binary file."""
    if data.startswith(b"ply") and b"format ascii" not in data[:80]:
        return 0, _ply_body(data)
    if b'encoding="raw"' in data:
        return 0, data.find(b"<AppendedData")
    if len(data) >= 84 and len(data) == 84 + 50 * struct.unpack_from("<I", data, 80)[0]:
        return 0, 0  # binary STL: no text at all
    return 0, len(data)  # (in binary legacy VTK, digits in the data are fair game too)


def mutations(data: bytes, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """Corrupt variants of one valid file (about 45), reproducible from ``rng``."""
    out: list[tuple[str, bytes]] = []
    n = len(data)
    cuts = sorted({0, 1, 5, 84, n - 1, n - 2, *rng.integers(2, n - 2, 8).tolist()})
    out += [(f"cut{c}", data[:c]) for c in cuts if c < n]
    for k in range(12):
        b = bytearray(data)
        zone = min(n, 400) if k % 2 else n  # half of the flips in the header
        for _ in range(int(rng.integers(1, 9))):
            j = int(rng.integers(0, zone))
            b[j] ^= 1 << int(rng.integers(0, 8))
        out.append((f"flip{k}", bytes(b)))
    for k in range(6):
        b = bytearray(data)
        j = int(rng.integers(0, n))
        b[j:j + 16] = rng.integers(0, 256, 16, dtype=np.uint8).tobytes()
        out.append((f"garbage{k}", bytes(b)))
    lo, hi = _text_part(data)
    nums = [m for m in _NUMBER.finditer(data, lo, hi)]
    if nums:
        picks = [*range(min(6, len(nums))), *rng.integers(0, len(nums), 12).tolist()]
        for k, i in enumerate(picks):  # the first numbers are the counts of most headers
            m = nums[i]
            bad = HOSTILE[int(rng.integers(0, len(HOSTILE)))]
            out.append((f"num{k}-{bad.decode()[:8]}", data[:m.start()] + bad + data[m.end():]))
    for k, m in enumerate(re.finditer(rb'(NumberOf\w+|offset|NumberOfComponents)="\s*(\d+)', data)):
        if k < 8:
            bad = str(2 ** 31 if k % 2 else -1).encode()
            out.append((f"attr{k}", data[:m.start(2)] + bad + data[m.end(2):]))
    if len(data) >= 84 and len(data) == 84 + 50 * struct.unpack_from("<I", data, 80)[0]:
        for k, value in enumerate(HOSTILE_INTS):  # the binary STL triangle count
            out.append((f"count{k}", data[:80] + struct.pack("<I", value % 2 ** 32) + data[84:]))
        for k, value in enumerate((np.nan, np.inf, 1e38)):
            out.append((f"coord{k}", data[:96 + 50 * k] + struct.pack("<f", value) + data[100 + 50 * k:]))
        out.append(("coord-snan", data[:96] + struct.pack("<I", 0x7F800001) + data[100:]))  # signalling NaN
    at = data.find(b"OFFSETS vtktypeint64\n")
    if at >= 0 and b"BINARY" in data[:100]:  # offsets whose differences overflow int64
        at += len(b"OFFSETS vtktypeint64\n") + 8
        for k, (u, w) in enumerate(((2 ** 63 - 1, -2 ** 63), (2 ** 62, 2 ** 62 + 1), (-1, 3))):
            out.append((f"offsets{k}", data[:at] + struct.pack(">qq", u, w) + data[at + 16:]))
    if data.startswith(b"ply") and b"binary" in data[:60]:
        body = _ply_body(data)
        for k, value in enumerate(HOSTILE_INTS):  # face indices and list lengths in binary PLY
            j = n - 4 * (k + 1) - 17 * k
            out.append((f"index{k}", data[:j] + struct.pack("<I", value % 2 ** 32) + data[j + 4:]))
        out.append(("list-uint-2^30", data[:body].replace(b"list uchar int", b"list uint int")
                    + data[body:]))
        if b"property float x" in data[:body]:  # a signalling NaN vertex coordinate
            out.append(("x-snan", data[:body] + struct.pack(">I", 0x7F800001) + data[body + 4:]))
    return out


def special_files(d: Path) -> list[tuple[str, str, Path]]:
    """(format, name, path) of things that are not regular files, named as meshes."""
    out = []
    for ext in EXTS:
        fmt = ext[1:]
        fifo = d / f"fifo{ext}"
        os.mkfifo(fifo)
        out.append((fmt, "fifo", fifo))
        for target in ("/dev/zero", "/dev/null", "/dev/urandom"):
            if os.path.exists(target):
                link = d / f"{Path(target).name}{ext}"
                link.symlink_to(target)
                out.append((fmt, f"link-{Path(target).name}", link))
        (d / f"folder{ext}").mkdir()
        out.append((fmt, "folder", d / f"folder{ext}"))
        (d / f"broken{ext}").symlink_to(d / "nowhere")
        out.append((fmt, "broken-link", d / f"broken{ext}"))
        (d / f"loop{ext}").symlink_to(d / f"loop{ext}")
        out.append((fmt, "link-loop", d / f"loop{ext}"))
        (d / f"empty{ext}").write_bytes(b"")
        out.append((fmt, "empty", d / f"empty{ext}"))
        (d / f"blank{ext}").write_bytes(b" \n\t\n")
        out.append((fmt, "blank", d / f"blank{ext}"))
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(d / "sock.ply"))
        out.append(("ply", "socket", d / "sock.ply"))
    except OSError:  # a temporary folder too deep for a socket's name
        pass
    finally:
        sock.close()
    return out


def build_corpus(root: Path) -> list[dict]:
    """Write every case under ``root``; the manifest the child reads."""
    rng = np.random.default_rng(SEED)
    tmp = root / "base"
    tmp.mkdir()
    bases = base_files(tmp)
    cases: list[dict] = []

    def add(fmt: str, kind: str, name: str, path: Path, data: bytes = None) -> None:
        if data is not None:
            path.write_bytes(data)
        cases.append({"name": f"{fmt}/{name}", "format": fmt, "kind": kind, "path": str(path)})

    for ext, variants in bases.items():
        d = root / ext[1:]
        d.mkdir()
        for variant, data in variants.items():
            add(ext[1:], "base", variant, d / f"{variant}{ext}", data)
            for label, bad in mutations(data, rng):
                add(ext[1:], "mutant", f"{variant}-{label}", d / f"{variant}-{label}{ext}", bad)
            for other in EXTS:  # the same valid content behind every other extension
                if other != ext:
                    add(other[1:], "renamed", f"{variant}-as{other}", d / f"{variant}-as{other[1:]}{other}", data)
    special = root / "special"
    special.mkdir()
    for fmt, name, path in special_files(special):
        add(fmt, "special", name, path)
    return cases


# ====================================================================== the test
def test_readers_survive_corrupt_corpus(tmp_path):
    t0 = time.perf_counter()
    cases = build_corpus(tmp_path)
    manifest, results = tmp_path / "cases.json", tmp_path / "results.jsonl"
    manifest.write_text(json.dumps(cases))
    try:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(manifest), str(results), str(CASE_SECONDS)],
                              capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        proc = None
    records = [json.loads(s) for s in results.read_text().splitlines()] if results.exists() else []
    started = [r["start"] for r in records if "start" in r]
    assert proc is not None, f"the readers hung; last case started: {started[-1:]}"
    assert proc.returncode == 0, (f"the reading process died ({proc.returncode}) in {started[-1:]}: "
                                  f"{proc.stderr[-2000:]}")
    assert proc.stderr == "", proc.stderr[-2000:]  # nothing printed (VTK messages, numpy warnings)
    done = {r["name"]: r for r in records if "result" in r}
    assert len(done) == len(cases)

    raw = [(n, r["type"], r["message"], r["where"]) for n, r in done.items() if r["result"] == "raw"]
    assert not raw, f"{len(raw)} raw exceptions escaped read_mesh, e.g. {raw[:3]}"
    slow = sorted((r["seconds"], n) for n, r in done.items() if r["seconds"] > CASE_SECONDS)
    assert not slow, f"cases over {CASE_SECONDS} s: {slow[:5]}"
    heavy = sorted((r["peak_mb"], n) for n, r in done.items() if r["peak_mb"] > BUDGET_MB)
    assert not heavy, f"cases over {BUDGET_MB} MB: {heavy[:5]}"
    assert records[-1]["rss_growth_mb"] < BUDGET_MB, records[-1]

    by_case = {c["name"]: c for c in cases}
    for n, r in done.items():
        if r["result"] == "error":  # one printable line that names the file
            msg = r["message"]
            assert Path(by_case[n]["path"]).name in msg and msg.isprintable() and len(msg) < 600, (n, msg)
    for fmt in (e[1:] for e in EXTS):
        mine = [n for n, c in by_case.items() if c["format"] == fmt]
        assert len(mine) >= MIN_PER_FORMAT, (fmt, len(mine))
        results_of = {done[n]["result"] for n in mine if by_case[n]["kind"] == "mutant"}
        assert results_of == {"ok", "error"}, (fmt, results_of)  # the corpus is neither trivial nor hopeless
    for n, c in by_case.items():
        r = done[n]
        if c["kind"] == "base":
            assert r["result"] == "ok" and r["n_faces"] >= 40, (n, r)
        elif c["kind"] == "renamed":  # read as what it is, and said so
            assert r["result"] == "ok" and "file named ." in r["warnings"][0], (n, r)
        elif c["kind"] == "special":
            assert r["result"] == "error" and r["seconds"] < 1.0, (n, r)
    print(f"\n{len(cases)} cases in {time.perf_counter() - t0:.1f} s "
          f"(largest peak {max(r['peak_mb'] for r in done.values()):.1f} MB, "
          f"slowest {max(r['seconds'] for r in done.values()):.2f} s)")


# ====================================================================== issue 15, row by row
def refused(path, *patterns) -> str:
    """read_mesh refuses ``path`` with one printable line naming it and containing ``patterns``."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning lines on the way
        with pytest.raises(InputError) as exc:
            read_mesh(path)
    msg = str(exc.value)
    assert Path(path).name in msg and msg.isprintable(), msg
    for pat in patterns:
        assert pat in msg, msg
    return msg


def _ply(head: list[str], body: bytes = b"", fmt: str = "binary_little_endian") -> bytes:
    return ("\n".join(["ply", f"format {fmt} 1.0", *head, "end_header"]) + "\n").encode() + body


XYZ = ["property float x", "property float y", "property float z"]
TRI = struct.pack("<9f", 0, 0, 0, 10, 0, 0, 0, 10, 0)


@pytest.mark.parametrize("index", ["9223372036854775808", "1" + "0" * 30, "-9223372036854775809"])
def test_huge_face_index_is_input_error(tmp_path, index):
    v = "0 0 0\n10 0 0\n0 10 0\n"
    files = {"h.off": f"OFF\n3 1 0\n{v}3 0 1 {index}\n",
             "h.obj": "v 0 0 0\nv 10 0 0\nv 0 10 0\n" + f"f 1 2 {index}\n",
             "h.ply": _ply(["element vertex 3", *XYZ, "element face 1", "property list uchar int vertex_indices"],
                           f"{v}3 0 1 {index}\n".encode(), "ascii")}
    for name, content in files.items():
        p = tmp_path / name
        (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
        refused(p, "face 0", "vertex", "export it")


def _blocked(*_):
    raise TimeoutError("read_mesh blocked on a special file")


def test_special_files_are_refused_before_opening(tmp_path):
    before = signal.signal(signal.SIGALRM, _blocked)
    signal.alarm(10)  # a regression would block on the FIFO: fail instead of hanging the suite
    try:
        for ext in EXTS:
            os.mkfifo(tmp_path / f"x{ext}")
            refused(tmp_path / f"x{ext}", "named pipe (FIFO)", "not a regular file")
            (tmp_path / f"zero{ext}").symlink_to("/dev/zero")
            refused(tmp_path / f"zero{ext}", "character device", "a link to /dev/zero")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, before)


def test_negative_and_absurd_ply_counts(tmp_path):
    faces = "element face 1\nproperty list uchar int vertex_indices".split("\n")
    body = TRI + struct.pack("<B3i", 3, 0, 1, 2)
    for count, where in (("-5", "vertex"), ("-1", "face")):
        head = [f"element vertex {count if where == 'vertex' else 3}", *XYZ,
                faces[0].replace("1", count) if where == "face" else faces[0], faces[1]]
        refused(_file(tmp_path, f"n{where}.ply", _ply(head, body)), "negative number", f"'{where}'")
    # a list length type 'uint' makes the first length 2**30-ish: refused, not a ValueError
    head = ["element vertex 3", *XYZ, "element face 1", "property list uint int vertex_indices"]
    refused(_file(tmp_path, "uint.ply", _ply(head, TRI + struct.pack("<I3i", 2 ** 30, 0, 1, 2))),
            "truncated", "'face'")
    head = ["element vertex 2147483648", *XYZ, *faces]
    refused(_file(tmp_path, "big.ply", _ply(head, body)), "2147483648 'vertex'", "copy or export")


def _file(d: Path, name: str, content) -> Path:
    p = d / name
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    return p


def test_vtk_cell_counts_are_checked(tmp_path):
    head = "# vtk DataFile Version 5.1\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 10 0 0 0 10 0\n"
    beyond = head + "POLYGONS 2 3\nOFFSETS vtktypeint64\n0 5\nCONNECTIVITY vtktypeint64\n0 1 2\n"
    refused(_file(tmp_path, "beyond.vtk", beyond), "offsets (0..5) do not match their 3 connectivity")
    legacy = head.replace("5.1", "4.2")
    refused(_file(tmp_path, "count.vtk", legacy + "POLYGONS 2147483648 4\n3 0 1 2\n"),
            "declares 2147483648 cells in 4 values")
    refused(_file(tmp_path, "points.vtk", head.replace("POINTS 3", "POINTS 2147483648")), "2147483648 POINTS")
    refused(_file(tmp_path, "p63.vtk", legacy.replace("POINTS 3", "POINTS 9223372036854775808")),
            "of the 27670116110564327424 coordinates")


@pytest.mark.parametrize("attr", ["NumberOfPoints", "NumberOfPolys"])
@pytest.mark.parametrize("binary", [False, True])
def test_vtp_huge_counts_do_not_kill_the_process(tmp_path, attr, binary):
    pv = pytest.importorskip("pyvista")
    p = tmp_path / "s.vtp"
    pv.PolyData(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float), faces=[3, 0, 1, 2]).save(p, binary=binary)
    data = re.sub(rf'{attr}="\s*\d+'.encode(), f'{attr}="2147483648'.encode(), p.read_bytes())
    refused(_file(tmp_path, "huge.vtp", data), f"{attr}=2147483648", "copy or export it again")


def test_content_of_another_format_is_read_as_what_it_is(tmp_path):
    m = _grid()
    write_mesh(tmp_path / "real.ply", m)
    mesh, rep = read_mesh(_file(tmp_path, "scan.stl", (tmp_path / "real.ply").read_bytes()))
    assert rep.format == "ply-binary-le" and np.array_equal(mesh.faces, m.faces)
    assert rep.warnings[0] == "this is a PLY file named .stl: it was read as PLY; rename it to .ply"
    write_mesh(tmp_path / "real.off", m)
    _, rep = read_mesh(_file(tmp_path, "scan.obj", (tmp_path / "real.off").read_bytes()))
    assert rep.format == "off" and "OFF file named .obj" in rep.warnings[0]
    refused(_file(tmp_path, "bad.stl", (tmp_path / "real.ply").read_bytes()[:-5]),
            "(a PLY file named .stl)", "truncated")
    refused(_file(tmp_path, "part.stl", b"ISO-10303-21;\nHEADER;\n"), "STEP CAD file", "export the surface")


def test_plain_messages(tmp_path):
    refused(_file(tmp_path, "cloud.ply", _ply(["element vertex 3", *XYZ], TRI)),
            "no faces: this is a point cloud of 3 points", "mesh it first")
    far = "OFF\n3 1 0\n0 0 0\n1e300 0 0\n0 10 0\n3 0 1 2\n"
    msg = refused(_file(tmp_path, "far.off", far), "vertex 1", "1e+300 mm")
    assert "\n" not in msg


def test_no_amplification_by_many_small_or_shared_arrays(tmp_path):
    """Work and memory stay proportional to the file: 20,000 one-value FIELD arrays in a legacy
    file, and 20,000 VTP point arrays all pointing at the same appended data."""
    head = "# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 10 0 0 0 10 0\n"
    fields = "".join(f"a{i} 1 1 float\n{i}\n" for i in range(20_000))
    legacy = head + "POLYGONS 1 4\n3 0 1 2\nPOINT_DATA 3\nFIELD f 20000\n" + fields + " " * 200_000
    t0 = time.perf_counter()
    mesh, _ = read_mesh(_file(tmp_path, "fields.vtk", legacy))
    assert mesh.n_faces == 1 and time.perf_counter() - t0 < 2.0
    pv = pytest.importorskip("pyvista")
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = pv.PolyData(np.random.default_rng(0).random((20_000, 3)) * 100, faces=[3, 0, 1, 2])
    poly.point_data["h"] = np.zeros(20_000)
    w = vtkXMLPolyDataWriter()
    w.SetInputData(poly)
    w.SetFileName(str(tmp_path / "one.vtp"))
    w.SetDataModeToAppended()
    w.SetCompressorTypeToNone()
    w.Write()
    data = (tmp_path / "one.vtp").read_bytes()
    m = re.search(rb'<DataArray type="Float64" Name="h"[^>]*/?>(\s*</DataArray>)?', data)
    shared = data[:m.start()] + m.group() * 20_000 + data[m.end():]  # 20,000 arrays, one offset
    t0 = time.perf_counter()
    refused(_file(tmp_path, "shared.vtp", shared), "overlapping another array's")
    assert time.perf_counter() - t0 < 2.0
