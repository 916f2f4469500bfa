"""Thin-sheet registrar trial
=========================

Runs :class:`bofr_core.registration.sheet.SheetRegistrar` on the synthetic cases of
:mod:`bofr_core.synthetic` (known truth) and prints, per case and parameter
point, the registration error against the truth and the defect errors a
detector would see:

* hole: centre of a circle fitted (in the CAD plane at the hole) to the
  registered hole-boundary loop, minus the same fit on the true positions (um);
* contour: mean in-plane offset of the zone's registered contour vertices from
  the nominal contour, minus the same on the true positions (um);
* dent: height of the registered dent vertices above the CAD, minus the true
  height (largest error and error at the peak, um);
* fit: 95th percentile of the REG -> CAD distance outside the defects (um).

Usage::

    python benchmarks/sheet_trial.py A1 D --stiffness 1e4 --boundary 1
    python benchmarks/sheet_trial.py A3 --sweep           # a small (stiffness, boundary) grid
    python benchmarks/sheet_trial.py A1 --search --n 30   # 30 warm-started registrations
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bofr_core.criteria import strain  # noqa: E402
from bofr_core.proximity import SurfaceQuery  # noqa: E402
from bofr_core.registration.sheet import SheetRegistrar  # noqa: E402
from bofr_core.synthetic import make_case  # noqa: E402


def fit_circle(points: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Least-squares (Kasa) circle centre of points projected on a plane, shape (3,)."""
    n = normal / np.linalg.norm(normal)
    u = np.cross(n, [1.0, 0.0, 0.0])
    if np.linalg.norm(u) < 0.5:
        u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    d = points - centre
    a, b = d @ u, d @ w
    A = np.c_[2 * a, 2 * b, np.ones_like(a)]
    sol = np.linalg.lstsq(A, a * a + b * b, rcond=None)[0]
    return centre + sol[0] * u + sol[1] * w


def defect_errors(case, reg: np.ndarray, cad_query: SurfaceQuery) -> dict[str, float]:
    """Per-defect errors (um) of a registration against the truth."""
    true = case.manufactured.vertices
    out: dict[str, float] = {}
    for df in case.defects:
        ids = case.defect_vertex_ids[df.id]
        p = df.params
        if df.kind == "hole":
            c_reg = fit_circle(reg[ids], p["centre"], p["normal"])
            c_true = fit_circle(true[ids], p["centre"], p["normal"])
            out[df.id] = 1e3 * float(np.linalg.norm(c_reg - c_true))
        elif df.kind == "contour":
            poly, dirs = p["polyline"], p["offset_directions"]

            def offset(x: np.ndarray) -> np.ndarray:
                j = np.argmin(np.linalg.norm(x[:, None, :] - poly[None], axis=2), axis=1)
                return np.einsum("ij,ij->i", x - poly[j], dirs[j])

            out[df.id] = 1e3 * float(np.mean(offset(reg[ids])) - np.mean(offset(true[ids])))
        else:
            h_reg, _ = cad_query.signed_distance(reg[ids])
            h_true, _ = cad_query.signed_distance(true[ids])
            sgn = np.sign(p["height_mm"])
            out[df.id] = 1e3 * float(np.max(np.abs(h_reg - h_true)))
            k = int(np.argmax(sgn * h_true))
            out[df.id + "@peak"] = 1e3 * float(h_reg[k] - h_true[k])
    return out


def fit_stats(case, reg: np.ndarray, cad_query: SurfaceQuery) -> dict[str, float]:
    """REG -> CAD p95 outside the defects, and the error against the truth (um)."""
    mask = np.ones(case.scan.n_vertices, bool)
    for ids in case.defect_vertex_ids.values():
        mask[ids] = False
    # Dent regions: exclude their whole disc, not only the listed vertices.
    d = cad_query.closest(reg).distance
    err = np.linalg.norm(reg - case.manufactured.vertices, axis=1)
    return dict(
        p95_fit_um=1e3 * float(np.percentile(d[mask], 95)),
        p95_truth_fit_um=1e3 * float(np.percentile(cad_query.closest(case.manufactured.vertices).distance[mask], 95)),
        p95_err_um=1e3 * float(np.percentile(err[mask], 95)),
        max_err_um=1e3 * float(err[mask].max()),
        strain=strain(case.scan, case.scan.vertices, reg),
    )


def run_one(case, reg: SheetRegistrar, cq: SurfaceQuery, params: dict, initial=None, label: str = "") -> dict:
    t0 = time.perf_counter()
    out = reg.register(params, initial=initial)
    dt = time.perf_counter() - t0
    de = defect_errors(case, out.vertices, cq)
    fs = fit_stats(case, out.vertices, cq)
    worst_def = max(abs(v) for k, v in de.items() if "@" not in k)
    print(f"{label}{case.name} mu={params['stiffness']:.3g} beta={params['boundary']:.3g}: {dt:.2f}s it={out.iterations}"
          f" conv={out.converged} p95fit={fs['p95_fit_um']:.1f} (truth {fs['p95_truth_fit_um']:.1f}) "
          f"p95err={fs['p95_err_um']:.1f} maxerr={fs['max_err_um']:.1f} strain={fs['strain']:.2e} worst={worst_def:.1f}")
    print("    " + " ".join(f"{k}={v:+.1f}" for k, v in de.items()))
    return dict(out=out, seconds=dt, defects=de, fit=fs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cases", nargs="*", default=["A1"])
    ap.add_argument("--stiffness", type=float, default=None)
    ap.add_argument("--boundary", type=float, default=None)
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--search", action="store_true", help="time warm-started registrations at random parameters")
    ap.add_argument("--n", type=int, default=30, help="number of warm registrations with --search")
    ap.add_argument("--truth-start", action="store_true", help="start from the true answer")
    ap.add_argument("--align", action="store_true", help="pre-align with bofr_core.align (default: as delivered)")
    ap.add_argument("--bending", type=float, default=None, help="bending length in scan edge lengths")
    args = ap.parse_args()
    for name in args.cases:
        case = make_case(name)
        scan = case.scan
        cad = case.cad
        cq = SurfaceQuery(cad)
        if args.align:
            from bofr_core.align import align_rigid

            al = align_rigid(scan, cad, cad_query=cq)
            scan = scan.copy(vertices=al.apply(scan.vertices))
        reg = SheetRegistrar() if args.bending is None else SheetRegistrar(bending_spacings=args.bending)
        t0 = time.perf_counter()
        reg.prepare(scan, cad, cq)
        print(f"{name}: n_scan={scan.n_vertices} n_cad={cad.n_vertices} sag={case.info['sag_mm']:.1f} mm "
              f"prepare {time.perf_counter() - t0:.2f}s")
        default = {p.name: p.initial for p in reg.parameters}
        params = dict(default)
        if args.stiffness:
            params["stiffness"] = args.stiffness
        if args.boundary:
            params["boundary"] = args.boundary
        initial = case.manufactured.vertices if args.truth_start else None
        if args.sweep:
            for mu in (1e5, 1e6, 1e7, 1e8):
                for beta in (1.0,):
                    run_one(case, reg, cq, dict(stiffness=mu, boundary=beta), initial)
        elif args.search:
            rng = np.random.default_rng(0)
            first = run_one(case, reg, cq, params, initial, "cold ")
            done = [(np.log10([params["stiffness"], params["boundary"]]), first["out"].vertices)]
            t0 = time.perf_counter()
            lo = np.log10([p.lower for p in reg.parameters])
            hi = np.log10([p.upper for p in reg.parameters])
            for k in range(args.n):
                z = rng.uniform(lo, hi)
                near = min(done, key=lambda e: float(np.sum((e[0] - z) ** 2)))
                r = run_one(case, reg, cq, dict(stiffness=10 ** z[0], boundary=10 ** z[1]), near[1], f"warm{k:02d} ")
                done.append((z, r["out"].vertices))
            print(f"{args.n} warm registrations: {time.perf_counter() - t0:.1f}s")
        else:
            run_one(case, reg, cq, params, initial)


if __name__ == "__main__":
    main()
