"""Profile of the default inspection against scan size
=====================================================

Runs the default inspection (method ``sheet`` with its default budget unless
``--method`` / ``--evals`` say otherwise) end to end on virtual cases of
several sizes and writes where the time goes: read, simplify, align,
prepare, search (each evaluation: registration iterations and seconds,
criteria seconds), defects, writing the outputs; and the peak resident memory
of the inspecting process (and of its largest search worker).

Sizes (``--sizes``, comma separated): a case name (``A1``: 4,026 scan
vertices; ``D``: 11,048) or ``CASE-subN``, the case's scan midpoint-subdivided
to about N vertices (:func:`bofr_core.synthetic.subdivided`; ``D-sub44000``:
43,712, ``A1-sub250000``: 248,046, ``A1-sub1000000``: 990,000). Each
inspection runs in a fresh subprocess (so that its peak RSS is its own and
Python start-up is counted), ``--repeat`` times; the figures are the median
run's. The CPU model and the load average (this machine is shared) are
printed and stored with every figure.

With ``--components`` one extra serial run per size times the registrar's
parts (factorisation, solve, configuration updates with their closest-point
queries, the IRLS refresh) by wrapping them.

With ``--grid CASES`` it measures instead what the sheet method's parameters
change: registrations on a 3 x 3 grid over the whole parameter box (corners
and centre, log scale), warm-started from the start point as the search does,
each scored by every criterion and by the accuracy benchmark's scores. Writes
``benchmarks/results/sheet_objective_grid.json`` and ``.md``.

Usage::

    python benchmarks/profile_default.py                       # 4k, 12k, 50k, 250k
    python benchmarks/profile_default.py --sizes A1,D --repeat 3 --components
    python benchmarks/profile_default.py --sizes A1-sub1000000
    python benchmarks/profile_default.py --grid A1,A2,C,D

Writes ``benchmarks/results/profile_default.json`` and ``.md`` (``--out``
changes the stem).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_SIZES = "A1,D,D-sub44000,A1-sub250000"


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children (the search workers):
    what the run cost, less sensitive than wall time to other people's load on a shared machine."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def load_average() -> list[float]:
    """1, 5 and 15 minute load averages."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def build_case(label: str, directory: Path) -> dict:
    """Write the case ``label`` (``A1``, ``D-sub44000``, ``flat-sub1200000``, ...) to ``directory``; its sizes.

    ``flat`` is the held-out flat panel of issue 11 (``inspect_speed.build_flat``):
    subdivided, 291,000 and 1.2 million vertices are the issue's own sizes.
    """
    from bofr_core.synthetic import make_case, subdivided, write_case

    def base_case(name: str):
        if name == "flat":
            from inspect_speed import make_flat_case

            return make_flat_case()
        return make_case(name)

    t0 = time.perf_counter()
    if "-sub" in label:
        base, n = label.split("-sub")
        case = subdivided(base_case(base), int(n))
    else:
        case = base_case(label)
    paths = write_case(case, directory)
    return {"cad": str(paths["cad"]), "scan": str(paths["scan"]), "n_scan": case.scan.n_vertices,
            "n_scan_faces": case.scan.n_faces, "n_cad": case.cad.n_vertices,
            "build_seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------- child
def _wrap_components(acc: dict) -> None:
    """Accumulate the wall time of the sheet registrar's parts into ``acc`` (serial runs only)."""
    from bofr_core.registration import _sheet_model as sm
    from bofr_core.registration import sheet as sh

    def timed(owner, name, key):
        fn = getattr(owner, name)

        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[key] = acc.get(key, 0.0) + time.perf_counter() - t
                acc[key + "_calls"] = acc.get(key + "_calls", 0) + 1
        setattr(owner, name, wrapper)

    timed(sm.SheetModel, "factor", "factorise")
    timed(sm.SheetModel, "step", "solve")
    timed(sm.SheetModel, "state", "state (strains, dihedrals, closest points)")
    timed(sm.SheetModel, "gradient", "gradient")
    timed(sm.SheetModel, "damping_norm", "damping_norm")
    timed(sm.SheetModel, "terms", "terms")
    timed(sm._FaceTracker, "closest", "closest points (inside state)")
    timed(sh.SheetRegistrar, "_fixed", "IRLS refresh (smooth target, weights)")
    if hasattr(sh.SheetRegistrar, "_info"):
        timed(sh.SheetRegistrar, "_info", "info")
    import bofr_core.search._nomad as nm

    timed(nm._criteria, "evaluate", "criteria")


def child(a: argparse.Namespace) -> None:
    """One inspection in this (fresh) process; dumps its profile as JSON to ``a.child_out``."""
    t_imp = time.perf_counter()
    from bofr_core.pipeline import InspectionSettings, run_inspection
    from bofr_core.session import write_outputs

    import_s = time.perf_counter() - t_imp
    components: dict = {}
    workers = a.workers
    if a.components_run:
        _wrap_components(components)
        workers = 1
    stamps: list = []

    def progress(ev) -> None:
        stamps.append((time.perf_counter(), ev.stage))

    settings = InspectionSettings(method=a.method, evals=a.evals, workers=workers)
    la0 = load_average()
    t0 = time.perf_counter()
    insp = run_inspection(a.cad, a.scan, settings, progress=progress)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(insp, Path(tmp) / "out")
    t2 = time.perf_counter()
    evs = insp.search.evaluations
    search = insp.search
    out = {
        "python_start_to_imports_s": t_imp - T_START + import_s,
        "inspection_s": t1 - t0,
        "write_s": t2 - t1,
        "process_s": t2 - T_START,
        "timing": dict(insp.timing),
        "n_scan": insp.scan.n_vertices, "n_cad": insp.cad.n_vertices,
        "n_registration_mesh": insp.work_scan.n_vertices,
        "n_search_mesh": next((len(e.vertices) for e in evs if e.vertices is not None), None),
        "workers": workers, "budget": int(settings.evals), "objectives": list(search.objectives),
        "evaluations": [
            {"index": e.index, "params": e.params, "iterations": e.iterations, "seconds": e.seconds,
             "register_seconds": e.register_seconds, "criteria_seconds": e.criteria_seconds,
             "warm_start_from": e.warm_start_from, "ok": e.ok,
             "objectives": [e.value(search.objectives[0]), e.value(search.objectives[1])],
             "hausdorff": e.hausdorff}
            for e in evs
        ],
        "pareto": list(search.pareto), "selected": insp.selected,
        "cpu_s": cpu_seconds(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_rss_workers_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "load_average_before": la0, "load_average_after": load_average(),
        "components_s": components,
    }
    Path(a.child_out).write_text(json.dumps(out, default=float))


# ---------------------------------------------------------------------- parent
def run_child(case: dict, a: argparse.Namespace, out: Path, components: bool) -> dict:
    cmd = [sys.executable, __file__, "--child-out", str(out), "--cad", case["cad"], "--scan", case["scan"],
           "--method", a.method, "--workers", str(a.workers)]
    if a.evals:
        cmd += ["--evals", str(a.evals)]
    if components:
        cmd += ["--components-run"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    r = json.loads(out.read_text())
    r["wall_s"] = time.perf_counter() - t0
    return r


def summarise(label: str, case: dict, runs: list[dict], comp: dict | None) -> dict:
    walls = [r["wall_s"] for r in runs]
    med = sorted(runs, key=lambda r: r["wall_s"])[len(runs) // 2]
    evs = med["evaluations"]
    tm = med["timing"]
    reg = sum(e["register_seconds"] for e in evs if e["ok"])
    crit = sum(e["criteria_seconds"] for e in evs if e["ok"])
    same = all([e["params"] for e in r["evaluations"]] == [e["params"] for e in evs]
               and [e["objectives"] for e in r["evaluations"]] == [e["objectives"] for e in evs] for r in runs)
    return {
        "size": label, "n_scan": case["n_scan"], "n_scan_faces": case["n_scan_faces"], "n_cad": case["n_cad"],
        "n_registration_mesh": med["n_registration_mesh"], "n_search_mesh": med["n_search_mesh"],
        "wall_s_median": med["wall_s"], "wall_s_runs": walls, "cpu_s": med["cpu_s"],
        "identical_evaluations_across_runs": same,
        "stages_s": {
            "python_start_and_imports": med["python_start_to_imports_s"],
            "read": tm.get("read_s"), "simplify": tm.get("simplify_s"), "align": tm.get("align_s"),
            "prepare": tm.get("prepare_s"), "search": tm.get("search_s"),
            "refine": tm.get("refine_s"),
            "defects": tm.get("defects_s"), "write_outputs": med["write_s"],
        },
        "evaluations": len(evs),
        "registration_s_sum": reg, "criteria_s_sum": crit,
        "iterations_sum": sum(e["iterations"] for e in evs),
        "per_evaluation": [{k: e[k] for k in ("index", "iterations", "register_seconds", "criteria_seconds",
                                              "warm_start_from")} for e in evs],
        "front_size": len(med["pareto"]), "selected": med["selected"],
        "front_span": _span(med),
        "peak_rss_mb": med["peak_rss_mb"], "peak_rss_workers_mb": med["peak_rss_workers_mb"],
        "load_average": [r["load_average_before"] for r in runs],
        "components_serial_s": comp,
    }


def _span(r: dict) -> dict:
    evs = [e for e in r["evaluations"] if e["ok"] and e["index"] in r["pareto"]]
    if not evs:
        return {}
    o = r["objectives"]
    return {name: [min(e["objectives"][k] for e in evs), max(e["objectives"][k] for e in evs)]
            for k, name in enumerate(o)}


def objective_grid(cases: list[str]) -> dict:
    """Every criterion and the accuracy scores on a 3 x 3 parameter grid of the sheet method, per case."""
    import numpy as np
    from accuracy import score

    from bofr_core.align import align_rigid
    from bofr_core.criteria import evaluate
    from bofr_core.measure import identify_defects
    from bofr_core.proximity import SurfaceQuery
    from bofr_core.registration.sheet import BOUNDARY, STIFFNESS, SheetRegistrar
    from bofr_core.simplify import carry_displacement, simplify
    from bofr_core.synthetic import contour_zones, make_case

    out = {}
    for name in cases:
        case = make_case(name)
        cad, scan = case.cad, case.scan
        cq = SurfaceQuery(cad)
        small = simplify(scan, 20_000)
        al = align_rigid(small, cad, cad_query=cq)
        aligned = scan.copy(vertices=al.apply(scan.vertices))
        work = aligned if small is scan else small.copy(vertices=al.apply(small.vertices))
        reg = SheetRegistrar()
        reg.prepare(work, cad, cq)
        zones = contour_zones(case)["zones"]
        start = reg.register({"stiffness": STIFFNESS.initial, "boundary": BOUNDARY.initial})
        rows = []
        for mu in (STIFFNESS.lower, STIFFNESS.initial, STIFFNESS.upper):
            for beta in (BOUNDARY.lower, BOUNDARY.initial, BOUNDARY.upper):
                v = reg.register({"stiffness": mu, "boundary": beta}, initial=start.vertices).vertices
                c = evaluate(work, v, cad, cad_query=cq)
                full = v if work is aligned else carry_displacement(work, v, aligned.vertices)
                cf = evaluate(aligned, full, cad, cad_query=cq)
                defects = identify_defects(scan.copy(vertices=full), cad, cad_query=cq, tolerance=1.0,
                                           vertex_strain=cf.vertex_strain, zones=zones)
                sc = score(case, defects, cf.reg_to_cad)
                rows.append({"stiffness": mu, "boundary": beta, **c.scalars(),
                             "move_from_start_max_mm": float(np.abs(v - start.vertices).max()),
                             **{k: sc[k] for k in ("worst_hole_contour_um", "worst_dent_um", "sae_um", "fit_p95_um")}})
        span = {k: [min(r[k] for r in rows), max(r[k] for r in rows)] for k in rows[0] if k not in (
            "stiffness", "boundary")}
        out[name] = {"rows": rows, "span": span}
        print(f"{name}: fit {1e3 * span['fit'][0]:.3f}-{1e3 * span['fit'][1]:.3f} um, Hausdorff "
              f"{span['hausdorff'][0]:.4f}-{span['hausdorff'][1]:.4f} mm, strain {span['strain'][0]:.2e}-"
              f"{span['strain'][1]:.2e}, hole/contour error {span['worst_hole_contour_um'][0]:.0f}-"
              f"{span['worst_hole_contour_um'][1]:.0f} um", flush=True)
    return out


def grid_markdown(grid: dict, command: str, cpu: str) -> str:
    lines = ["# What the sheet method's parameters change", "",
             f"`{command}` ({cpu}, {time.strftime('%Y-%m-%d')}): registrations on the corners and centre of the "
             "parameter box, warm-started from the start point (stiffness 1e4, boundary 1) as the search does. "
             "Spans over the 9 members; fit and distances in um, Hausdorff in mm.", "",
             "| case | robust fit (um) | Hausdorff (mm) | strain | QoS (%) | fit p95 outside defects (um) | "
             "worst hole/contour error (um) | dent error (um) | largest move from the start (um) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, g in grid.items():
        sp = g["span"]
        lines.append(
            f"| {name} | {1e3 * sp['fit'][0]:.3f}-{1e3 * sp['fit'][1]:.3f} | {sp['hausdorff'][0]:.4f}-"
            f"{sp['hausdorff'][1]:.4f} | {sp['strain'][0]:.2e}-{sp['strain'][1]:.2e} | {sp['qos'][0]:.3f}-"
            f"{sp['qos'][1]:.3f} | {sp['fit_p95_um'][0]:.2f}-{sp['fit_p95_um'][1]:.2f} | "
            f"{sp['worst_hole_contour_um'][0]:.1f}-{sp['worst_hole_contour_um'][1]:.1f} | "
            f"{sp['worst_dent_um'][0]:.1f}-{sp['worst_dent_um'][1]:.1f} | "
            f"{1e3 * sp['move_from_start_max_mm'][1]:.1f} |")
    lines += ["", "Per member (stiffness, boundary: robust fit um / Hausdorff mm / strain / hole-contour error um):",
              ""]
    for name, g in grid.items():
        lines.append(f"- {name}: " + "; ".join(
            f"({r['stiffness']:.0e}, {r['boundary']:g}): {1e3 * r['fit']:.3f} / {r['hausdorff']:.4f} / "
            f"{r['strain']:.2e} / {r['worst_hole_contour_um']:.1f}" for r in g["rows"]))
    return "\n".join(lines) + "\n"


def _load1(row: dict) -> str:
    """The 1-minute load average at the start of the median row's first run."""
    la = row.get("load_average") or []
    return f"{la[0][0]:.2f}" if la and la[0] else "-"


def markdown(result: dict) -> str:
    lines = [
        "# Default inspection: time and memory against scan size",
        "",
        f"`{result['command']}` on {result['cpu']} ({result['cpus']} cores, shared: load average at each run's "
        f"start listed), {result['date']}. Method `{result['method']}`, budget "
        f"{result['rows'][0]['evaluations'] if result['rows'] else '-'}; median of {result['repeat']} run(s), "
        "each a fresh process (Python start-up included).",
        "",
        "| scan vertices | searched on / refined on | wall s | CPU s | start+imports | read | simplify | align | prepare | search "
        "| refine | defects | write | evals (iterations) | registrations s (sum) | criteria s (sum) | peak RSS MB "
        "(worker) | load |",
        "|" + "---|" * 18,
    ]
    for r in result["rows"]:
        s = r["stages_s"]

        def f(k):
            v = s.get(k)
            return "-" if v is None else f"{v:.2f}"
        lines.append(
            f"| {r['n_scan']:,} | {r['n_search_mesh'] or 0:,} / {r['n_registration_mesh']:,} | "
            f"**{r['wall_s_median']:.1f}** | {r.get('cpu_s', float('nan')):.1f} | "
            f"{f('python_start_and_imports')} | {f('read')} | {f('simplify')} | {f('align')} | {f('prepare')} | "
            f"{f('search')} | {f('refine')} | {f('defects')} | {f('write_outputs')} | {r['evaluations']} "
            f"({r['iterations_sum']}) | {r['registration_s_sum']:.1f} | {r['criteria_s_sum']:.1f} | "
            f"{r['peak_rss_mb']:.0f} ({r['peak_rss_workers_mb']:.0f}) | {_load1(r)} |")
    lines.append("")
    for r in result["rows"]:
        c = r.get("components_serial_s")
        if not c:
            continue
        lines.append(f"Serial run on {r['n_scan']:,} vertices (one process), registrar parts, s "
                     f"(calls): " + ", ".join(f"{k} {v:.2f} ({c.get(k + '_calls', 0)})" for k, v in c.items()
                                              if not k.endswith("_calls")))
        lines.append("")
    lines.append("Per evaluation (iterations / registration s / criteria s), median run:")
    lines.append("")
    for r in result["rows"]:
        pe = ", ".join(f"{e['iterations']}/{e['register_seconds']:.2f}/{e['criteria_seconds']:.2f}"
                       for e in r["per_evaluation"])
        lines.append(f"- {r['n_scan']:,}: {pe}")
    lines.append("")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    """Wall time and peak RSS against scan vertices, log-log (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(result["rows"], key=lambda r: r["n_scan"])
    n = [r["n_scan"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    ax.loglog(n, [r["wall_s_median"] for r in rows], "o-", label="wall time (s)")
    ax.loglog(n, [r["peak_rss_mb"] / 1024 for r in rows], "s--", label="peak RSS (GB)")
    ax.set_xlabel("scan vertices")
    ax.set_title(f"bofr inspect, method {result['method']} ({result['cpu']}, {result['date']})", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    from _common import byte_compile, child_or_args

    ap = argparse.ArgumentParser(description="profile of the default inspection against scan size")
    ap.add_argument("--sizes", default=DEFAULT_SIZES)
    ap.add_argument("--method", default="sheet")
    ap.add_argument("--evals", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--components", action="store_true", help="one extra serial run timing the registrar's parts")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "profile_default"))
    ap.add_argument("--grid", help="cases for the sheet method's parameter grid (instead of the profile)")
    ap.add_argument("--plot", action="store_true", help="also draw time and memory against size (PNG)")
    ap.add_argument("--components-run", action="store_true", help=argparse.SUPPRESS)
    a = child_or_args(ap, child, "--cad", "--scan")
    if a is None:
        return
    cpu = cpu_model()
    print(f"CPU: {cpu}, {os.cpu_count()} cores; load average {load_average()}", flush=True)
    byte_compile(ROOT)   # the fresh processes then start as an installed copy does
    if a.grid:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        grid = objective_grid([c.strip() for c in a.grid.split(",") if c.strip()])
        command = "python benchmarks/profile_default.py " + " ".join(sys.argv[1:])
        res = ROOT / "benchmarks" / "results"
        (res / "sheet_objective_grid.json").write_text(json.dumps({"command": command, "cpu": cpu, "cases": grid},
                                                                  indent=1, default=float) + "\n")
        md = grid_markdown(grid, command, cpu)
        (res / "sheet_objective_grid.md").write_text(md)
        print(md)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label in [s.strip() for s in a.sizes.split(",") if s.strip()]:
            case = build_case(label, Path(tmp) / label)
            print(f"{label}: {case['n_scan']:,} scan / {case['n_cad']:,} CAD vertices "
                  f"(built in {case['build_seconds']:.1f} s)", flush=True)
            runs = []
            for k in range(max(1, a.repeat)):
                r = run_child(case, a, Path(tmp) / f"{label}-{k}.json", components=False)
                runs.append(r)
                print(f"  run {k + 1}: {r['wall_s']:.1f} s wall (inspection {r['inspection_s']:.1f} s), "
                      f"peak RSS {r['peak_rss_mb']:.0f} MB, load {r['load_average_before']}", flush=True)
            comp = None
            if a.components:
                c = run_child(case, a, Path(tmp) / f"{label}-components.json", components=True)
                comp = c["components_s"]
                comp["serial_search_s"] = c["timing"].get("search_s")
            rows.append(summarise(label, case, runs, comp))
            for p in Path(tmp, label).iterdir():
                p.unlink()
    result = {
        "command": "python benchmarks/profile_default.py " + " ".join(sys.argv[1:]),
        "cpu": cpu, "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
        "method": a.method, "repeat": a.repeat, "workers": a.workers, "rows": rows,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    md = markdown(result)
    out.with_suffix(".md").write_text(md)
    print(md)
    if a.plot:
        plot(result, out.with_suffix(".png"))


if __name__ == "__main__":
    main()
