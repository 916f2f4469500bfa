"""Benchmark: the CPD E-step's compiled tiles against the numpy path they replaced
================================================================================

Two measurements on the held-out flat panel of issue 11 (4,968 scan / 1,601
CAD vertices, ``inspect_speed.make_flat_case``), single-threaded:

1. **One full tile** of the dense E-step (all 4,968 scan points against one
   chunk of 39 CAD points, sigma2 = 0.3 in normalised units): the numpy path
   of sessions 5-6 (5-wide exponent GEMM, float32 cast and ``exp``, cast back,
   two BLAS sums; rebuilt here from its operations) against
   ``_cpd_tile.tile_sums``; per-entry time, median of interleaved repeats.
2. **The search's registrations** without the search: the 50 (lam, beta) a
   BOFR-2 search visits, on the scan it registers (rigidly aligned), both from
   a 50-evaluation inspection run here first with this tree, one after another
   in one process per code tree (``--code current,/path/to/old``), CPU seconds.

Run::

    python benchmarks/cpd_estep_tiles.py [--code current,OLD_TREE] [--repeat 3]

Prints the figures with the CPU model and writes
``benchmarks/results/cpd_estep_tiles.{json,md}``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _tile_inputs(M: int, w: int, sigma2: float):
    import numpy as np

    rng = np.random.default_rng(0)
    T = rng.uniform(-1.7, 1.7, size=(M, 3))
    X = rng.uniform(-1.7, 1.7, size=(w, 3))
    return T, X, 1.0 / sigma2


def tile_timings(repeat: int) -> dict:
    """Per-entry nanoseconds of one full tile: the numpy path and the compiled one (medians)."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    from bofr_core.registration._cpd_tile import LOG2E, tile_sums

    M, w, c = 4968, 39, 1e-3
    T, X, k = _tile_inputs(M, w, 0.3)
    # numpy path (sessions 5-6): [t k, -|t|^2 k/2, 1] @ [x, 1, -|x|^2 k/2]^T, float32 exp, BLAS sums.
    Ta = np.c_[T * k, -0.5 * k * (T * T).sum(axis=1), np.ones(M)]
    Xa = np.c_[X, np.ones(w), -0.5 * k * (X * X).sum(axis=1)]
    XR = np.ascontiguousarray(np.c_[np.ones(w), X])
    A = np.empty((M, w))
    A32 = np.empty((M, w), np.float32)
    ones = np.ones(M)

    def numpy_path():
        np.dot(Ta, Xa.T, out=A)
        A32[...] = A
        np.maximum(A32, -87.0, out=A32)
        np.exp(A32, out=A32)
        A[...] = A32
        den = ones @ A + c
        rr = 1.0 / den
        return A @ (XR * rr[:, None])

    k2 = k * LOG2E
    Tt = np.ascontiguousarray(np.r_[(T * k2).T, [-0.5 * k2 * (T * T).sum(axis=1)]])
    Xt = np.ascontiguousarray(np.c_[X, -0.5 * k2 * (X * X).sum(axis=1)])
    B = np.empty((w, M))
    Z = np.empty((4, M))
    pt1, logd = np.empty(w), np.empty(w)

    def compiled():
        tile_sums(Tt, Xt, XR, c, B, Z, pt1, logd)
        return Z

    ref, got = numpy_path(), compiled()
    times: dict[str, list[float]] = {"numpy": [], "compiled": []}
    with threadpool_limits(1):
        for _ in range(max(1, repeat)):
            for name, f in (("numpy", numpy_path), ("compiled", compiled)):
                n = 200
                t0 = time.perf_counter()
                for _ in range(n):
                    f()
                times[name].append((time.perf_counter() - t0) / n)
    per = {name: statistics.median(v) / (M * w) * 1e9 for name, v in times.items()}
    return {"tile": [M, w], "ns_per_entry": per, "ratio": per["numpy"] / per["compiled"],
            "max_rel_difference_of_sums": float(np.max(np.abs(got.T - ref)) / np.max(np.abs(ref)))}


def _child(a: argparse.Namespace) -> None:
    """Registrations of ``a.params`` one after another with the tree ``a.code_root``; CPU seconds."""
    sys.path.insert(0, a.code_root)
    import numpy as np

    from bofr_core.mesh import Mesh
    from bofr_core.registration.cpd_registrar import CPDRegistrar

    params = json.loads(Path(a.params).read_text())
    m = np.load(a.meshes)
    scan = Mesh(m["scan_vertices"], m["scan_faces"])
    cad = Mesh(m["cad_vertices"], m["cad_faces"])
    reg = CPDRegistrar()
    reg.prepare(scan, cad, None)
    reg.register(params[0])   # loads whatever is compiled; not timed
    t0 = time.process_time()
    iterations = 0
    for p in params:
        reg._kernels.clear()   # each evaluation factorises its own kernel, as in the search's workers
        iterations += reg.register(p).iterations
    Path(a.child_out).write_text(json.dumps({"cpu_s": time.process_time() - t0, "iterations": iterations}))


def main() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from profile_default import cpu_model

    ap = argparse.ArgumentParser(description="compiled E-step tiles against the numpy path")
    ap.add_argument("--code", default="current", help="trees to time the registrations with, comma separated")
    ap.add_argument("--repeat", type=int, default=3)
    for flag in ("--child-out", "--code-root", "--params", "--meshes"):
        ap.add_argument(flag, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child_out:
        _child(a)
        return
    sys.path.insert(0, str(ROOT))
    from inspect_speed import build_flat

    cpu = cpu_model()
    print(f"CPU: {cpu}, {os.cpu_count()} cores; load average {[round(x, 2) for x in os.getloadavg()]}", flush=True)
    tile = tile_timings(a.repeat)
    print(f"one tile {tile['tile'][0]} x {tile['tile'][1]}: numpy path {tile['ns_per_entry']['numpy']:.2f} ns/entry, "
          f"compiled {tile['ns_per_entry']['compiled']:.2f} ns/entry ({tile['ratio']:.2f}x); sums differ by "
          f"{tile['max_rel_difference_of_sums']:.1e} relative (float32 exp in the numpy path)", flush=True)
    trees = {v: (str(ROOT) if v == "current" else str(Path(v).resolve())) for v in a.code.split(",") if v}
    runs: dict[str, list[dict]] = {v: [] for v in trees}
    with tempfile.TemporaryDirectory() as tmp:
        import numpy as np

        from bofr_core.pipeline import InspectionSettings, run_inspection

        case = build_flat(Path(tmp) / "case")
        insp = run_inspection(case["cad"], case["scan"], InspectionSettings(method="bofr2", evals=50, workers=2))
        params_file = str(Path(tmp) / "params.json")
        Path(params_file).write_text(json.dumps([e.params for e in insp.search.evaluations]))
        meshes = str(Path(tmp) / "meshes.npz")
        np.savez(meshes, scan_vertices=insp.work_scan.vertices, scan_faces=insp.work_scan.faces,
                 cad_vertices=insp.cad.vertices, cad_faces=insp.cad.faces)
        search_iterations = sum(e.iterations for e in insp.search.evaluations)
        for k in range(max(1, a.repeat)):
            for v, root in trees.items():
                out = Path(tmp) / f"{k}-{abs(hash(v))}.json"
                subprocess.run([sys.executable, __file__, "--child-out", str(out), "--code-root", root,
                                "--params", params_file, "--meshes", meshes],
                               check=True, cwd=tmp)
                r = json.loads(out.read_text())
                runs[v].append(r)
                print(f"  repeat {k + 1} {v}: {r['cpu_s']:.2f} CPU-s, {r['iterations']} iterations", flush=True)
    regs = {v: {"cpu_s_median": statistics.median(r["cpu_s"] for r in rs), "cpu_s_runs": [r["cpu_s"] for r in rs],
                "iterations": rs[0]["iterations"]} for v, rs in runs.items()}
    print(f"(the search itself: {search_iterations} iterations)")
    for v, r in regs.items():
        print(f"{v}: median {r['cpu_s_median']:.2f} CPU-s for the search's registrations ({r['iterations']} iterations)")
    result = {"command": "python benchmarks/cpd_estep_tiles.py " + " ".join(sys.argv[1:]), "cpu": cpu,
              "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "tile": tile, "registrations": regs,
              "search_iterations": search_iterations}
    from bofr_core.files import atomic_write_bytes, to_json

    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(RESULTS / "cpd_estep_tiles.json", to_json(result).encode())
    md = [f"Command: `{result['command']}`", "", f"CPU: {cpu}", "",
          f"One full tile ({tile['tile'][0]} x {tile['tile'][1]}, single thread, median of {a.repeat}): numpy path "
          f"{tile['ns_per_entry']['numpy']:.2f} ns per entry, compiled {tile['ns_per_entry']['compiled']:.2f} ns "
          f"({tile['ratio']:.2f}x).", "",
          "| tree | CPU-s for the 50 registrations (median) | runs | iterations |", "|---|---|---|---|"]
    md += [f"| {v} | {r['cpu_s_median']:.2f} | {', '.join(f'{x:.2f}' for x in r['cpu_s_runs'])} | {r['iterations']} |"
           for v, r in regs.items()]
    atomic_write_bytes(RESULTS / "cpd_estep_tiles.md", ("\n".join(md) + "\n").encode())
    print(f"written {RESULTS / 'cpd_estep_tiles.json'}")


if __name__ == "__main__":
    main()
