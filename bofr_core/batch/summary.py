"""Batch results and summary.csv
==============================

:class:`PartResult` and :class:`BatchResult`, the summary columns and verdict
of one part's ``result.json`` (:func:`part_features`), ``summary.csv`` and
``batch.json`` (:func:`write_summary`, :func:`load_batch`).
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from .. import __version__
from ..errors import InputError
from .parts import PartSpec, PathLike

BATCH_FORMAT = "bofr-batch"


@dataclass
class PartResult:
    """What the batch knows of one part.

    Attributes
    ----------
    serial, scan, outdir : str
    status : str
        ``"done"`` (inspected now), ``"skipped"`` (complete from an earlier
        run) or ``"failed"``.
    verdict : str
        ``"PASS"``, ``"FAIL"`` or ``"ERROR"`` (no inspection result).
    error : str
        Why a part failed ("" otherwise).
    wall_s : float
        Seconds the inspection took (its ``timing.total_s``), or the failed task's.
    method : str
    selected : int or None
        The shown member of the search.
    features : dict
        Summary column -> value, mm (see :func:`part_features`).
    failures : list of str
        The features out of tolerance, e.g. ``"H2 position 0.612 mm > 0.500"``.
    """

    serial: str
    scan: str
    outdir: str
    status: str
    verdict: str
    error: str = ""
    wall_s: float = float("nan")
    method: str = ""
    selected: Optional[int] = None
    features: dict[str, float] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)


@dataclass
class BatchResult:
    """A finished batch.

    Attributes
    ----------
    cad, outdir : str
    parts : list of PartResult
        In the order the scans were given.
    tolerance, position_tolerance : float
        Profile tolerance range and hole position zone diameter, mm.
    settings : dict
        The inspection settings (JSON form).
    scheduler : str
        ``"LocalCluster(n workers)"`` or the scheduler's address.
    seconds : float
        Wall time of this run.
    files : dict
        Name -> path of the files written (``summary_csv``, ``batch_json``).
    """

    cad: str
    outdir: str
    parts: list[PartResult]
    tolerance: float
    position_tolerance: float
    settings: dict[str, Any]
    scheduler: str = ""
    seconds: float = 0.0
    files: dict[str, str] = field(default_factory=dict)

    @property
    def failed(self) -> list[PartResult]:
        """Parts that did not pass: out of tolerance or not inspected."""
        return [p for p in self.parts if p.verdict != "PASS"]

    @property
    def not_inspected(self) -> list[PartResult]:
        """Parts that could not be inspected (verdict ``ERROR``: a bad file, no convergence ...)."""
        return [p for p in self.parts if p.verdict == "ERROR"]

    def counts(self) -> dict[str, int]:
        """Parts by outcome: ``parts``, ``passed``, ``failed`` (inspected, out of tolerance),
        ``not_inspected`` (``ERROR``) and ``skipped`` (complete from an earlier run)."""
        n_pass = sum(p.verdict == "PASS" for p in self.parts)
        n_err = len(self.not_inspected)
        return {"parts": len(self.parts), "passed": n_pass, "failed": len(self.parts) - n_pass - n_err,
                "not_inspected": n_err, "skipped": sum(p.status == "skipped" for p in self.parts)}

    def tally(self) -> str:
        """One line: ``"3 parts: 1 passed, 1 failed, 1 could not be inspected"``."""
        c = self.counts()
        return (f"{c['parts']} parts: {c['passed']} passed, {c['failed']} failed, "
                f"{c['not_inspected']} could not be inspected")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``batch.json``)."""
        from ..files import jsonable

        return jsonable({"format": BATCH_FORMAT, "version": __version__, "units": "mm", **asdict(self)})

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BatchResult":
        """Inverse of :meth:`to_dict`."""
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        parts = []
        for p in known.pop("parts", []):
            p = dict(p)
            p["features"] = {k: (float("nan") if v is None else v) for k, v in p.get("features", {}).items()}
            p["wall_s"] = float("nan") if p.get("wall_s") is None else p["wall_s"]
            parts.append(PartResult(**{k: v for k, v in p.items() if k in PartResult.__dataclass_fields__}))
        return cls(parts=parts, **known)


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def part_features(d: dict[str, Any]) -> tuple[dict[str, float], list[str], str]:
    """Summary columns, failures and verdict of one ``result.json`` document.

    Columns (mm): ``<hole>_position_mm`` (position deviation), per contour
    zone ``<zone>_median_mm``, ``_min_mm``, ``_max_mm``, and ``surface_mean_mm``,
    ``surface_std_mm``, ``surface_rms_mm``, ``surface_min_mm``,
    ``surface_max_mm``, ``surface_absmax_mm``, ``regions`` (count). The
    verdict and failures are the report's: :func:`bofr_core.measure.verdict.result_verdict`.
    """
    from ..measure.verdict import result_verdict, surface_absmax

    s = d.get("surface", {})
    feats: dict[str, float] = {}
    for h in d.get("holes", []):
        feats[f"{h['name']}_position_mm"] = _num(h.get("deviation"))
    for z in d.get("contours", []):
        for k in ("median", "min", "max"):
            feats[f"{z['name']}_{k}_mm"] = _num(z.get(k))
    for k in ("mean", "std", "rms", "min", "max"):
        feats[f"surface_{k}_mm"] = _num(s.get(k))
    feats["surface_absmax_mm"] = surface_absmax(s)
    feats["regions"] = float(len(d.get("defect_regions", [])))
    v = result_verdict(d)
    return feats, v.failures, v.word


def part_result(spec: PartSpec, outdir: Path, status: str, d: dict[str, Any]) -> PartResult:
    feats, fails, verdict = part_features(d)
    return PartResult(spec.serial, spec.scan, str(outdir), status, verdict, "",
                      _num(d.get("timing", {}).get("total_s")), str(d.get("method", "")), d.get("selected"),
                      feats, fails)


def feature_columns(parts: Sequence[PartResult]) -> list[str]:
    """Feature columns: holes, zones, then surface, each in first-seen order."""
    cols: list[str] = []
    for p in parts:
        cols += [c for c in p.features if c not in cols]
    rank = {"position": 0, "median": 1, "min": 1, "max": 1}
    return sorted(cols, key=lambda c: (2 if c.startswith("surface_") or c == "regions"
                                       else rank.get(c.rsplit("_", 2)[-2], 2), cols.index(c)))


def summary_csv(batch: BatchResult) -> str:
    """``summary.csv``: header comments (units mm), then one row per part."""
    cols = feature_columns(batch.parts)
    buf = io.StringIO()
    buf.write(f"# BOFR Inspect {__version__} batch summary; CAD {Path(batch.cad).name}; {len(batch.parts)} parts\n")
    buf.write("# units: mm (every *_mm column); wall_s in seconds; verdict PASS, FAIL, or ERROR (not inspected); "
              f"profile tolerance {batch.tolerance:g} mm, hole position zone diameter {batch.position_tolerance:g} mm\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["serial", "verdict", "status", "method", "selected", "wall_s", *cols, "failures", "error", "scan"])
    for p in batch.parts:
        vals = [("" if not math.isfinite(p.features.get(c, float("nan"))) else repr(float(p.features[c])))
                for c in cols]
        w.writerow([p.serial, p.verdict, p.status, p.method, "" if p.selected is None else p.selected,
                    "" if not math.isfinite(p.wall_s) else f"{p.wall_s:.2f}", *vals, "; ".join(p.failures),
                    p.error, p.scan])
    return buf.getvalue()


def write_summary(batch: BatchResult) -> dict[str, str]:
    """Write ``summary.csv`` and ``batch.json`` into the batch folder (atomically)."""
    from ..files import atomic_write_text, to_json

    out = Path(batch.outdir)
    files = {"summary_csv": str(out / "summary.csv"), "batch_json": str(out / "batch.json")}
    batch.files.update(files)
    atomic_write_text(files["summary_csv"], summary_csv(batch))
    atomic_write_text(files["batch_json"], to_json(batch.to_dict()))
    return files


def load_batch(outdir: PathLike) -> BatchResult:
    """Reopen a batch folder written by :func:`run_batch` (its ``batch.json``)."""
    p = Path(outdir) / "batch.json"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: not a BOFR batch folder ({exc})") from None
    if d.get("format") != BATCH_FORMAT:
        raise InputError(f"{p}: not a BOFR batch (format {d.get('format')!r})")
    return BatchResult.from_dict(d)
