"""Accuracy benchmark: known defects through registration, every case, every method
===============================================================================

For each virtual case study of :mod:`bofr_core.synthetic` (A1-A3, B, C, D)
and each method (``sheet``, ``bofr2``, ``bofr1``, and ``rigid``: the best
rigid fit with no flexible step, what a conventional CAI tool reports), this
runs the same inspection as ``bofr inspect`` on the files ``bofr synth``
writes (with the case's named contour zones, ``--zones``), then compares every
estimated defect amplitude (EDA) with the known one (KDA):

* hole: the measured in-plane position deviation of the hole centre;
* contour zone: the zone's median signed in-plane deviation;
* dent: the peak signed surface deviation over the dent's vertices.

MAE (paper Eq. 8) is ``|KDA - EDA| / tolerance`` per defect (tolerance 1 mm);
SAE (Eq. 9) is the 95th percentile of the per-vertex ``|KDA - EDA|`` over all
defect vertices (a hole's or zone's vertices carry its estimate, a dent's
vertices their own deviation). The surface fit is the 95th percentile of the
registered scan's distance to the CAD, excluding defect vertices.

Targets (issue 4) for the default method on every case: every hole and
contour defect within 100 um, SAE <= 50 um, zero-amplitude defects below
50 um, dents within 100 um, fit p95 <= 40 um. A defect the inspection gave
no estimate of (a hole with no matching loop on the registered scan, a zone
with no contour sample) is listed as not measured and misses its targets; the
worst errors, MAE and SAE are over the defects measured.

The real-scan cases (issue 10: R1-R5, S1, S2, see docs/synthetic.md) are
scored the same way on the part alone: the inspection leaves out the
vertices it finds are not the part, and the truth says which are clutter;
each row also counts the vertices it left out wrongly and the clutter it
kept, and pairs of cases scanned from one part (R2-R5 against R1: clutter,
point cloud) are compared defect by defect and vertex by vertex.

Usage::

    python benchmarks/accuracy.py                       # everything (several minutes)
    python benchmarks/accuracy.py --cases A1,B --methods sheet,rigid --evals 20
    python benchmarks/accuracy.py --cases R1,R2,R3,R4,R5,S1,S2 --methods sheet --evals 20 \
        --out benchmarks/results/accuracy_real

Writes ``benchmarks/results/accuracy.json`` and ``accuracy.md`` (the table
the README quotes) and prints the table.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bofr_core.criteria import evaluate  # noqa: E402
from bofr_core.files import atomic_write_text, to_json  # noqa: E402
from bofr_core.measure import identify_defects  # noqa: E402
from bofr_core.pipeline import InspectionSettings, run_inspection  # noqa: E402
from bofr_core.proximity import SurfaceQuery  # noqa: E402
from bofr_core.synthetic import CASES  # noqa: E402

from _common import case_files, defect_lines, score_line  # noqa: E402

PAIRS = {"R2": "R1", "R3": "R1", "R4": "R1", "R5": "R1"}  # case -> the same part scanned cleanly, as a mesh

TOL = 1.0
PAPER_BOFR2_WORST_UM = {"B": 84, "C": 215, "D": 105}  # paper Tables 2-4, worst |KDA - EDA|
RESULTS = ROOT / "benchmarks" / "results"


def rigid_only(cad_path: Path, scan_path: Path, zones: list[dict]):
    """Best rigid fit of the part, no flexible step: (registered part vertices, defects, criteria, part index)."""
    from bofr_core.io import read_mesh
    from bofr_core.scan_part import find_part, load_scan

    cad, _ = read_mesh(cad_path)
    scan, _ = load_scan(scan_path)
    q = SurfaceQuery(cad)
    found = find_part(scan, cad, InspectionSettings(tolerance=TOL), cad_query=q)
    part = found.part
    v = found.alignment.apply(part.vertices)
    reg = part.copy(vertices=v)
    crit = evaluate(part.copy(vertices=v), v, cad, cad_query=q)
    return v, identify_defects(reg, cad, cad_query=q, tolerance=TOL, zones=zones), crit, found.isolation.part_index


def _worst(errors) -> float:
    """The largest error of the defects that were measured (NaN when none was): one not measured
    (a hole not found on the registered scan) is counted apart, in ``not_measured``, as a miss."""
    e = [v for v in errors if np.isfinite(v)]
    return float(max(e)) if e else float("nan")


def score(case, defects, reg_to_cad: np.ndarray, part_index: np.ndarray | None = None) -> dict:
    """Every defect's KDA vs EDA, MAE, SAE and the surface fit.

    ``defects`` and ``reg_to_cad`` are per vertex of the inspected part, whose
    input indices are ``part_index`` (all scan vertices when None); the
    truth's clutter vertices never count in the fit.
    """
    n = case.scan.n_vertices
    part_index = np.arange(n) if part_index is None else np.asarray(part_index, np.int64)
    to_part = np.full(n, -1, np.int64)
    to_part[part_index] = np.arange(len(part_index))
    clutter = case.clutter_mask()
    kept = np.zeros(n, bool)
    kept[part_index] = True
    rows = []
    per_vertex_err: list[np.ndarray] = []
    zones = {z.name: z for z in defects.contours}
    defect_vertices = np.zeros(n, dtype=bool)
    lost = 0
    for d in case.defects:
        ids_full = np.asarray(case.defect_vertex_ids.get(d.id, []), dtype=np.int64)
        defect_vertices[ids_full] = True
        lost += int(np.count_nonzero(to_part[ids_full] < 0))
        ids = to_part[ids_full][to_part[ids_full] >= 0]  # defect vertices the inspection kept
        if d.kind == "hole":
            c = np.asarray(d.params["centre"])
            h = min(defects.holes, key=lambda h: np.linalg.norm(np.asarray(h.nominal_center) - c))
            eda = float(h.deviation)
            why = f"hole {h.name} not found on the registered scan" if h.missing else "hole deviation NaN"
        elif d.kind == "contour":
            name = d.zone if d.zone.startswith("contour") else f"contour-{d.zone}"
            eda = float(zones[name].median)
            why = f"zone {name} {zones[name].status}: no contour sample on the registered scan"
        else:  # dent: peak signed deviation over its vertices, along the dent's sign
            dev = defects.deviation[ids]
            sign = np.sign(d.params.get("height_mm", d.amplitude_mm)) or 1.0
            eda = float(np.max(sign * dev)) if len(ids) else float("nan")
            why = "no dent vertex kept by the inspection"
            kda_v = np.abs(case.kda[part_index[ids]])
            per_vertex_err.append(np.abs(kda_v - sign * dev))
        kda = float(d.amplitude_mm)
        err = abs(kda - eda)
        why = None if np.isfinite(eda) else why  # the inspection gave no estimate: a miss, counted apart
        if d.kind != "dent" and why is None:
            per_vertex_err.append(np.full(len(ids), err))
        rows.append({"id": d.id, "kind": d.kind, "zone": d.zone, "kda_mm": kda, "eda_mm": eda,
                     "error_um": 1000 * err, "mae": err / TOL, "not_measured": why})
    defect_vertices |= case.kda > 0
    errs = np.concatenate(per_vertex_err) if per_vertex_err else np.zeros(1)
    fit_vertices = ~defect_vertices[part_index] & ~clutter[part_index]
    fit = float(np.percentile(reg_to_cad[fit_vertices], 95))
    holes_contours = [r for r in rows if r["kind"] != "dent"]
    zero = [r for r in rows if r["kda_mm"] == 0]
    dents = [r for r in rows if r["kind"] == "dent"]
    maes = [r["mae"] for r in rows if np.isfinite(r["mae"])]
    return {
        "defects": rows,
        "worst_hole_contour_um": _worst(r["error_um"] for r in holes_contours),
        "worst_zero_um": _worst(r["error_um"] for r in zero),
        "worst_dent_um": _worst(r["error_um"] for r in dents),
        # defects with no estimate (a miss for every target they take part in), e.g. "hole-A: hole H3 not found ..."
        "not_measured": [f"{r['id']}: {r['not_measured']}" for r in rows if r["not_measured"]],
        "mae_max": max(maes) if maes else float("nan"),
        "mae_mean": float(np.mean(maes)) if maes else float("nan"),
        "sae_um": 1000 * float(np.percentile(errs, 95)),
        "fit_p95_um": 1000 * fit,
        "excluded": int(n - len(part_index)),
        "excluded_wrongly": int(np.count_nonzero(~kept & ~clutter)),
        "clutter_kept": int(np.count_nonzero(kept & clutter)),
        "defect_vertices_lost": lost,
    }


def targets_met(s: dict) -> dict:
    """The issue's targets, each True/False; a defect not measured misses its targets."""
    miss = {r["id"] for r in s["defects"] if not np.isfinite(r["error_um"])}
    kinds = {r["kind"] for r in s["defects"] if r["id"] in miss}
    zero_missed = any(r["kda_mm"] == 0 for r in s["defects"] if r["id"] in miss)
    return {
        "hole_contour<=100um": s["worst_hole_contour_um"] <= 100 and not kinds - {"dent"},
        "sae<=50um": s["sae_um"] <= 50 and not miss,
        "zero<50um": not (s["worst_zero_um"] >= 50) and not zero_missed,
        "dent<=100um": not (s["worst_dent_um"] > 100) and "dent" not in kinds,
        "fit_p95<=40um": s["fit_p95_um"] <= 40,
    }


def run(cases: list[str], methods: list[str], evals: int, workers: int) -> list[dict]:
    out = []
    registered: dict[tuple[str, str], np.ndarray] = {}  # (case, method) -> registered vertices, NaN where left out
    with tempfile.TemporaryDirectory() as tmp:
        for name in cases:
            case, paths, zones = case_files(name, Path(tmp))
            for method in methods:
                t0 = time.perf_counter()
                if method == "rigid":
                    v, defects, crit, part_index = rigid_only(paths["cad"], paths["scan"], zones)
                    info = {"selected": None}
                else:
                    settings = InspectionSettings(method=method, evals=evals, tolerance=TOL, workers=workers,
                                                  zones=zones)
                    insp = run_inspection(paths["cad"], paths["scan"], settings)
                    defects, crit = insp.defects, insp.criteria
                    v = insp.registered.vertices
                    part_index = (np.arange(insp.scan.n_vertices) if insp.isolation is None
                                  else insp.isolation.part_index)
                    ev = insp.search.evaluations[insp.selected]
                    info = {"selected": insp.selected, "params": ev.params, "evaluations": len(insp.search.evaluations),
                            "pareto": len(insp.search.pareto), "timing": insp.timing}
                seconds = time.perf_counter() - t0
                s = score(case, defects, crit.reg_to_cad, part_index)
                row = {"case": name, "method": method, "seconds": seconds, **info, **s,
                       "hausdorff": crit.hausdorff, "strain": crit.strain, "qos": crit.qos,
                       "n_scan": case.scan.n_vertices, "conditions": case.info.get("scan_conditions")}
                row["targets"] = targets_met(s)
                full = np.full((case.scan.n_vertices, 3), np.nan)
                full[part_index] = v
                registered[(name, method)] = full
                base = PAIRS.get(name)
                if (base, method) in registered:
                    row["versus"] = compare(case, row, registered[(name, method)],
                                            next(r for r in out if r["case"] == base and r["method"] == method),
                                            registered[(base, method)])
                out.append(row)
                print(f"{name:3s} {method:6s} {seconds:6.1f} s  {score_line(s)}", flush=True)
    return out


def compare(case, row: dict, reg: np.ndarray, base_row: dict, base_reg: np.ndarray) -> dict:
    """How far a case's answer is from the same part's clean mesh scan (``PAIRS``): the largest
    difference of an estimated amplitude, and of a registered part vertex (matched through the truth's
    clutter, which the clean scan lacks), um."""
    part = np.flatnonzero(~case.clutter_mask())  # in order: the clean scan's vertices
    d = np.linalg.norm(reg[part] - base_reg, axis=1)
    eda = {r["id"]: r["eda_mm"] for r in base_row["defects"]}
    return {"case": base_row["case"],
            "max_eda_difference_um": max(1000 * abs(r["eda_mm"] - eda[r["id"]]) for r in row["defects"]),
            "max_vertex_difference_um": 1000 * float(np.nanmax(d)) if np.isfinite(d).any() else float("nan"),
            "p95_vertex_difference_um": 1000 * float(np.nanpercentile(d, 95)) if np.isfinite(d).any()
            else float("nan"),
            "time_ratio": row["seconds"] / base_row["seconds"]}


def table(rows: list[dict]) -> str:
    """Markdown: one line per case and method, then per-defect detail."""
    lines = [
        "| case | method | worst hole/contour error (um) | worst zero-amplitude (um) | dent error (um) | MAE max | SAE (um) "
        "| fit p95 (um) | paper BOFR-2 worst (um) | time (s) | targets |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def worst(r: dict, key: str, keep) -> str:
        """The worst measured error, and the defects of that column that were not measured (a miss)."""
        miss = [d["id"] for d in r["defects"] if keep(d) and not np.isfinite(d["error_um"])]
        return f"{r[key]:.0f}" + (f" + NOT MEASURED: {', '.join(miss)}" if miss else "")

    for r in rows:
        met = r["targets"]
        ok = "all met" if all(met.values()) else "missed: " + ", ".join(k for k, v in met.items() if not v)
        lines.append(
            f"| {r['case']} | {r['method']} | {worst(r, 'worst_hole_contour_um', lambda d: d['kind'] != 'dent')} | "
            f"{worst(r, 'worst_zero_um', lambda d: d['kda_mm'] == 0)} | "
            f"{worst(r, 'worst_dent_um', lambda d: d['kind'] == 'dent')} | {100 * r['mae_max']:.1f} % | "
            f"{r['sae_um']:.0f} | {r['fit_p95_um']:.0f} | "
            f"{PAPER_BOFR2_WORST_UM.get(r['case'], '-')} | {r['seconds']:.1f} | {ok} |"
        )
    missed = [f"{r['case']} {r['method']}: {m}" for r in rows for m in r.get("not_measured", ())]
    if missed:
        lines += ["", "Not measured (a miss; the worst errors, MAE and SAE above are over the defects measured):", ""]
        lines += [f"- {m}" for m in missed]
    lines += ["", "Per defect, known amplitude (KDA) and estimated amplitude (EDA), um:", ""]
    lines += defect_lines(rows, "method", lambda m: f"{m} EDA (err)")
    real = [r for r in rows if r.get("conditions") or r["case"] in PAIRS]
    if real:
        lines += ["", "The part, not the clutter (vertices; versus: the same part's clean mesh scan, um):", "",
                  "| case | method | scan vertices | left out | left out wrongly | clutter kept | defect vertices lost "
                  "| versus | max defect difference | max vertex difference | p95 vertex difference | time ratio |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in real:
            vs = r.get("versus") or {}
            lines.append(
                f"| {r['case']} | {r['method']} | {r['n_scan']} | {r['excluded']} | {r['excluded_wrongly']} | "
                f"{r['clutter_kept']} | {r['defect_vertices_lost']} | {vs.get('case', '-')} | "
                + (f"{vs['max_eda_difference_um']:.1f} | {vs['max_vertex_difference_um']:.1f} | "
                   f"{vs['p95_vertex_difference_um']:.1f} | {vs['time_ratio']:.2f} |" if vs else "- | - | - | - |"))
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default="sheet,bofr2,bofr1,rigid")
    ap.add_argument("--evals", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "accuracy"), help="output path stem (.json and .md)")
    a = ap.parse_args()
    rows = run(a.cases.split(","), a.methods.split(","), a.evals, a.workers)
    md = table(rows)
    print()
    print(md)
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python benchmarks/accuracy.py " + " ".join(sys.argv[1:])
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown") if Path("/proc/cpuinfo").exists() else "unknown"
    # to_json: strict JSON, a not-measured defect's NaN written as null
    atomic_write_text(stem.with_suffix(".json"), to_json({"command": cmd.strip(), "units": "um unless stated",
                                                         "cpu": cpu, "rows": rows}))
    atomic_write_text(stem.with_suffix(".md"), f"Command: `{cmd.strip()}`\n\n" + md)


if __name__ == "__main__":
    main()
