"""Speed of a whole inspection, with its breakdown
================================================

Runs the default inspection (the method's default budget, or ``--evals``) (``bofr inspect``'s pipeline) on a
case-A-sized pair (virtual case A1: about 4,000 scan and 1,100 CAD vertices;
``--case D`` for the 11,000-vertex one) for the chosen method, and prints the
wall time and where it went: I/O, alignment, registrations, criteria,
optimiser overhead (search wall time minus what the evaluations themselves
took, divided by the parallel workers), defects. The paper needed 518-1,026 s
for this size (MATLAB, one thread).

Usage::

    python benchmarks/inspect_speed.py --method bofr2 --repeat 5   # issue 3 target: <= 15 s
    python benchmarks/inspect_speed.py --method sheet          # issue 4 target: <= 30 s (A), <= 90 s (D)
    python benchmarks/inspect_speed.py --method sheet --case D

With ``--repeat N`` the figure is the median of N runs (all of them are listed
and must give identical evaluations). Writes
``benchmarks/results/inspect_speed_<method>_<case>.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bofr_core.pipeline import InspectionSettings, run_inspection, write_outputs  # noqa: E402
from bofr_core.synthetic import make_case, write_case  # noqa: E402


def run_once(case_paths: dict, outdir: Path, method: str, evals, workers: int) -> dict:
    """One whole inspection; its wall time and breakdown."""
    t0 = time.perf_counter()
    insp = run_inspection(case_paths["cad"], case_paths["scan"],
                          InspectionSettings(method=method, evals=evals, workers=workers))
    t_write = time.perf_counter()
    write_outputs(insp, outdir)
    t_end = time.perf_counter()
    ev = [e for e in insp.search.evaluations]
    reg = float(np.nansum([e.register_seconds for e in ev]))
    crit = float(np.nansum([e.criteria_seconds for e in ev]))
    tm = insp.timing
    overhead = tm["search_s"] - (reg + crit) / max(workers, 1)
    return {
        "total_s": t_end - t0,
        "breakdown_s": {
            "read": tm.get("read_s"), "align": tm.get("align_s"), "simplify": tm.get("simplify_s"),
            "prepare": tm.get("prepare_s"), "search_wall": tm["search_s"],
            "registrations_cpu_sum": reg, "criteria_cpu_sum": crit,
            "optimiser_overhead_est": overhead, "defects": tm.get("defects_s"), "write": t_end - t_write,
        },
        "evaluations": len(ev), "n_scan": insp.scan.n_vertices, "n_cad": insp.cad.n_vertices,
        "pareto": len(insp.search.pareto), "selected": insp.selected,
        "fingerprint": [(e.params, e.hausdorff, e.strain) for e in ev],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description="whole-inspection wall time and breakdown")
    ap.add_argument("--method", default="bofr2")
    ap.add_argument("--case", default="A1")
    ap.add_argument("--evals", type=int, default=None, help="budget (default: the method's, 20 sheet / 50 CPD)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs; the figure is their median (this VM's speed drifts by +-15 %%)")
    a = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_case(make_case(a.case), Path(tmp) / "case")
        for k in range(max(1, a.repeat)):
            runs.append(run_once(paths, Path(tmp) / f"out{k}", a.method, a.evals, a.workers))
    # every run must have found the same thing (determinism), or the times compare nothing
    same = all(r["fingerprint"] == runs[0]["fingerprint"] for r in runs)
    totals = [r["total_s"] for r in runs]
    median = runs[int(np.argsort(totals)[len(totals) // 2])]
    out = {
        "command": "python benchmarks/inspect_speed.py " + " ".join(sys.argv[1:]),
        "case": a.case, "method": a.method, "evaluations": median["evaluations"], "workers": a.workers,
        "n_scan": median["n_scan"], "n_cad": median["n_cad"], "cpus": os.cpu_count(),
        "total_s": median["total_s"],
        "runs_total_s": totals,
        "identical_results_across_runs": same,
        "breakdown_s": median["breakdown_s"],
        "pareto": median["pareto"], "selected": median["selected"],
        "paper_s": "518-1026 (MATLAB, one thread)",
    }
    print(json.dumps(out, indent=1))
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / f"inspect_speed_{a.method}_{a.case}.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
