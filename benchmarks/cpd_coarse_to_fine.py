"""Coarse-to-fine for the CPD methods (BOFR-2, BOFR-1): accuracy and speed, before and after
=========================================================================================

Puts side by side what :mod:`accuracy` and :mod:`inspect_speed` measured for
several values of the CPD methods' ``search_triangles`` (None: the search
registers the full registration mesh; N: it registers the scan simplified to N
triangles and the selected member is registered once more, cold, on the full
mesh). It runs nothing itself: each input is one of those benchmarks' JSON
files, labelled, e.g. ::

    python benchmarks/cpd_coarse_to_fine.py \
        --accuracy none=/tmp/acc_before.json,4000=/tmp/acc_4000.json \
        --speed benchmarks/results/inspect_speed_bofr2_flat_ab.json,benchmarks/results/inspect_speed_bofr2_A1_ab.json \
        --out benchmarks/results/bofr2_coarse_to_fine

Per case and method: worst hole/contour error, dent error and fit p95 (um),
the selected member and its (lam, beta), for every label; per speed file:
the median wall and CPU time of every variant and its ratio to the first.

``--transfer A1,flat`` also checks that CPD's parameters mean the same on the
simplified scan (the theory: the data term sums over the CAD points, the
field's RKHS norm does not depend on the sampling): for a few (lam, beta)
across the bounds, one CPD on the full registration mesh and one on its
``--triangles`` simplification carried to it, their distance (um) and both
runs' Hausdorff and strain measured on the full mesh.
Writes ``OUT.json`` and ``OUT.md``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bofr_core.files import atomic_write_text, to_json  # noqa: E402


def _labelled(spec: str) -> dict[str, Path]:
    out = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        label, _, path = item.partition("=")
        out[label] = Path(path)
    return out


def _um(x) -> str:
    return "-" if x is None else f"{x:.0f}"


def accuracy_table(runs: dict[str, list[dict]]) -> list[str]:
    """Markdown rows: per case and method, every label's figures."""
    labels = list(runs)
    keyed = {lab: {(r["case"], r["method"]): r for r in rows} for lab, rows in runs.items()}
    keys = list(dict.fromkeys(k for lab in labels for k in keyed[lab]))
    head = ["case", "method"]
    for lab in labels:
        head += [f"{lab}: worst hole/contour (um)", f"{lab}: dent (um)", f"{lab}: fit p95 (um)",
                 f"{lab}: selected (lam, beta)", f"{lab}: time (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for case, method in keys:
        cells = [case, method]
        for lab in labels:
            r = keyed[lab].get((case, method))
            if r is None:
                cells += ["-"] * 5
                continue
            p = r.get("params") or {}
            cells += [_um(r.get("worst_hole_contour_um")), _um(r.get("worst_dent_um")), _um(r.get("fit_p95_um")),
                      f"{r.get('selected')} ({p.get('lam', float('nan')):.3g}, {p.get('beta', float('nan')):.3g})",
                      f"{r.get('seconds', float('nan')):.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def speed_table(files: list[Path]) -> tuple[list[str], list[dict]]:
    """Markdown rows and records: per speed file, every variant's medians and ratio to the first."""
    lines = ["| case | method | evaluations | variant | wall median (s) | runs (s) | CPU median (s) | "
             "wall ratio to first | selected (lam, beta) | load averages |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    recs = []
    for f in files:
        d = json.loads(f.read_text())
        variants = d["variants"]
        first = next(iter(variants.values()))["wall_s_median"]
        for name, v in variants.items():
            p = v.get("params") or {}
            loads = "; ".join(f"{x[0]:.2f}" for x in v.get("load_averages", []))
            lines.append(f"| {d['case']} | {d['method']} | {v.get('evaluations')} | {name} | {v['wall_s_median']:.1f} | "
                         + ", ".join(f"{x:.1f}" for x in v["wall_s_runs"])
                         + f" | {v['cpu_s_median']:.1f} | {v['wall_s_median'] / first:.2f} | "
                         f"{v.get('selected')} ({p.get('lam', float('nan')):.3g}, {p.get('beta', float('nan')):.3g}) | "
                         f"{loads} |")
            recs.append({"file": str(f), "case": d["case"], "method": d["method"], "variant": name,
                         "cpu": d.get("cpu"), "wall_s_median": v["wall_s_median"], "wall_s_runs": v["wall_s_runs"],
                         "cpu_s_median": v["cpu_s_median"], "ratio_to_first": v["wall_s_median"] / first,
                         "selected": v.get("selected"), "params": p, "load_averages": v.get("load_averages"),
                         "identical_results_across_runs": v.get("identical_results_across_runs")})
    return lines, recs


TRANSFER_PARAMS = ((2.0, 2.0), (1000.0, 2.47), (12.6, 3.77), (100.0, 1.0), (0.5, 0.5), (5.0, 5.0))


def transfer(case_name: str, triangles: int, directory: Path) -> list[dict]:
    """Full against coarse-then-carried CPD runs of ``case_name`` for :data:`TRANSFER_PARAMS`."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from inspect_speed import build_flat
    from profile_default import build_case

    from bofr_core.criteria import evaluate
    from bofr_core.pipeline import InspectionSettings
    from bofr_core.proximity import SurfaceQuery
    from bofr_core.registration.cpd_registrar import CPDRegistrar
    from bofr_core.scan_part import find_part, load_scan
    from bofr_core.simplify import Carrier
    from bofr_core.io import read_mesh

    case = build_flat(directory) if case_name == "flat" else build_case(case_name, directory)
    cad, _ = read_mesh(case["cad"])
    scan, _ = load_scan(case["scan"])
    q = SurfaceQuery(cad)
    s = InspectionSettings(method="bofr2")
    found = find_part(scan, cad, s, search_triangles=triangles, cad_query=q)
    (coarse, small), al = found.prepared, found.alignment
    work = coarse.copy(vertices=al.apply(coarse.vertices))
    searched = small.copy(vertices=al.apply(small.vertices))
    fine, crude = CPDRegistrar(w=s.w), CPDRegistrar(w=s.w)
    fine.prepare(work, cad, q)
    crude.prepare(searched, cad, q)
    carry = Carrier(searched, work.vertices)
    rows = []
    for lam, beta in TRANSFER_PARAMS:
        p = {"lam": lam, "beta": beta}
        of, oc = fine.register(p, threads=2), crude.register(p, threads=2)
        vf, vs = np.asarray(of.vertices), np.asarray(oc.vertices)
        vc = carry(vs)
        d = np.linalg.norm(vf - vc, axis=1) * 1e3
        cf, cc = (evaluate(work, v, cad, noise=s.noise, cad_query=q) for v in (vf, vc))
        cs = evaluate(searched, vs, cad, noise=s.noise, cad_query=q)  # what the coarse search sees
        rows.append({"case": case_name, "n_full": work.n_vertices, "n_coarse": searched.n_vertices,
                     "lam": lam, "beta": beta, "distance_p95_um": float(np.percentile(d, 95)),
                     "distance_max_um": float(d.max()), "hausdorff_full": cf.hausdorff,
                     "hausdorff_coarse": cc.hausdorff, "strain_full": cf.strain, "strain_coarse": cc.strain,
                     "hausdorff_searched": cs.hausdorff, "strain_searched": cs.strain,
                     "sigma2_full": of.info["sigma2"], "sigma2_coarse": oc.info["sigma2"]})
        print(rows[-1], flush=True)
    return rows


def transfer_table(rows: list[dict]) -> list[str]:
    lines = ["| case | vertices full / searched | lam | beta | full vs carried coarse: p95 / max (um) | "
             "Hausdorff full / carried / on the searched mesh (mm) | strain full / carried / on the searched mesh | "
             "final sigma2 full / coarse (normalised) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['n_full']} / {r['n_coarse']} | {r['lam']:g} | {r['beta']:g} | "
                     f"{r['distance_p95_um']:.0f} / {r['distance_max_um']:.0f} | "
                     f"{r['hausdorff_full']:.3f} / {r['hausdorff_coarse']:.3f} / {r['hausdorff_searched']:.3f} | "
                     f"{r['strain_full']:.4f} / {r['strain_coarse']:.4f} / {r['strain_searched']:.4f} | "
                     f"{r['sigma2_full']:.3g} / {r['sigma2_coarse']:.3g} |")
    return lines


def _shown_args(argv: list[str]) -> list[str]:
    """The command line as shown, with the note's text (printed below it) left out."""
    return ['"NOTE"' if k and argv[k - 1] == "--note" else x for k, x in enumerate(argv)]


def main() -> None:
    ap = argparse.ArgumentParser(description="CPD coarse-to-fine: accuracy and speed side by side")
    ap.add_argument("--accuracy", default="", help="LABEL=accuracy.json,... (benchmarks/accuracy.py --out)")
    ap.add_argument("--speed", default="", help="inspect_speed JSON files, comma separated")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bofr2_coarse_to_fine"))
    ap.add_argument("--note", default="", help="a paragraph put under the title")
    ap.add_argument("--transfer", default="", help="cases for the parameter-transfer check, e.g. A1,flat")
    ap.add_argument("--triangles", type=int, default=4000, help="the transfer check's search triangles")
    a = ap.parse_args()
    import tempfile

    trans: list[dict] = []
    for c in filter(None, (x.strip() for x in a.transfer.split(","))):
        with tempfile.TemporaryDirectory() as tmp:
            trans += transfer(c, a.triangles, Path(tmp))
    acc = {lab: json.loads(p.read_text())["rows"] for lab, p in _labelled(a.accuracy).items()}
    speed_files = [Path(s.strip()) for s in a.speed.split(",") if s.strip()]
    md = ["# CPD methods (BOFR-2, BOFR-1): coarse-to-fine search", "",
          "Command: `python benchmarks/cpd_coarse_to_fine.py " + " ".join(_shown_args(sys.argv[1:])) + "`", ""]
    if a.note:
        md += [a.note, ""]
    s_lines, s_recs = speed_table(speed_files) if speed_files else ([], [])
    if s_lines:
        md += ["## Speed (whole inspection, fresh process, 2 workers; variants interleaved)", ""] + s_lines + [""]
    if trans:
        md += [f"## Do CPD's parameters transfer to a scan simplified to {a.triangles} triangles?", ""]
        md += transfer_table(trans) + [""]
    if acc:
        md += ["## Accuracy (benchmarks/accuracy.py, 50 evaluations)", ""] + accuracy_table(acc) + [""]
    out = Path(a.out)
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    atomic_write_text(out.with_suffix(".json"), to_json({"command": md[2], "speed": s_recs, "transfer": trans,
                                                          "accuracy": acc}))
    print("\n".join(md))


if __name__ == "__main__":
    main()
