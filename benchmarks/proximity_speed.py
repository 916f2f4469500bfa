"""Speed and memory of the exact closest-point query
===================================================

Times :meth:`bofr_core.proximity.SurfaceQuery.closest` on the four workloads
of an inspection and compares it with VTK's ``vtkStaticCellLocator``
(``FindClosestPoint`` looped in Python, the usual way to get exact closest
points from VTK) on the same data:

1. 248k over-sampled scan points, registered (within ~0.1 mm of the CAD),
   against the CAD (2,000 triangles);
2. the same 248k points (free state) against their quadric-simplified scan
   (20,000 triangles of mixed sizes, pymeshlab);
3. the 1,100 CAD vertices against the 500,000-triangle registered scan (the
   backward Hausdorff term; the query is built for every evaluation, so the
   build time counts);
4. 4,000 registered scan points against the CAD (case A1 size, called
   hundreds of times per inspection).

Data: ``make_case("A1")``, ``subdivided(case, 200_000)`` and
``simplify(scan, 20_000)``; the registered positions are the cases' exact
answer (``manufactured``). Times are the best of ``--repeat`` runs
(``time.perf_counter``); memory is the peak of traced allocations during one
query (``tracemalloc``: numpy and Python objects, not the KD-tree's C++
internals), run separately from the timings. ``max|d - d_vtk|`` is the
largest difference of the distances (mm).

Usage::

    python benchmarks/proximity_speed.py
    python benchmarks/proximity_speed.py --baseline 55efcb5   # also time proximity.py of that git revision
    python benchmarks/proximity_speed.py --no-vtk --workloads 1,2

``--out FILE.json`` writes the numbers.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import tracemalloc
import types
from pathlib import Path
from typing import Callable, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bofr_core.mesh import Mesh  # noqa: E402
from bofr_core.proximity import SurfaceQuery  # noqa: E402


def build_workloads() -> dict[int, tuple[str, Mesh, np.ndarray]]:
    """The four (label, mesh, points) workloads."""
    from bofr_core.simplify import simplify
    from bofr_core.synthetic import make_case, subdivided

    t0 = time.perf_counter()
    case = make_case("A1")
    sub = subdivided(case, 200_000)
    simp = simplify(sub.scan, 20_000)
    reg = Mesh(sub.manufactured.vertices, sub.scan.faces, "registered scan")
    print(f"data built in {time.perf_counter() - t0:.1f} s: CAD {case.cad.n_faces} triangles, "
          f"over-sampled scan {sub.scan.n_vertices} vertices / {sub.scan.n_faces} triangles, "
          f"simplified {simp.n_faces} triangles")
    return {
        1: (f"{sub.scan.n_vertices} registered points vs CAD ({case.cad.n_faces} tri)", case.cad,
            sub.manufactured.vertices),
        2: (f"{sub.scan.n_vertices} free-state points vs simplified scan ({simp.n_faces} tri)", simp,
            sub.scan.vertices),
        3: (f"{case.cad.n_vertices} CAD vertices vs registered scan ({reg.n_faces} tri)", reg, case.cad.vertices),
        4: (f"{case.manufactured.n_vertices} registered points vs CAD ({case.cad.n_faces} tri)", case.cad,
            case.manufactured.vertices),
    }


def best_of(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    """Smallest wall time of ``repeat`` calls, and the last result."""
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def peak_mb(fn: Callable[[], object]) -> float:
    """Peak traced memory above the starting level during one call, MB."""
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    fn()
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak / 1e6


def vtk_closest(mesh: Mesh, points: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Build time, loop time and distances with vtkStaticCellLocator.FindClosestPoint."""
    import pyvista as pv
    import vtk
    from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator

    t0 = time.perf_counter()
    poly = pv.PolyData.from_regular_faces(mesh.vertices, mesh.faces)
    loc = vtkStaticCellLocator()
    loc.SetDataSet(poly)
    loc.BuildLocator()
    t1 = time.perf_counter()
    cp = [0.0, 0.0, 0.0]
    cid, sid, d2 = vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    out = np.empty(len(points))
    for i, p in enumerate(points.tolist()):
        loc.FindClosestPoint(p, cp, cid, sid, d2)
        out[i] = d2.get()
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, np.sqrt(out)


def load_baseline(rev: str) -> types.ModuleType:
    """``bofr_core/proximity.py`` of a git revision, as a module."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:bofr_core/proximity.py"],
                         check=True, capture_output=True, text=True).stdout
    mod = types.ModuleType(f"proximity_{rev}")
    mod.__dict__["__package__"] = "bofr_core"  # its relative imports resolve in the package
    exec(compile(src, f"{rev}:bofr_core/proximity.py", "exec"), mod.__dict__)
    return mod


def run_query(cls: type, mesh: Mesh, pts: np.ndarray, repeat: int) -> dict:
    """Build and query times, peak memory and the distances of one implementation."""
    t_build, q = best_of(lambda: cls(mesh), repeat)
    t_query, res = best_of(lambda: q.closest(pts), repeat)
    mem = peak_mb(lambda: q.closest(pts))
    return {"build_s": t_build, "query_s": t_query, "peak_mb": mem, "distance": res.distance}


def main() -> None:
    ap = argparse.ArgumentParser(description="closest-point query: speed, memory, agreement with VTK")
    ap.add_argument("--workloads", default="1,2,3,4")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-vtk", action="store_true", help="skip the VTK comparison")
    ap.add_argument("--baseline", default=None, help="also time bofr_core/proximity.py of this git revision")
    ap.add_argument("--out", default=None, help="write the numbers to this JSON file")
    a = ap.parse_args()
    which = [int(w) for w in a.workloads.split(",")]
    data = build_workloads()
    base: Optional[types.ModuleType] = load_baseline(a.baseline) if a.baseline else None
    results = {}
    for w in which:
        label, mesh, pts = data[w]
        rep = a.repeat if w != 4 else max(a.repeat, 20)
        print(f"\nworkload {w}: {label}")
        r = run_query(SurfaceQuery, mesh, pts, rep)
        print(f"  SurfaceQuery      build {r['build_s']:8.4f} s  query {r['query_s']:8.4f} s  "
              f"peak {r['peak_mb']:7.1f} MB")
        row = {"label": label, "new": {k: v for k, v in r.items() if k != "distance"}}
        if base is not None:
            rb = run_query(base.SurfaceQuery, mesh, pts, rep)
            diff = float(np.max(np.abs(rb["distance"] - r["distance"])))
            print(f"  baseline {a.baseline:8s} build {rb['build_s']:8.4f} s  query {rb['query_s']:8.4f} s  "
                  f"peak {rb['peak_mb']:7.1f} MB  max|d - d_base| {diff:.2e} mm")
            row["baseline"] = {**{k: v for k, v in rb.items() if k != "distance"}, "max_abs_diff_mm": diff}
        if not a.no_vtk:
            tb, tq, dv = vtk_closest(mesh, pts)
            diff = float(np.max(np.abs(dv - r["distance"])))
            print(f"  VTK static locator build {tb:8.4f} s  query {tq:8.4f} s  (Python loop)  "
                  f"max|d - d_vtk| {diff:.2e} mm")
            row["vtk"] = {"build_s": tb, "query_s": tq, "max_abs_diff_mm": diff}
        results[w] = row
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=2))
        print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
