"""Benchmark: bofr_core nonrigid CPD vs pycpd
==========================================

Case-A sized problem of the BOFR-2 paper: a free-state SCAN of ~4,000 vertices
(a 480 x 350 mm panel on a jittered grid, bent into a cylindrical sag of
20 mm with 0.05 mm measurement noise) registered onto a flat CAD of ~1,100
vertices (coarser regular grid). Both codes get the same normalised inputs
(``bofr_core.cpd.Normalization`` of the CAD), the same lambda (pycpd's alpha),
beta and w, and run the same number of EM iterations (tol = 0).

Each engine runs in its own subprocess so that its peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is clean; the RSS just after
the imports and the input generation is reported too, so the increment due
to the registration is visible.

Run::

    python benchmarks/cpd_vs_pycpd.py [--iters 20] [--pycpd-iters 20]

Prints the figures and writes ``benchmarks/results/cpd_vs_pycpd.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LAM, BETA, W = 2.0, 2.0, 0.1


def make_case(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """SCAN (about 4000 x 3, bent, jittered) and CAD (about 1100 x 3, flat), mm."""
    rng = np.random.default_rng(seed)
    L, H, sag = 480.0, 350.0, 20.0
    # CAD: flat regular grid 41 x 27 = 1107 vertices.
    gx, gy = np.meshgrid(np.linspace(-L / 2, L / 2, 41), np.linspace(-H / 2, H / 2, 27))
    cad = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    # SCAN: 80 x 50 = 4000 material points, jittered by up to 1/4 of the spacing,
    # bent along x into a circular arc (length preserving) of 20 mm sag.
    u, v = np.meshgrid(np.linspace(-L / 2, L / 2, 80), np.linspace(-H / 2, H / 2, 50))
    u = u.ravel() + rng.uniform(-1.5, 1.5, u.size)
    v = v.ravel() + rng.uniform(-1.7, 1.7, v.size)
    R = ((L / 2) ** 2 + sag ** 2) / (2 * sag)
    x = R * np.sin(u / R)
    z = R * (1.0 - np.cos(u / R)) - sag  # ends up, centre 20 mm below the ends
    scan = np.c_[x, v, z] + rng.normal(0.0, 0.05, (u.size, 3))
    return scan, cad


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def worker(engine: str, iters: int, out: str) -> None:
    """Run one engine on the case, save vertices (mm) and figures."""
    from bofr_core.registration.cpd import Normalization, nonrigid_cpd

    scan, cad = make_case()
    norm = Normalization.from_fixed(cad)
    rss0 = _rss_mb()
    info: dict = {"engine": engine, "iterations": iters, "M": len(scan), "N": len(cad),
                  "rss_baseline_mb": rss0}
    stamps: list[float] = []   # wall clock at the end of every iteration
    if engine == "pycpd":
        from pycpd import DeformableRegistration

        t0 = time.perf_counter()
        reg = DeformableRegistration(X=norm.forward(cad), Y=norm.forward(scan), alpha=LAM, beta=BETA, w=W,
                                     max_iterations=iters, tolerance=0.0, sigma2=None)
        t1 = time.perf_counter()
        TY, _ = reg.register(callback=lambda **kw: stamps.append(time.perf_counter()))
        t2 = time.perf_counter()
        verts = norm.inverse(TY)
        info.update(setup_s=t1 - t0, iterate_s=t2 - t1, total_s=t2 - t0, ran=int(reg.iteration),
                    sigma2=float(reg.sigma2))
    else:
        t0 = time.perf_counter()
        res = nonrigid_cpd(scan, cad, lam=LAM, beta=BETA, w=W, max_iter=iters, tol=0.0,
                           progress=lambda ev: stamps.append(time.perf_counter()))
        t2 = time.perf_counter()
        verts = res.vertices
        ks = res.kernel.seconds
        info.update(setup_s=ks, iterate_s=(t2 - t0) - ks, total_s=t2 - t0, ran=res.iterations,
                    sigma2=res.sigma2, kernel_rank=res.kernel_rank, kernel_rel_error=res.kernel_rel_error,
                    kernel_leak=res.kernel_leak, sparse_iterations=res.sparse_iterations)
        # A complete run with the default settings (tol = 1e-5, max_iter = 150), for scale.
        full = nonrigid_cpd(scan, cad, lam=LAM, beta=BETA, w=W)
        info["default_run"] = dict(iterations=full.iterations, converged=full.converged, seconds=full.seconds,
                                   stop_reason=full.stop_reason, kernel_rank=full.kernel_rank,
                                   sparse_iterations=full.sparse_iterations,
                                   max_abs_z_mm=float(np.abs(full.vertices[:, 2]).max()))
    info["per_iter_s"] = info["iterate_s"] / max(1, info["ran"])
    # steady state: iterations 2..n from the per-iteration callbacks (no setup / finalisation)
    info["per_iter_steady_s"] = (stamps[-1] - stamps[0]) / (len(stamps) - 1) if len(stamps) > 1 else None
    info["rss_peak_mb"] = _rss_mb()
    np.save(out + ".npy", verts)
    with open(out + ".json", "w") as f:
        json.dump(info, f)


def run_engine(engine: str, iters: int, tmp: str) -> tuple[dict, np.ndarray]:
    out = os.path.join(tmp, engine)
    subprocess.run([sys.executable, __file__, "--worker", engine, "--iters", str(iters), "--out", out],
                   check=True, env=os.environ.copy())
    with open(out + ".json") as f:
        info = json.load(f)
    return info, np.load(out + ".npy")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=20, help="EM iterations for both engines (tol = 0)")
    ap.add_argument("--worker", choices=["pycpd", "bofr"], help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.iters, args.out)
        return

    with tempfile.TemporaryDirectory() as tmp:
        ours, v_ours = run_engine("bofr", args.iters, tmp)
        ref, v_ref = run_engine("pycpd", args.iters, tmp)
    d = np.linalg.norm(v_ours - v_ref, axis=1)
    scan, cad = make_case()
    summary = {
        "command": "python benchmarks/cpd_vs_pycpd.py --iters %d" % args.iters,
        "case": {"M_scan": len(scan), "N_cad": len(cad), "lam": LAM, "beta": BETA, "w": W,
                 "iterations": args.iters, "panel_mm": [480, 350], "sag_mm": 20},
        "env": {"OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"), "cpus": os.cpu_count(),
                "numpy": np.__version__},
        "bofr": ours,
        "pycpd": ref,
        "speedup_per_iteration": ref["per_iter_s"] / ours["per_iter_s"],
        "speedup_total": ref["total_s"] / ours["total_s"],
        "speedup_per_iteration_steady": (ref["per_iter_steady_s"] / ours["per_iter_steady_s"]
                                         if ours.get("per_iter_steady_s") and ref.get("per_iter_steady_s") else None),
        "diff_rms_mm": float(np.sqrt((d ** 2).mean())),
        "diff_max_mm": float(d.max()),
        "initial_max_abs_z_mm": float(np.abs(scan[:, 2]).max()),
        "bofr_max_abs_z_mm": float(np.abs(v_ours[:, 2]).max()),
        "pycpd_max_abs_z_mm": float(np.abs(v_ref[:, 2]).max()),
    }
    res_dir = ROOT / "benchmarks" / "results"
    res_dir.mkdir(parents=True, exist_ok=True)
    with open(res_dir / "cpd_vs_pycpd.json", "w") as f:
        json.dump(summary, f, indent=2)

    print(f"case: scan M={len(scan)}, CAD N={len(cad)}, lam={LAM}, beta={BETA}, w={W}, "
          f"{args.iters} iterations (tol=0)")
    for name, r in (("pycpd", ref), ("bofr ", ours)):
        extra = ""
        if name.startswith("bofr"):
            extra = (f", kernel rank {r['kernel_rank']} (rel. Frobenius error {r['kernel_rel_error']:.1e}, "
                     f"leak {r['kernel_leak']:.1e}), truncated E-steps {r['sparse_iterations']}")
        print(f"{name}: {r['per_iter_s'] * 1e3:9.2f} ms/iteration (steady state {r['per_iter_steady_s'] * 1e3:.2f}), "
              f"setup {r['setup_s']:.3f} s, "
              f"total {r['total_s']:.2f} s, peak RSS {r['rss_peak_mb']:.0f} MB "
              f"(baseline {r['rss_baseline_mb']:.0f} MB){extra}")
    print(f"speed-up per iteration: {summary['speedup_per_iteration']:.1f}x "
          f"(steady state {summary['speedup_per_iteration_steady']:.1f}x, "
          f"total incl. setup: {summary['speedup_total']:.1f}x)")
    print(f"difference bofr - pycpd: RMS {summary['diff_rms_mm']:.2e} mm, max {summary['diff_max_mm']:.2e} mm")
    print(f"max |z|: scan {summary['initial_max_abs_z_mm']:.2f} mm -> bofr {summary['bofr_max_abs_z_mm']:.3f} mm, "
          f"pycpd {summary['pycpd_max_abs_z_mm']:.3f} mm")
    dr = ours["default_run"]
    print(f"bofr default settings (tol=1e-5, max_iter=150): {dr['iterations']} iterations "
          f"({dr['stop_reason']}), {dr['seconds']:.2f} s, kernel rank {dr['kernel_rank']}, "
          f"{dr['sparse_iterations']} truncated E-steps, max |z| {dr['max_abs_z_mm']:.3f} mm")
    print(f"written {res_dir / 'cpd_vs_pycpd.json'}")


if __name__ == "__main__":
    main()
