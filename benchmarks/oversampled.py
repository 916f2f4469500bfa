"""Over-sampled scan: inspection time, memory and agreement with full resolution
==============================================================================

Real scans carry far more points than the registration needs (paper Section
2.6). This inspects a subdivided, re-noised case-A1 scan of about 250,000
vertices (``synthetic.subdivided``) with the default settings: the scan is
simplified to ``--max-scan-triangles`` (default 20,000) by quadric edge
collapse (``bofr_core.simplify``), the sheet method searches on a further
simplified copy and registers the selected member again on the 20,000
triangles, which is carried to every one of the 250,000 vertices. It prints
the wall time and peak memory of that run (targets: <= 30 s, <= 3 GB, issue
11), and how far its defect
measurements are from those of the ordinary full-resolution run on the
4,000-vertex case A1 scan (and both from the known truth).

Each inspection runs in its own subprocess so that peak RSS is its own.

Usage::

    python benchmarks/oversampled.py [--method sheet] [--evals N]

Writes ``benchmarks/results/oversampled.json``.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def child(which: str, method: str, evals: int | None, out: Path) -> None:
    """Run one inspection and dump its scores (in a fresh process)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from accuracy import score  # the same scoring as the accuracy benchmark

    from bofr_core.pipeline import InspectionSettings, run_inspection
    from bofr_core.synthetic import contour_zones, make_case, subdivided, write_case

    case = make_case("A1", seed=0)
    if which == "over":
        case = subdivided(case, 200_000)
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_case(case, Path(tmp))
        t0 = time.perf_counter()
        insp = run_inspection(paths["cad"], paths["scan"],
                              InspectionSettings(method=method, evals=evals, zones=contour_zones(case)["zones"]))
        seconds = time.perf_counter() - t0
    s = score(case, insp.defects, insp.criteria.reg_to_cad)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out.write_text(json.dumps({"which": which, "n_scan": case.scan.n_vertices, "n_registered_mesh":
                               insp.work_scan.n_vertices, "seconds": seconds, "timing": insp.timing,
                               "peak_rss_mb": peak_mb, "score": s}, default=float))


def main() -> None:
    ap = argparse.ArgumentParser(description="over-sampled scan benchmark")
    ap.add_argument("--method", default="sheet")
    ap.add_argument("--evals", type=int, default=None)
    ap.add_argument("--child", choices=["full", "over"])
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.child:
        child(a.child, a.method, a.evals, Path(a.out))
        return
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for which in ("full", "over"):
            o = Path(tmp) / f"{which}.json"
            cmd = [sys.executable, __file__, "--child", which, "--method", a.method, "--out", str(o)]
            if a.evals:
                cmd += ["--evals", str(a.evals)]
            subprocess.run(cmd, check=True)
            runs[which] = json.loads(o.read_text())
    full = {d["id"]: d for d in runs["full"]["score"]["defects"]}
    over = {d["id"]: d for d in runs["over"]["score"]["defects"]}
    rows = []
    for i, d in full.items():
        rows.append({"id": i, "kda_um": 1000 * d["kda_mm"], "full_um": 1000 * d["eda_mm"],
                     "over_um": 1000 * over[i]["eda_mm"],
                     "over_minus_full_um": 1000 * (over[i]["eda_mm"] - d["eda_mm"]),
                     "over_error_um": over[i]["error_um"]})
    r = runs["over"]
    result = {
        "command": "python benchmarks/oversampled.py " + " ".join(sys.argv[1:]),
        "method": a.method,
        "n_scan_vertices": r["n_scan"], "n_registered_mesh_vertices": r["n_registered_mesh"],
        "seconds": r["seconds"], "peak_rss_mb": r["peak_rss_mb"], "timing": r["timing"],
        "full_resolution_seconds": runs["full"]["seconds"],
        "max_abs_difference_um": max(abs(x["over_minus_full_um"]) for x in rows),
        "defects": rows,
        "targets": {"seconds<=30": r["seconds"] <= 30, "peak<=3GB": r["peak_rss_mb"] <= 3072},
    }
    print(f"over-sampled scan: {r['n_scan']} vertices (registered on {r['n_registered_mesh']}), "
          f"{r['seconds']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB")
    print(f"{'defect':12s} {'KDA':>6s} {'full':>7s} {'over':>7s} {'diff':>6s}   (um)")
    for x in rows:
        print(f"{x['id']:12s} {x['kda_um']:6.0f} {x['full_um']:7.1f} {x['over_um']:7.1f} {x['over_minus_full_um']:6.1f}")
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "oversampled.json").write_text(json.dumps(result, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
