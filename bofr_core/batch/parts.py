"""The parts of a batch
=====================

:func:`read_scans` turns scan files, folders and CSV lists into
:class:`PartSpec` (serial number, scan); :func:`inspect_part` is one part's
Dask task; :func:`load_result` and :func:`is_complete` tell a part already
inspected from the same files with the same settings.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, Union

from ..errors import BofrError, InputError

PathLike = Union[str, os.PathLike]

SCAN_SUFFIXES = (".stl", ".off", ".ply", ".obj", ".vtk", ".vtp")


@dataclass(frozen=True)
class PartSpec:
    """One scan of the batch: its serial number and file."""

    serial: str
    scan: str


def serial_dir(serial: str) -> str:
    """A folder name for a serial number (letters, digits, ``._-``; others become ``_``)."""
    s = re.sub(r"[^A-Za-z0-9._-]", "_", serial.strip()).strip(".")
    if not s:
        raise InputError(f"serial number {serial!r} gives no usable folder name: use letters and digits")
    return s


def read_scans(scans: Sequence[PathLike]) -> list[PartSpec]:
    """The parts of a batch from scan files, folders and CSV lists.

    Parameters
    ----------
    scans : sequence of path
        Each a scan mesh (serial = its file stem), a folder (every scan mesh
        in it, by name; serial = file stem) or a ``.csv`` with columns
        ``serial`` and ``scan`` (paths relative to the CSV's folder).

    Returns
    -------
    list of PartSpec
        In the order given; InputError for a missing file, an empty folder, a
        malformed CSV or a serial number given twice.
    """
    parts: list[PartSpec] = []
    for item in scans:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES)
            if not found:
                raise InputError(f"{p}: the folder holds no scan ({', '.join(SCAN_SUFFIXES)})")
            parts += [PartSpec(q.stem, str(q.resolve())) for q in found]
        elif p.suffix.lower() == ".csv":
            parts += _read_csv(p)
        elif p.is_file():
            parts.append(PartSpec(p.stem, str(p.resolve())))
        else:
            raise InputError(f"{p}: no such scan file or folder")
    if not parts:
        raise InputError("the batch has no scan: give scan files, folders or a CSV of serial,scan")
    seen: dict[str, str] = {}
    for part in parts:
        key = serial_dir(part.serial).lower()
        if key in seen:
            raise InputError(f"serial number {part.serial!r} is given twice ({seen[key]} and {part.scan}); "
                             "each part needs its own serial (a CSV with a serial column names them)")
        seen[key] = part.scan
    return parts


def _read_csv(p: Path) -> list[PartSpec]:
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"{p}: cannot read the scan list ({exc.strerror})") from None
    rows = list(csv.DictReader(ln for ln in io.StringIO(text) if ln.strip() and not ln.lstrip().startswith("#")))
    cols = {c.strip().lower(): c for c in (rows[0].keys() if rows else [])}
    if "scan" not in cols or "serial" not in cols:
        raise InputError(f"{p}: a scan list needs a header with the columns serial and scan, e.g. "
                         "'serial,scan' then 'SN001,scans/sn001.ply'")
    out = []
    for i, r in enumerate(rows, start=2):
        serial, scan = (r[cols["serial"]] or "").strip(), (r[cols["scan"]] or "").strip()
        if not serial or not scan:
            raise InputError(f"{p}, row {i}: the serial and the scan must both be given")
        q = Path(scan) if Path(scan).is_absolute() else p.parent / scan
        if not q.is_file():
            raise InputError(f"{p}, row {i}: scan {scan} not found (relative paths are from the CSV's folder)")
        out.append(PartSpec(serial, str(q.resolve())))
    return out


def inspect_part(cad: str, scan: str, outdir: str, settings: dict[str, Any], report: bool = False
                 ) -> dict[str, Any]:
    """Inspect one part and write its outputs (runs on a Dask worker).

    One thread of everything (the worker has one core's worth of work): the
    search with ``workers = 1``, BLAS and OpenMP limited to one thread. A
    :class:`~bofr_core.errors.BofrError` (bad file, no convergence) is the
    part's failure, written to ``error.json``; anything else is raised so the
    scheduler retries the task.

    Returns
    -------
    dict
        ``status`` (``"done"``/``"failed"``), ``error``, ``wall_s``, ``host``, ``pid``.
    """
    from threadpoolctl import threadpool_limits

    from ..files import atomic_write_text, to_json
    from ..pipeline import InspectionSettings, run_inspection
    from ..session import write_outputs

    t0 = time.perf_counter()
    out = Path(outdir)
    where = {"host": socket.gethostname(), "pid": os.getpid()}
    with threadpool_limits(1):
        try:
            s = InspectionSettings.from_dict(settings)
            s.workers = 1
            insp = run_inspection(cad, scan, s)
            write_outputs(insp, out, inputs=(cad, scan))
            if report:
                import importlib

                importlib.import_module("bofr_report").write_report(insp, out)
        except BofrError as exc:
            out.mkdir(parents=True, exist_ok=True)
            msg = f"{type(exc).__name__}: {exc}"
            atomic_write_text(out / "error.json", to_json({"scan": scan, "cad": cad, "error": msg, **where}))
            return {"status": "failed", "error": msg, "wall_s": time.perf_counter() - t0, **where}
    with contextlib.suppress(FileNotFoundError):
        (out / "error.json").unlink()
    return {"status": "done", "error": "", "wall_s": time.perf_counter() - t0, **where}


def sha256(path: PathLike) -> str:
    from ..pipeline import sha256_of

    return sha256_of(Path(path))


def _same_settings(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Settings equal for the result (the evaluation processes do not change it)."""
    return {k: v for k, v in a.items() if k != "workers"} == {k: v for k, v in b.items() if k != "workers"}


def load_result(outdir: PathLike) -> Optional[dict[str, Any]]:
    """A part folder's ``result.json`` if it is a complete inspection, else None."""
    from ..session import RESULT_FORMAT

    out = Path(outdir)
    try:
        d = json.loads((out / "result.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = (isinstance(d, dict) and d.get("format") == RESULT_FORMAT and d.get("selected") is not None
          and (out / "members.npz").is_file() and (out / "registered.ply").is_file())
    return d if ok else None


def is_complete(outdir: Path, cad_sha: str, scan: str, settings: dict[str, Any]) -> bool:
    """The part was inspected before, from the same files with the same settings."""
    d = load_result(outdir)
    if d is None:
        return False
    try:
        same = (d["inputs"]["cad"]["sha256"] == cad_sha and d["inputs"]["scan"]["sha256"] == sha256(scan))
    except (KeyError, TypeError):
        return False
    return same and _same_settings(d.get("settings", {}), settings)
