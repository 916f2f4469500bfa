"""Speed of a whole inspection, with its breakdown, and A/B variants
==================================================================

Runs ``bofr inspect``'s pipeline (the method's default budget, or ``--evals``)
on a virtual case (``--case A1``: 4,026 scan / 1,134 CAD vertices; ``D``:
11,048 / 2,878; ``CASE-subN``: the case's scan subdivided to about N
vertices; ``flat``: the issue's held-out flat panel, 4,968 / 1,601, see
:func:`build_flat`) end to end -- reading, alignment, search, refinement, defects,
writing the outputs -- each run in a fresh process (Python start-up
included, from byte-compiled code as an installed copy runs: each variant's
tree is compiled first), and prints the wall time and where it went.

This machine is shared and its speed drifts, so variants are compared in
one run, interleaved (repeat 1: A, B, ...; repeat 2: A, B, ...), as medians
of ``--repeat`` runs, with the load average at the start of each run and
the CPU model. ``--variants`` (comma separated):

* ``current``: the code as it is;
* ``head``: the last commit (``git archive HEAD`` into a temporary folder:
  the peer that says what the uncommitted changes bought, on this machine);
* ``no-c2f``: the current code with the sheet method searching on the full
  registration mesh (no coarse-to-fine);
* ``budget20``: the current code with 20 evaluations;
* ``damping1``: the current code with the sheet registrar's old initial
  damping (1.0);
* ``workers1``: one process (no parallel blocks);
* ``path:DIR``: the code in the folder DIR (one holding ``bofr_core``),
  e.g. a copy of the tree with one's own files as they were before a change.

Usage::

    python benchmarks/inspect_speed.py --method sheet --case A1 --repeat 5
    python benchmarks/inspect_speed.py --case D --variants current,head --repeat 3
    python benchmarks/inspect_speed.py --method bofr2 --repeat 5   # issue 3 target: <= 15 s
    python benchmarks/inspect_speed.py --method bofr2 --evals 50 --case flat --variants current,head --repeat 3

Every run of a variant must give identical evaluations. Writes
``benchmarks/results/inspect_speed_<method>_<case>.json`` (``_ab`` added
when several variants ran).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

VARIANTS = ("current", "head", "no-c2f", "budget20", "damping1", "workers1")


def _apply_variant(variant: str, a: argparse.Namespace) -> None:
    """Monkeypatch the imported code for ``variant`` (the child's only global change)."""
    import dataclasses

    from bofr_core.registration import methods

    if variant == "no-c2f":
        methods.METHODS["sheet"] = dataclasses.replace(methods.METHODS["sheet"], search_triangles=None)
    elif variant == "budget20":
        a.evals = 20
    elif variant == "damping1":
        from bofr_core.registration.sheet import SheetRegistrar

        m = methods.METHODS["sheet"]
        methods.METHODS["sheet"] = dataclasses.replace(m, factory=lambda w: SheetRegistrar(initial_damping=1.0))
    elif variant == "workers1":
        a.workers = 1


def child(a: argparse.Namespace) -> None:
    """One inspection in this fresh process; its timings as JSON in ``a.child_out``."""
    load0 = os.getloadavg()
    sys.path.insert(0, a.code_root)
    t_imp = time.perf_counter()
    from bofr_core.pipeline import InspectionSettings, run_inspection

    try:
        from bofr_core.session import write_outputs
    except ImportError:  # older trees kept it in the pipeline
        from bofr_core.pipeline import write_outputs
    import_s = time.perf_counter() - t_imp
    if a.variant != "head" and not a.variant.startswith("path:"):
        _apply_variant(a.variant, a)
    from profile_default import cpu_seconds

    t0 = time.perf_counter()
    insp = run_inspection(a.cad, a.scan, InspectionSettings(method=a.method, evals=a.evals, workers=a.workers))
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(insp, Path(tmp) / "out")
    t2 = time.perf_counter()
    ev = insp.search.evaluations
    Path(a.child_out).write_text(json.dumps({
        "process_s": t2 - T_START, "start_and_imports_s": t_imp - T_START + import_s,
        "inspection_s": t1 - t0, "write_s": t2 - t1, "timing": insp.timing,
        "evaluations": len(ev), "n_scan": insp.scan.n_vertices, "n_cad": insp.cad.n_vertices,
        "registrations_s_sum": sum(e.register_seconds for e in ev if e.ok),
        "criteria_s_sum": sum(e.criteria_seconds for e in ev if e.ok),
        "iterations_sum": sum(e.iterations for e in ev),
        "selected": insp.selected, "params": ev[insp.selected].params, "pareto": len(insp.search.pareto),
        "load_average": list(load0), "cpu_s": cpu_seconds(),
        "fingerprint": [(e.params, e.hausdorff, e.strain) for e in ev],
    }, default=float))


# The held-out flat panel of issue 11 (4,967 / 1,601 vertices there): not one of
# the synthetic cases, so it is built here from the flat design ``R`` (the A
# panel's 480 x 350 mm outline, 18 mm of sag between supports at 20 % and 80 %,
# its own holes, zones and dents; no scan conditions) with these vertex targets,
# which give 4,968 scan / 1,601 CAD vertices (the nearest the mesher reaches).
FLAT_TARGETS = (4969, 1605)


def make_flat_case():
    """The held-out flat panel (:data:`FLAT_TARGETS`) as a :class:`bofr_core.synthetic.Case`."""
    import dataclasses

    from bofr_core.synthetic import assembly
    from bofr_core.synthetic.conditions import ScanConditions

    get_design, resolve_case = assembly.get_design, assembly.resolve_case
    ns, nc = FLAT_TARGETS
    assembly.get_design = lambda n: (dataclasses.replace(get_design("R"), name="flat", n_scan=ns, n_cad=nc)
                                     if n == "flat" else get_design(n))
    assembly.resolve_case = lambda n: ("flat", ScanConditions()) if n == "flat" else resolve_case(n)
    try:
        return assembly.make_case("flat")
    finally:
        assembly.get_design, assembly.resolve_case = get_design, resolve_case


def build_flat(directory: Path) -> dict:
    """Write the held-out flat panel (:func:`make_flat_case`) to ``directory``; its sizes."""
    from bofr_core.synthetic import write_case

    case = make_flat_case()
    paths = write_case(case, directory)
    return {"cad": str(paths["cad"]), "scan": str(paths["scan"]), "n_scan": case.scan.n_vertices,
            "n_scan_faces": case.scan.n_faces, "n_cad": case.cad.n_vertices}


def _head_tree(tmp: Path) -> Path:
    """The last commit's tree, unpacked read-only from git into ``tmp/head``."""
    dest = tmp / "head"
    dest.mkdir()
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", "HEAD", "bofr_core"], check=True,
                          capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    return dest


def main() -> None:
    from _common import byte_compile, child_or_args
    from profile_default import build_case, cpu_model

    ap = argparse.ArgumentParser(description="whole-inspection wall time, breakdown and A/B variants")
    ap.add_argument("--method", default="sheet")
    ap.add_argument("--case", default="A1")
    ap.add_argument("--evals", type=int, default=None, help="budget (default: the method's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1, help="runs per variant; the figure is their median")
    ap.add_argument("--variants", default="current")
    a = child_or_args(ap, child, "--variant", "--code-root", "--cad", "--scan")
    if a is None:
        return
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS and not v.startswith("path:")]
    if bad:
        ap.error(f"unknown variant(s) {bad}: choose from {', '.join(VARIANTS)}")
    cpu = cpu_model()
    print(f"CPU: {cpu}, {os.cpu_count()} cores; load average {[round(x, 2) for x in os.getloadavg()]}", flush=True)
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        case = build_flat(Path(tmp) / "case") if a.case == "flat" else build_case(a.case, Path(tmp) / "case")
        roots = {v: str(ROOT) for v in variants}
        if "head" in variants:
            roots["head"] = str(_head_tree(Path(tmp)))
        for v in variants:
            if v.startswith("path:"):
                roots[v] = str(Path(v[5:]).resolve())
        for root in sorted(set(roots.values())):
            byte_compile(Path(root))
        for k in range(max(1, a.repeat)):
            for v in variants:
                out = Path(tmp) / f"variant{variants.index(v)}-{k}.json"
                cmd = [sys.executable, __file__, "--child-out", str(out), "--variant", v, "--code-root", roots[v],
                       "--cad", case["cad"], "--scan", case["scan"], "--method", a.method,
                       "--workers", str(a.workers)]
                if a.evals:
                    cmd += ["--evals", str(a.evals)]
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True, cwd=tmp)
                r = json.loads(out.read_text())
                r["wall_s"] = time.perf_counter() - t0
                runs[v].append(r)
                print(f"  repeat {k + 1} {v[:24]:9s}: {r['wall_s']:6.2f} s wall, {r['cpu_s']:5.1f} s CPU "
                      f"({r['evaluations']} evaluations, "
                      f"{r['iterations_sum']} iterations), load {[round(x, 2) for x in r['load_average']]}",
                      flush=True)
    result = {
        "command": "python benchmarks/inspect_speed.py " + " ".join(sys.argv[1:]),
        "cpu": cpu, "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
        "case": a.case, "method": a.method, "workers": a.workers, "repeat": a.repeat,
        "n_scan": case["n_scan"], "n_cad": case["n_cad"], "variants": {},
    }
    for v, rs in runs.items():
        walls = sorted(r["wall_s"] for r in rs)
        med = sorted(rs, key=lambda r: r["wall_s"])[len(rs) // 2]
        result["variants"][v] = {
            "wall_s_median": med["wall_s"], "wall_s_runs": [r["wall_s"] for r in rs],
            "cpu_s_median": sorted(r["cpu_s"] for r in rs)[len(rs) // 2],
            "identical_results_across_runs": all(r["fingerprint"] == rs[0]["fingerprint"] for r in rs),
            "load_averages": [r["load_average"] for r in rs],
            "evaluations": med["evaluations"], "iterations_sum": med["iterations_sum"],
            "selected": med["selected"], "params": med["params"], "pareto": med["pareto"],
            "breakdown_s": {"start_and_imports": med["start_and_imports_s"], **med["timing"],
                            "write": med["write_s"], "registrations_sum": med["registrations_s_sum"],
                            "criteria_sum": med["criteria_s_sum"]},
        }
        print(f"{v:9s}: median {med['wall_s']:.2f} s (runs {', '.join(f'{w:.2f}' for w in walls)}; CPU "
              f"{result['variants'][v]['cpu_s_median']:.1f} s), "
              f"selected {med['selected']} {med['params']}")
    if len(variants) > 1 and "current" in variants:
        base = result["variants"]["current"]["wall_s_median"]
        for v in variants:
            if v != "current":
                ratio = result["variants"][v]["wall_s_median"] / base
                result["variants"][v]["ratio_to_current"] = ratio
                same = runs[v][0]["fingerprint"] == runs["current"][0]["fingerprint"]
                result["variants"][v]["same_evaluations_as_current"] = same
                print(f"  {v} / current: {ratio:.2f}x (same run, interleaved); "
                      f"{'same' if same else 'different'} evaluations")
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    name = f"inspect_speed_{a.method}_{a.case}" + ("_ab" if len(variants) > 1 else "")
    (res / f"{name}.json").write_text(json.dumps(result, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
