"""Session
=======

An :class:`~bofr_core.pipeline.Inspection` on disk and back: ``result.json``
(the JSON document, mm, with its format and version), ``registered.ply`` (the
shown member with per-vertex results) and ``members.npz`` (every member's
vertices), written by :func:`write_outputs` and reopened, without re-running
the search, by :func:`load_inspection`.

The files are one unit: the whole set (with the report, when one is asked
for) is written into a staging folder beside the target and swapped in by one
atomic rename (:func:`staged_folder`), so that an interrupted write -- even by
SIGKILL -- leaves either the complete old set or the complete new one, never a
mix, never a stale report beside new results, and no temporary file in it.
A session is input like any other: :func:`load_inspection` checks
``result.json`` against the settings schema (:mod:`bofr_core.schema`) and
every array header of ``members.npz`` (dtype, shape, consistency, size)
before it loads a byte of the arrays.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import platform
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional

import numpy as np

from . import __version__
from .errors import InputError
from .files import to_json
from .measure.annotations import annotations_dict
from .mesh import Mesh
from .pipeline import InputInfo, Inspection, InspectionSettings, member_result, sha256_of
from .progress import CancelToken, check
from .scan_part import npz_extras, registered_output, restore, result_extras
from .staging import OUTPUT_FILES, REPORT_NAMES, SET_NAMES, check_output_dir, staged_folder

if TYPE_CHECKING:
    from .search import SearchResult

RESULT_FORMAT = "bofr-inspect-result"

__all__ = ["RESULT_FORMAT", "OUTPUT_FILES", "REPORT_NAMES", "SET_NAMES", "check_output_dir", "staged_folder",
           "result_dict", "point_data", "write_outputs", "members_npz", "load_inspection", "with_recommended"]


def result_dict(insp: Inspection) -> dict[str, Any]:
    """The JSON document of an inspection (``result.json``)."""
    search = insp.search.to_dict()
    d: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "version": __version__,
        "units": "mm",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "software": {"bofr_inspect": __version__, "python": platform.python_version(), "numpy": np.__version__},
        "inputs": {"cad": asdict(insp.cad_info), "scan": asdict(insp.scan_info)},
        "settings": insp.settings.to_dict(),
        "warnings": insp.warnings,
        "alignment": insp.alignment.to_dict(),
        "registration_mesh": {
            "n_vertices": insp.work_scan.n_vertices,
            "n_faces": insp.work_scan.n_faces,
            "simplified": insp.work_scan is not insp.aligned_scan,
        },
        "method": insp.settings.method,
        "objectives": list(search.get("objectives", [])),
        "parameters": search.get("parameters", []),
        "evaluations": search["evaluations"],
        "pareto": search["pareto"],
        "selected": insp.search.selected,
        "recommended": search.get("recommended", insp.search.selected),
        "selection_reason": search.get("selection_reason", ""),
        "cancelled": bool(search.get("cancelled", False)),
        "registered": {**insp.criteria.scalars(), "p95_distance": float(np.percentile(insp.criteria.reg_to_cad, 95))},
        "search": {k: search.get(k) for k in ("nomad_pareto", "stop_reason", "nomad_parameters", "settings",
                                               "seconds", "time_guard")},
        "timing": {k: round(float(v), 4) for k, v in insp.timing.items()},
    }
    d.update(insp.defects.to_dict())
    d.update(result_extras(insp))  # excluded vertices and convergence (bofr_core.scan_part)
    d.update(annotations_dict(insp))  # colour_scale, probes, sections (bofr_core.measure.annotations)
    return d


def point_data(insp: Inspection) -> dict[str, np.ndarray]:
    """Per-vertex arrays written as properties of ``registered.ply``, each shape (n,)."""
    df = insp.defects
    return {
        "deviation": np.asarray(df.deviation, dtype=np.float64),
        "strain": np.asarray(insp.criteria.vertex_strain, dtype=np.float64),
        "distance": np.asarray(insp.criteria.reg_to_cad, dtype=np.float64),
        "outlier": np.asarray(df.outlier, dtype=np.float64),
        "region_id": np.asarray(df.region_id, dtype=np.float64),
    }


def write_outputs(insp: Inspection, outdir: Path | str, *, inputs: tuple[Path | str, ...] = (),
                  extra: Optional[Callable[[Path], Mapping[str, Path]]] = None,
                  cancel: Optional[CancelToken] = None) -> dict[str, Path]:
    """Write ``registered.ply``, ``members.npz`` and ``result.json`` as one unit.

    The set is written into a staging folder and swapped in for ``outdir``
    atomically (:func:`staged_folder`): a write interrupted at any moment
    leaves the previous set complete; outputs of the previous run not written
    again (an old report) are removed; other files in ``outdir`` are kept.
    ``result.json``, written last, records the size and SHA-256 of the two
    others (``files``), which :func:`load_inspection` checks.

    Parameters
    ----------
    insp : Inspection
    outdir : path
        Created if missing (:func:`check_output_dir` says what is refused).
    inputs : paths
        Input files that must never be overwritten (checked).
    extra : callable, optional
        Writes more files of the same unit into the folder it is given and
        returns their paths, e.g. ``lambda d: bofr_report.write_report(insp, d)``.
    cancel : CancelToken, optional
        Checked between files and before the swap: a cancelled write changes nothing.

    Returns
    -------
    dict
        Name -> final path of every file written.
    """
    from .files import atomic_write_bytes, atomic_write_text
    from .io import write_mesh

    out = Path(outdir)
    protected = tuple(inputs) + tuple(i.path for i in (insp.cad_info, insp.scan_info) if i.path)
    with staged_folder(out, inputs=protected, cancel=cancel) as d:
        paths = {k: d / name for k, name in OUTPUT_FILES.items()}
        registered, pdata = registered_output(insp, point_data(insp))  # every input vertex, with ``excluded``
        write_mesh(paths["registered"], registered, point_data=pdata,
                   comment=f"BOFR Inspect {__version__} registered scan, method {insp.settings.method}, "
                           f"evaluation {insp.selected}")
        check(cancel)
        npz = members_npz(insp)
        atomic_write_bytes(paths["members"], npz)
        check(cancel)
        if extra is not None:
            paths.update(extra(d))
            check(cancel)
        doc = result_dict(insp)
        doc["files"] = {p.name: _fingerprint(p.read_bytes() if p.name != "members.npz" else npz)
                        for p in (paths["registered"], paths["members"])}
        atomic_write_text(paths["result"], to_json(doc))
    return {k: out / Path(p).name if Path(p).parent == d else Path(p) for k, p in paths.items()}


def _fingerprint(data: bytes) -> dict[str, Any]:
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def members_npz(insp: Inspection) -> bytes:
    """Registered vertices of every successful evaluation (on the mesh the
    search registered), plus that mesh, so a session reopens without
    recomputing. Units mm."""
    buf = io.BytesIO()
    arrays = {f"eval_{i:04d}": v for i, v in insp.member_vertices.items()}
    np.savez_compressed(
        buf, units=np.array("mm"), version=np.array(__version__),
        cad_vertices=insp.cad.vertices, cad_faces=insp.cad.faces,
        scan_vertices=insp.scan.vertices, scan_faces=insp.scan.faces,
        aligned_vertices=insp.aligned_scan.vertices,
        work_vertices=insp.work_scan.vertices, work_faces=insp.work_scan.faces, **arrays, **npz_extras(insp),
    )
    return buf.getvalue()


def with_recommended(search: SearchResult, method: str) -> SearchResult:
    """``search`` with its ``recommended`` member: the search's own heuristic
    (:func:`~bofr_core.search.select_member`) for results saved without one."""
    if search.recommended is not None or not search.pareto:
        return search
    from .search import select_member

    rec, _ = select_member(search.evaluations, search.pareto, method, objectives=tuple(search.objectives))
    return dataclasses.replace(search, recommended=int(rec))


def load_inspection(outdir: Path | str) -> Inspection:
    """Reopen an inspection written by :func:`write_outputs`, without re-running
    the search.

    Every evaluation's registered vertices come from ``members.npz``; only the
    shown member's full-resolution carry, criteria and defects are recomputed
    (deterministic, well under a second at case-A size). Nothing is trusted:
    ``result.json`` is parsed strictly (:func:`bofr_core.schema.read_json`)
    and checked (:func:`bofr_core.schema.check_result`: the settings by the
    settings schema), the files it records must match, and every array of
    ``members.npz`` is checked from its header -- dtype, shape, consistency
    with the meshes and a size cap -- before it is read, then for NaN
    coordinates and face indices out of range.

    Raises
    ------
    InputError
        The folder is not a BOFR Inspect output folder, or its files are
        damaged, inconsistent or hostile; the message names the file.
    """
    from .align import AlignmentResult
    from .result_schema import check_result
    from .schema import read_json
    from .search import SearchResult

    out = Path(outdir)
    rpath, npath = out / "result.json", out / "members.npz"
    if not rpath.is_file() or not npath.is_file():
        raise InputError(f"{out} is not a saved inspection: it needs result.json and members.npz "
                         "(written by bofr inspect or the GUI's Save session)")
    d = read_json(rpath, str(rpath))
    check_result(d, str(rpath), RESULT_FORMAT)
    _check_fingerprints(d, out, rpath)
    arrays = read_members(npath, d)
    try:
        inputs = d["inputs"]
        cad_info, scan_info = InputInfo(**inputs["cad"]), InputInfo(**inputs["scan"])
        cad = Mesh(arrays["cad_vertices"], arrays["cad_faces"], Path(cad_info.name).stem)
        scan = Mesh(arrays["scan_vertices"], arrays["scan_faces"], Path(scan_info.name).stem)
        aligned = scan.copy(vertices=arrays["aligned_vertices"])
        simplified = bool(d.get("registration_mesh", {}).get("simplified", False))
        work = (Mesh(arrays["work_vertices"], arrays["work_faces"], f"{scan.name} (simplified)") if simplified
                else aligned)
        search = SearchResult.from_dict({**d.get("search", {}), **{k: d[k] for k in (
            "objectives", "parameters", "evaluations", "pareto", "selected", "recommended", "selection_reason",
            "cancelled") if k in d}})
        members = {int(k[5:]): v for k, v in arrays.items() if k.startswith("eval_")}
        settings = InspectionSettings.from_dict(d["settings"], f"{rpath}: settings")
        alignment = AlignmentResult.from_dict(d["alignment"])
        search = with_recommended(search, settings.method)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{out}: the saved inspection is incomplete or from another version ({exc})") from None
    selected = int(d["selected"])
    if selected not in members:
        raise InputError(f"{npath}: holds no registration of evaluation {selected}, which {rpath.name} shows; "
                         "the session is damaged: run the inspection again")
    member = member_result(selected, settings=settings, cad=cad, scan=scan, aligned_scan=aligned,
                           work_scan=work, member_vertices=members, nominal=cad_info.features)
    insp = Inspection(
        settings=settings, cad=cad, scan=scan, cad_info=cad_info, scan_info=scan_info, alignment=alignment,
        aligned_scan=aligned, work_scan=work, search=search, member=member,
        timing={k: float(v) for k, v in d.get("timing", {}).items()}, member_vertices=members,
    )
    return restore(insp, arrays, d.get("excluded"))  # the vertices left out, if any


def _check_fingerprints(d: dict[str, Any], out: Path, rpath: Path) -> None:
    """The files ``result.json`` records (size, SHA-256) are the ones beside it: not a mixed folder."""
    files = d.get("files")
    if files is None:
        return  # written before the fingerprints
    if not isinstance(files, dict):
        raise InputError(f"{rpath}: files must be a JSON object")
    for name, fp in files.items():
        if name not in OUTPUT_FILES.values() or not isinstance(fp, dict):
            raise InputError(f"{rpath}: files.{name} is not an output of BOFR Inspect")
        p = out / name
        try:
            size = p.stat().st_size
        except OSError:
            raise InputError(f"{p}: missing, but {rpath.name} records it; the session is incomplete") from None
        if size != fp.get("bytes") or sha256_of(p) != fp.get("sha256"):
            raise InputError(f"{p} does not belong to {rpath.name} (its size or checksum differs): the folder mixes "
                             "files of different runs; run the inspection again")


# ---------------------------------------------------------------------- members.npz, read as untrusted input
MAX_MEMBERS_BYTES = 16 << 30
"""Most bytes the arrays of one ``members.npz`` may hold once decompressed."""

_EXPANSION = 50  # ... and at most 64 MiB + this many times the file's size: a zip bomb is refused unread
_MAX_ROWS = 200_000_000


@dataclasses.dataclass(frozen=True)
class _Header:
    info: Any  # zipfile.ZipInfo
    dtype: np.dtype
    shape: tuple[int, ...]
    nbytes: int


def read_members(path: Path, doc: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of a session's ``members.npz``, every header checked before any array is read.

    Parameters
    ----------
    path : Path
        ``members.npz``.
    doc : dict
        Its ``result.json``, already checked (:func:`bofr_core.schema.check_result`):
        the vertex and face counts the arrays must have.

    Returns
    -------
    dict
        Name -> array of the arrays the session uses (others are not read).

    Raises
    ------
    InputError
        Not an npz archive; an array missing, of the wrong dtype or shape,
        inconsistent with the meshes, larger than the file could hold or than
        :data:`MAX_MEMBERS_BYTES`; truncated or corrupt data; NaN or infinite
        coordinates; face indices out of range.
    """
    import zipfile
    import zlib

    broken = (OSError, EOFError, ValueError, NotImplementedError, RuntimeError, zipfile.BadZipFile, zlib.error)
    try:
        size = path.stat().st_size
        zf = zipfile.ZipFile(path)
    except broken as exc:
        raise InputError(f"{path}: not a members.npz archive ({exc}); the session is damaged") from None
    with zf:
        heads = _headers(zf, path, broken)
        names = _expected(heads, doc, path)
        total = sum(heads[n].nbytes for n in names)
        cap = min(MAX_MEMBERS_BYTES, (64 << 20) + _EXPANSION * size)
        if total > cap:
            raise InputError(f"{path}: its arrays declare {total / 2**20:.0f} MB for a {size / 2**20:.1f} MB file "
                             f"(at most {cap / 2**20:.0f} MB are read); the session is damaged or not BOFR's")
        arrays = {}
        for n in names:
            try:
                with zf.open(heads[n].info) as f:
                    arrays[n] = np.lib.format.read_array(f, allow_pickle=False)
            except broken as exc:
                raise InputError(f"{path}: array {n} cannot be read ({exc}); the session is damaged") from None
    _check_values(arrays, path)
    return arrays


def _headers(zf: Any, path: Path, broken: tuple) -> dict[str, _Header]:
    """The .npy header of every member: dtype, shape, and that the member's size is exactly what they declare."""
    infos = zf.infolist()
    if len(infos) > 100_000:
        raise InputError(f"{path}: {len(infos)} members is not a BOFR session")
    out: dict[str, _Header] = {}
    for info in infos:
        if not info.filename.endswith(".npy"):
            continue
        name = info.filename[:-4]
        if name in out:
            raise InputError(f"{path}: array {name} is stored twice; the session is damaged")
        try:
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
                if version not in read:
                    raise ValueError(f"unsupported .npy version {version}")
                shape, _, dtype = read[version](f)
                offset = f.tell()
        except broken as exc:
            raise InputError(f"{path}: the header of array {name} cannot be read ({exc}); the session is damaged") \
                from None
        if dtype.hasobject or dtype.fields is not None or any(int(s) < 0 for s in shape):
            raise InputError(f"{path}: array {name} has dtype {dtype} and shape {shape}, which no session holds")
        nbytes = int(np.prod([int(s) for s in shape], dtype=object)) * dtype.itemsize
        if info.file_size != offset + nbytes:
            raise InputError(f"{path}: array {name} declares {nbytes} bytes of data but its member holds "
                             f"{info.file_size - offset}; the session is damaged")
        out[name] = _Header(info, dtype, tuple(int(s) for s in shape), nbytes)
    return out


def _expected(heads: dict[str, _Header], doc: dict[str, Any], path: Path) -> list[str]:
    """The arrays to read, each checked against the shape the session implies; returns their names."""
    names: list[str] = []

    def table(name: str, kinds: str, cols: Optional[int], rows: Optional[int] = None) -> int:
        h = heads.get(name)
        if h is None:
            raise InputError(f"{path}: has no array {name}; the session is damaged")
        want = f"({'n' if rows is None else rows}{'' if cols is None else f', {cols}'})"
        ndim = 1 if cols is None else 2
        if (h.dtype.kind not in kinds or h.dtype.itemsize > 8 or len(h.shape) != ndim
                or (cols is not None and h.shape[1] != cols) or (rows is not None and h.shape[0] != rows)
                or h.shape[0] > _MAX_ROWS):
            kind = {"f": "floats", "iu": "integers", "i": "integers"}[kinds]
            raise InputError(f"{path}: array {name} is {h.dtype} of shape {h.shape}; expected {kind} of shape {want} "
                             "for this session: the session is damaged")
        names.append(name)
        return h.shape[0]

    inputs = doc["inputs"]
    table("cad_vertices", "f", 3, inputs["cad"]["n_vertices"])
    table("cad_faces", "iu", 3, inputs["cad"]["n_faces"])
    n = table("scan_vertices", "f", 3)
    table("aligned_vertices", "f", 3, n)
    table("scan_faces", "iu", 3)
    rm = doc.get("registration_mesh") or {}
    simplified = bool(rm.get("simplified", False))
    m = table("work_vertices", "f", 3, rm.get("n_vertices") if simplified else n)
    table("work_faces", "iu", 3, rm.get("n_faces") if simplified else None)
    if "excluded_reason" in heads:
        big = table("input_scan_vertices", "f", 3, inputs["scan"]["n_vertices"])
        table("input_scan_faces", "iu", 3)
        table("excluded_reason", "i", None, big)
        if n > big:
            raise InputError(f"{path}: the part has more vertices ({n}) than the scan ({big}); the session is damaged")
    elif n > inputs["scan"]["n_vertices"]:
        raise InputError(f"{path}: scan_vertices has {n} rows, but the scan read had {inputs['scan']['n_vertices']} "
                         "vertices; the session is damaged")
    evs = doc["evaluations"]
    for name in sorted(heads):
        if not name.startswith("eval_"):
            continue
        i = int(name[5:]) if name[5:].isdigit() and len(name) < 16 else -1
        if not 0 <= i < len(evs) or evs[i].get("ok") is not True:
            raise InputError(f"{path}: array {name} is not a successful evaluation of {len(evs)}; the session is "
                             "damaged")
        table(name, "f", 3, m if simplified else n)
    for name in ("units", "version"):
        h = heads.get(name)
        if h is not None and (h.dtype.kind != "U" or h.shape != () or h.dtype.itemsize > 256):
            raise InputError(f"{path}: array {name} is not a short text; the session is damaged")
        if h is not None:
            names.append(name)
    return names


def _check_values(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Finite coordinates and face indices within their vertices."""
    if "units" in arrays and str(arrays["units"]) != "mm":
        raise InputError(f"{path}: units {str(arrays['units'])!r}: only sessions in millimetres can be reopened")
    for name, a in arrays.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            bad = int(np.flatnonzero(~np.isfinite(a).all(axis=-1) if a.ndim > 1 else ~np.isfinite(a))[0])
            raise InputError(f"{path}: array {name} has NaN or infinite coordinates (first at row {bad}); "
                             "the session is damaged")
    for faces, verts in (("cad_faces", "cad_vertices"), ("scan_faces", "scan_vertices"),
                         ("work_faces", "work_vertices"), ("input_scan_faces", "input_scan_vertices")):
        if faces in arrays:
            f, n = arrays[faces], len(arrays[verts])
            if f.size and (int(f.min()) < 0 or int(f.max()) >= n):
                raise InputError(f"{path}: array {faces} refers to vertices outside 0..{n - 1}; the session is "
                                 "damaged")
