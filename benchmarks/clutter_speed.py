"""Clutter no slower than the clean scan (issue 10)
=================================================

Issue 10: clutter must not change the answer on the part by more than noise
(30 um) nor make the run slower than the clean case. This benchmark builds
pairs of scans of one part -- with a table around it and a tab touching its
edge (``R3`` against ``R1``; held-out variants of B, D and S2 with
``--clutter table,touching`` or ``touching``; S1 with bars and a table) and the
same part's clean scan, with :mod:`bofr_core.synthetic` as
``benchmarks/held_out.py`` builds them -- and runs each as ``bofr inspect``
does (``run_inspection`` with the default method and budget, then
``write_outputs``), every run in a fresh child process, interleaved (repeat 1:
clean, clutter, ...; repeat 2: ...), ``--repeat`` times.

Per pair it reports the median wall time of the clean and the clutter runs,
their ratio (and the ratio of the isolation-and-alignment stage,
``timing["align_s"]``), whether every clutter vertex was left out and no part
vertex, and the answer on the part against the clean scan's: the largest
difference of an estimated defect amplitude (holes, contour zones, dents) and
the p95 / max difference of a registered part vertex, um
(:func:`accuracy.compare`), and per stage of ``insp.timing`` the median
clutter minus clean time: on a shared machine the search and the
registration move by +-0.4 s between runs, the isolation and alignment
stage (``align_s``) by a few hundredths, so that is the figure to compare.

``--code current,DIR`` runs the children on other trees too (``current``: this
one; ``DIR``: a folder holding ``bofr_core``, e.g. a copy of the tree before a
change), interleaved; ratios are per tree.

Usage::

    python benchmarks/clutter_speed.py --repeat 3
    python benchmarks/clutter_speed.py --pairs R3,D.s3 --repeat 5 --code current,/tmp/old_tree

Writes ``benchmarks/results/clutter_speed.json`` and ``clutter_speed.md``
(``--out`` changes the stem) with the command, the CPU model and the load
average around every run.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

T_START = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CLUTTER_UM = 30.0  # issue 10: the clutter case within 30 um of the clutter-free one

def _pairs() -> list[tuple[str, dict, dict]]:
    """(pair id, clutter variant, clean variant), as ``held_out._v`` describes them (built here, not at
    import: held_out imports bofr_core from this tree, which a child running another tree must not)."""
    from held_out import _v

    return [
        ("R3", _v("R3", "R3", 0), _v("R1", "R1", 0)),
        ("D.s3", _v("D.s3.table+touching", "D", 3, clutter="table,touching"), _v("D.s3", "D", 3, kind="clean")),
        ("B.s2", _v("B.s2.table+touching", "B", 2, clutter="table,touching"), _v("B.s2", "B", 2, kind="clean")),
        ("S2.s2.pose", _v("S2.s2.pose.touching", "S2", 2, pose=True, clutter="touching"),
         _v("S2.s2.pose", "S2", 2, pose=True)),
        ("S1.s1", _v("S1.s1.bars+table", "S1", 1, clutter="bars,table"), _v("S1.s1", "S1", 1)),
        # held_out.py's own twins
        ("R3.s2.pose", _v("R3.s2.pose.table+touching", "R3", 2, pose=True), _v("R1.s2.pose", "R1", 2, pose=True)),
        ("R2.s1", _v("R2.s1.bars", "R2", 1), _v("R1.s1", "R1", 1)),
    ]


def child(a: argparse.Namespace) -> None:
    """One inspection in this fresh process, as ``bofr inspect`` runs it; what it found in ``a.child_out``."""
    load0 = os.getloadavg()
    sys.path.insert(0, a.code_root)
    from bofr_core.pipeline import InspectionSettings, run_inspection
    from bofr_core.session import write_outputs

    zones = json.loads(Path(a.zones).read_text())["zones"]
    t0 = time.perf_counter()
    insp = run_inspection(a.cad, a.scan, InspectionSettings(tolerance=float(a.tol), workers=int(a.workers),
                                                             zones=zones))
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(insp, Path(tmp) / "out")
    t2 = time.perf_counter()
    iso = getattr(insp, "isolation", None)
    part_index = list(range(insp.scan.n_vertices)) if iso is None else iso.part_index.tolist()
    al = insp.alignment
    with open(a.child_out, "wb") as f:
        pickle.dump({"process_s": t2 - T_START, "inspection_s": t1 - t0, "write_s": t2 - t1,
                     "timing": dict(insp.timing), "load_average": list(load0), "defects": insp.defects,
                     "reg_to_cad": insp.criteria.reg_to_cad, "part_index": part_index,
                     "registered": insp.registered.vertices, "transform": al.transform,
                     "alignment": {"ambiguous": al.ambiguous, "chosen_by": [h.get("chosen_by") for h in al.hypotheses
                                                                            if h.get("chosen")]},
                     "evaluations": len(insp.search.evaluations), "selected": insp.selected}, f)


def _children_cpu() -> float:
    """CPU seconds (user + system) of the finished children and their own children: steadier than the wall
    time on a shared machine (another job's load stretches the wall time, not the CPU time)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def _summary(pid: str, tree: str, clutter_case: Any, runs: dict[str, list[dict]], scores: dict[str, dict],
             vs: dict) -> dict:
    c, k = runs["clutter"], runs["clean"]
    wall = {r: _median([x["wall_s"] for x in runs[r]]) for r in ("clean", "clutter")}
    align = {r: _median([x["timing"]["align_s"] for x in runs[r]]) for r in ("clean", "clutter")}
    truth = clutter_case.clutter_mask()
    kept = set(c[0]["part_index"])
    wrongly = sum(1 for i in range(len(truth)) if not truth[i] and i not in kept)
    clutter_kept = sum(1 for i in range(len(truth)) if truth[i] and i in kept)
    return {"pair": pid, "tree": tree, "clean_wall_s": wall["clean"], "clutter_wall_s": wall["clutter"],
            "ratio": wall["clutter"] / wall["clean"],
            "ratio_inspection": _median([x["inspection_s"] for x in c]) / _median([x["inspection_s"] for x in k]),
            "clean_cpu_s": _median([x["cpu_s"] for x in k]), "clutter_cpu_s": _median([x["cpu_s"] for x in c]),
            "ratio_cpu": _median([x["cpu_s"] for x in c]) / _median([x["cpu_s"] for x in k]),
            "clean_align_s": align["clean"], "clutter_align_s": align["clutter"],
            "stage_difference_s": _stage_difference(runs),
            "wall_s_runs": {r: [x["wall_s"] for x in runs[r]] for r in runs},
            "excluded": len(truth) - len(kept), "clutter_vertices": int(truth.sum()), "excluded_wrongly": wrongly,
            "clutter_kept": clutter_kept, "versus_clean": vs,
            "worst_hole_contour_um": {r: scores[r]["worst_hole_contour_um"] for r in scores},
            "worst_dent_um": {r: scores[r]["worst_dent_um"] for r in scores},
            "alignment": {r: runs[r][0]["alignment"] for r in runs},
            "deterministic": all(_same(x, runs[r][0]) for r in runs for x in runs[r])}


def _stage_difference(runs: dict[str, list[dict]]) -> dict[str, float]:
    """Median clutter minus median clean time per stage of ``insp.timing`` (plus ``write_s``, the outputs,
    and ``outside_s``, the child's time outside the inspection and the outputs: mostly imports), s."""
    def med(role: str, key: str) -> float:
        return _median([x["timing"].get(key, x.get(key, 0.0)) for x in runs[role]])

    keys = [k for k in runs["clean"][0]["timing"] if k.endswith("_s") and k != "total_s"] + ["write_s"]
    out = {k: med("clutter", k) - med("clean", k) for k in keys}
    out["outside_s"] = (_median([x["process_s"] - x["inspection_s"] - x["write_s"] for x in runs["clutter"]])
                        - _median([x["process_s"] - x["inspection_s"] - x["write_s"] for x in runs["clean"]]))
    return out


def _same(a: dict, b: dict) -> bool:
    import numpy as np

    return bool(np.array_equal(a["registered"], b["registered"]) and np.array_equal(a["transform"], b["transform"]))


def _md(doc: dict) -> str:
    rows = doc["rows"]
    lines = [f"Command: `{doc['command']}`", "", f"CPU: {doc['cpu']}", "", f"uptime at start: `{doc['uptime_start']}`",
             "", f"uptime at end: `{doc['uptime_end']}`", "",
             "Each run a fresh process running `run_inspection` (default method and budget) and `write_outputs`, "
             f"clean and clutter interleaved, {doc['repeat']} repeats; medians of the process wall times and of "
             "the CPU times (user + system, the search's worker processes included). "
             "Differences against the same part's clean scan, um.", "",
             "| pair | tree | clean (s) | clutter (s) | ratio | inspection ratio | CPU clean / clutter (s) | CPU ratio "
             "| align stage clean / clutter (s) | left out (wrongly / clutter kept) | max defect difference "
             "| vertex difference p95 / max | deterministic |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = r["versus_clean"]
        lines.append(f"| {r['pair']} | {r['tree']} | {r['clean_wall_s']:.2f} | {r['clutter_wall_s']:.2f} | "
                     f"{r['ratio']:.3f} | {r['ratio_inspection']:.3f} | "
                     f"{r['clean_cpu_s']:.2f} / {r['clutter_cpu_s']:.2f} | "
                     f"{r['ratio_cpu']:.3f} | {r['clean_align_s']:.2f} / "
                     f"{r['clutter_align_s']:.2f} | {r['excluded']} ({r['excluded_wrongly']} / {r['clutter_kept']}) | "
                     f"{v['max_eda_difference_um']:.2g} | {v['p95_vertex_difference_um']:.2g} / "
                     f"{v['max_vertex_difference_um']:.2g} | {'yes' if r['deterministic'] else 'NO'} |")
    lines += ["", "Per stage, median clutter minus median clean (s; `align_s` is the isolation and the alignment, "
              "`simplify_s` the simplification, `outside_s` the child process outside the inspection and the outputs):", ""]
    lines += [f"- {r['pair']} {r['tree']}: " + ", ".join(f"{k} {v:+.3f}" for k, v in r["stage_difference_s"].items())
              for r in rows]
    lines += ["", "Runs (s): " + "; ".join(f"{r['pair']} {r['tree']}: clean {r['wall_s_runs']['clean']}, clutter "
                                           f"{r['wall_s_runs']['clutter']}" for r in rows)]
    return "\n".join(lines) + "\n"


def main() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _common import byte_compile, child_or_args

    ap = argparse.ArgumentParser(description="clutter no slower than the clean scan: interleaved wall times")
    ap.add_argument("--pairs", default=None,
                    help="comma-separated pair ids (default: all: R3,D.s3,B.s2,S2.s2.pose,S1.s1)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each scan; the figure is their median")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--code", default="current", help="the trees to run, comma separated: 'current' (this one) or "
                    "folders holding bofr_core (e.g. a copy of the tree before a change)")
    ap.add_argument("--out", default=str(RESULTS / "clutter_speed"), help="output path stem (.json and .md)")
    a = child_or_args(ap, child, "--code-root", "--cad", "--scan", "--zones", "--tol")
    if a is None:
        return
    import numpy as np

    from accuracy import TOL, compare, score
    from held_out import build, uptime
    from profile_default import cpu_model

    pairs = _pairs()
    want = None if a.pairs is None else a.pairs.split(",")
    unknown = set(want or ()) - {p[0] for p in pairs}
    if unknown:
        raise SystemExit(f"unknown pairs: {', '.join(sorted(unknown))}; choose from {', '.join(p[0] for p in pairs)}")
    pairs = [p for p in pairs if want is None or p[0] in want]
    trees = {t if t == "current" else Path(t).name: str(ROOT if t == "current" else Path(t).resolve())
             for t in a.code.split(",") if t}
    for root in sorted(set(trees.values())):
        byte_compile(Path(root))   # its fresh processes then start as an installed copy does
    cpu = cpu_model()
    start = uptime()
    print(f"CPU: {cpu}, {os.cpu_count()} cores\n{start}", flush=True)
    rows = []
    doc = {"command": "python benchmarks/clutter_speed.py " + " ".join(sys.argv[1:]), "cpu": cpu, "uptime_start": start,
           "uptime_end": None, "repeat": a.repeat, "target_um": CLUTTER_UM, "rows": rows}
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for pid, vc, vk in pairs:
            cases = {}
            files = {}
            for role, v in (("clutter", vc), ("clean", vk)):
                cases[role], files[role], _ = build(v, Path(tmp))
            runs = {t: {"clean": [], "clutter": []} for t in trees}
            for rep in range(max(1, a.repeat)):
                for t, root in trees.items():
                    for role in ("clean", "clutter"):
                        out = Path(tmp) / f"{pid}-{t}-{role}-{rep}.pkl"
                        f = files[role]
                        cmd = [sys.executable, __file__, "--child-out", str(out), "--code-root", root, "--cad",
                               str(f["cad"]), "--scan", str(f["scan"]), "--zones", str(f["zones"]), "--tol", str(TOL),
                               "--workers", str(a.workers)]
                        t0, c0 = time.perf_counter(), _children_cpu()
                        subprocess.run(cmd, check=True, cwd=tmp)
                        r = pickle.loads(out.read_bytes())
                        r["wall_s"], r["cpu_s"] = time.perf_counter() - t0, _children_cpu() - c0
                        runs[t][role].append(r)
                        print(f"  {pid} repeat {rep + 1} {t} {role:7s}: {r['wall_s']:6.2f} s, CPU {r['cpu_s']:6.2f} s "
                              f"(align stage "
                              f"{r['timing']['align_s']:.2f} s), load {[round(x, 2) for x in r['load_average']]}",
                              flush=True)
            for t in trees:
                scores, full = {}, {}
                for role in ("clean", "clutter"):
                    r = runs[t][role][0]
                    case = cases[role]
                    scores[role] = score(case, r["defects"], r["reg_to_cad"], np.asarray(r["part_index"]))
                    reg = np.full((case.scan.n_vertices, 3), np.nan)
                    reg[np.asarray(r["part_index"])] = r["registered"]
                    full[role] = reg
                    scores[role].update(case=(vc if role == "clutter" else vk)["id"],
                                        seconds=_median([x["wall_s"] for x in runs[t][role]]))
                vs = compare(cases["clutter"], scores["clutter"], full["clutter"], scores["clean"], full["clean"])
                row = _summary(pid, t, cases["clutter"], runs[t], scores, vs)
                rows.append(row)
                print(f"{pid:12s} {t:10s} clean {row['clean_wall_s']:6.2f} s  clutter {row['clutter_wall_s']:6.2f} s  "
                      f"ratio {row['ratio']:.3f} (CPU {row['ratio_cpu']:.3f})  "
                      f"defects {vs['max_eda_difference_um']:.2g} um  vertices p95/max "
                      f"{vs['p95_vertex_difference_um']:.2g}/{vs['max_vertex_difference_um']:.2g} um  excluded "
                      f"{row['excluded']} (wrongly {row['excluded_wrongly']}, clutter kept {row['clutter_kept']})",
                      flush=True)
            stem.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
            stem.with_suffix(".md").write_text(_md(doc))
    doc["uptime_end"] = uptime()
    print(doc["uptime_end"])
    stem.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    stem.with_suffix(".md").write_text(_md(doc))
    print(_md(doc))


if __name__ == "__main__":
    main()
