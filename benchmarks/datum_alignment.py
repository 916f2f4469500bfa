"""Datum alignment against best fit: accuracy on the virtual cases
===============================================================

For the virtual cases of :mod:`bofr_core.synthetic` (truth known), this runs
the default inspection (``bofr inspect`` with the default method and budget,
the case's named contour zones) twice: with the default best-fit
pre-alignment and with a datum alignment on two holes (``--align
holes:H1,H2``: H1 fixes the position and, with its surface normal, the tilt;
H2 the rotation about the normal; and ``holes:H1,H2,tilt=best-fit``, which
keeps the best fit's tilt and height). Each is scored exactly as
``benchmarks/accuracy.py`` scores an inspection (its ``score`` and
``targets_met``, imported): the worst hole/contour error, the worst
zero-amplitude error, the dent error, SAE and the fit, in um.

A second pair of rows per case ("rigid") scores the pre-aligned scan itself,
before any flexible registration: what a conventional CAI tool reports on
the free-state part in that alignment.

The errors are against the design truth (the manufactured part in the CAD
frame). A datum alignment measures the part in the datums' frame instead: the
datum holes' own defects are absorbed (H1 reads zero, H2 only its distance
error) and move every other feature with them. Case A1's H1 is exact and its
H2 shifted 0.3 mm; in cases B and C, H1 is shifted 0.3 mm and H2 is exact.

Usage::

    python benchmarks/datum_alignment.py                 # A1, B, C (about 3 minutes on 2 cores)
    python benchmarks/datum_alignment.py --cases A1 --align rps:datums.json

Writes ``benchmarks/results/datum_alignment.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import case_files, defect_lines, score_line  # noqa: E402
from accuracy import TOL, score, targets_met  # noqa: E402

from bofr_core.files import jsonable  # noqa: E402
from bofr_core.measure import identify_defects  # noqa: E402
from bofr_core.pipeline import InspectionSettings, run_inspection  # noqa: E402
from bofr_core.proximity import SurfaceQuery  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def rigid_scores(case, insp, zones: list[dict]) -> dict:
    """Scores of the inspection's pre-aligned scan, before the flexible registration."""
    q = SurfaceQuery(insp.cad)
    defects = identify_defects(insp.aligned_scan, insp.cad, cad_query=q, tolerance=TOL, zones=zones)
    return score(case, defects, q.closest(insp.aligned_scan.vertices).distance)


def run(cases: list[str], alignments: list[str], workers: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in cases:
            case, paths, zones = case_files(name, Path(tmp))
            for spec in alignments:
                t0 = time.perf_counter()
                settings = InspectionSettings(tolerance=TOL, workers=workers, zones=zones, alignment=spec)
                insp = run_inspection(paths["cad"], paths["scan"], settings)
                seconds = time.perf_counter() - t0
                al = insp.alignment.to_dict()
                info = {"case": name, "alignment": spec, "method": settings.method, "evals": settings.evals,
                        "seconds": seconds,
                        "alignment_record": jsonable({k: al[k] for k in ("method", "spec", "datums", "residuals")})}
                for stage, s in (("registered", score(case, insp.defects, insp.criteria.reg_to_cad)),
                                 ("rigid", rigid_scores(case, insp, zones))):
                    rows.append({**info, "stage": stage, **s, "targets": targets_met(s)})
                    print(f"{name:3s} {spec:28s} {stage:10s} {score_line(s)}  ({seconds:.1f} s)", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| case | alignment | scored | worst hole/contour error (um) | worst zero-amplitude (um) | dent error (um) "
        "| SAE (um) | fit p95 (um) | datum residual (mm) | datum pose from best fit (mm RMS) | all targets |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        res = r["alignment_record"]["residuals"]
        dat = f"{res['max_mm']:.3f}" if "max_mm" in res else "-"
        moved = f"{res['from_best_fit_mm']:.2f}" if "from_best_fit_mm" in res else "-"
        stage = "after registration" if r["stage"] == "registered" else "rigid (no flexible step)"
        lines.append(
            f"| {r['case']} | {r['alignment']} | {stage} | {r['worst_hole_contour_um']:.0f} | "
            f"{r['worst_zero_um']:.0f} | {r['worst_dent_um']:.0f} | {r['sae_um']:.0f} | {r['fit_p95_um']:.0f} | "
            f"{dat} | {moved} | {'yes' if all(r['targets'].values()) else 'no'} |")
    lines += ["", "nan: a feature the scorer could not measure on the unregistered scan (a hole not matched "
              "within its radius).", "", "Per defect after registration, estimated amplitude (error), um:", ""]
    lines += defect_lines([r for r in rows if r["stage"] == "registered"], "alignment")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="A1,B,C")
    ap.add_argument("--align", action="append", metavar="SPEC",
                    help="a datum alignment compared with best-fit (repeatable; default holes:H1,H2 and "
                         "holes:H1,H2,tilt=best-fit)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "datum_alignment"), help="output path stem (.json and .md)")
    a = ap.parse_args()
    rows = run(a.cases.split(","), ["best-fit"] + (a.align or ["holes:H1,H2", "holes:H1,H2,tilt=best-fit"]),
               a.workers)
    md = table(rows)
    print()
    print(md)
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    cmd = ("python benchmarks/datum_alignment.py " + " ".join(sys.argv[1:])).strip()
    stem.with_suffix(".json").write_text(json.dumps({"command": cmd, "units": "um unless stated", "rows": rows},
                                                    indent=1, default=float) + "\n")
    stem.with_suffix(".md").write_text(f"Command: `{cmd}`\n\n" + md)


if __name__ == "__main__":
    main()
