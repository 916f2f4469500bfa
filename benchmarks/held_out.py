"""Held-out check of issue 10: scans the default method was not tuned on
=====================================================================

The project tuned the default inspection on the ``bofr synth`` cases at seed 0
(A1-A3, B, C, D, R1-R5, S1, S2; :mod:`accuracy`). This benchmark builds
variants of them that differ from the tuned ones -- other noise seeds, a random
scanner pose, other occlusion counts, uneven density on the doubly curved
skins, clutter on S1/S2/B/D, point-cloud output of S1 and of R-type scans, and
(through the design, see below) another sag amplitude or surface radius --
runs the default inspection on each (``run_inspection`` with the default
method and budget, as ``bofr inspect`` does) and scores it with
:func:`accuracy.score` against the known truth.

Targets (issue 10, "Done when"): worst hole/contour error <= 100 um and dent
error <= 100 um on every real-scan kind, within 7.5 s per 1,000 scan
vertices; the clean held-out cases (A1-D variants without scan conditions)
stay at <= 25 um worst hole/contour error; every defect must be measured (a
hole the inspection did not find, NaN, is a miss: :func:`accuracy.score`'s
``max`` would skip it unless it came first). Pairs of variants scanned from one
part are also compared (:func:`accuracy.compare`): a point cloud within 10 um
of its mesh twin, clutter within 30 um of the clutter-free twin and no slower.

Design variants (``design`` in :data:`VARIANTS`: another sag or surface
radius) are not a public option of :mod:`bofr_core.synthetic`; they are built
by handing :func:`bofr_core.synthetic.assembly.make_case` a modified copy of
the design (``dataclasses.replace`` of ``get_design``'s answer, substituted in
the assembly module for the duration of one ``make_case`` call). Nothing in
``bofr_core`` is edited; the rows are marked ``design override``.

Usage::

    nice -n 10 python benchmarks/held_out.py --repeats 3      # every variant (~12 min on 2 shared cores)
    nice -n 10 python benchmarks/held_out.py --variants A1.s1,S1.s1 --out /tmp/held_out_try
    python benchmarks/held_out.py --list

Writes ``benchmarks/results/held_out.json`` and ``held_out.md`` (after every
variant, so an interrupted run keeps what it measured) with the command, the
CPU model and the load average around each run.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bofr_core.files import atomic_write_text, to_json  # noqa: E402
from bofr_core.pipeline import InspectionSettings, run_inspection  # noqa: E402
from bofr_core.proximity import SurfaceQuery  # noqa: E402
from bofr_core.session import result_dict  # noqa: E402
from bofr_core.synthetic import make_case, write_case  # noqa: E402
from bofr_core.synthetic.conditions import conditions_from_options, resolve_case  # noqa: E402

from _common import score_line  # noqa: E402
from accuracy import TOL, compare, score  # noqa: E402
from profile_default import cpu_model  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
CLEAN_UM = 25.0  # clean held-out cases: worst hole/contour error
REAL_UM = 100.0  # every real-scan kind: worst hole/contour and dent error
S_PER_KVERT = 7.5  # wall seconds per 1,000 scan vertices
POINTS_UM = 10.0  # point cloud vs its mesh twin: largest estimated-amplitude difference
CLUTTER_UM = 30.0  # clutter vs the clutter-free twin


def _v(vid: str, case: str, seed: int, *, pose: bool = False, kind: str = "real", pair: Optional[str] = None,
       design: Optional[dict] = None, **cond: Any) -> dict:
    """One variant: the case, seed, pose, scan-condition overrides (``clutter``, ``occlusions``, ``uneven``,
    ``points`` as :func:`conditions_from_options` takes them), design override, kind and twin."""
    return dict(id=vid, case=case, seed=seed, pose=pose, kind=kind, pair=pair, design=design, conditions=cond)


# Ordered so that each twin runs before the variant compared with it.
VARIANTS: list[dict] = [
    # clean held-out cases (the paper's designs, other noise seeds, some with a scanner pose)
    _v("A1.s1", "A1", 1, kind="clean"),
    _v("A2.s2.pose", "A2", 2, pose=True, kind="clean"),
    _v("A3.s3", "A3", 3, kind="clean"),
    _v("B.s2", "B", 2, kind="clean"),
    _v("C.s1.pose", "C", 1, pose=True, kind="clean"),
    _v("D.s3", "D", 3, kind="clean"),
    # clutter on B and D (otherwise clean parts), against their clean twins
    _v("B.s2.bars", "B", 2, clutter="bars", pair="B.s2"),
    _v("D.s3.table+touching", "D", 3, clutter="table,touching", pair="D.s3"),
    # the flat R part with its 18 mm sag: seeds, pose, other occlusion counts, clutter, point clouds
    _v("R1.s1", "R1", 1),
    _v("R1.s2.pose", "R1", 2, pose=True),
    _v("R.s1.occl2", "R1", 1, occlusions=2),
    _v("R.s3.occl6", "R1", 3, occlusions=6),
    _v("R2.s1.bars", "R2", 1, pair="R1.s1"),
    _v("R3.s2.pose.table+touching", "R3", 2, pose=True, pair="R1.s2.pose"),
    _v("R4.s2.pose.ply", "R4", 2, pose=True, pair="R1.s2.pose"),
    _v("R5.s1.bars.xyz", "R5", 1, pair="R1.s1"),
    # doubly curved skins with an elastic free state
    _v("S1.s1", "S1", 1),
    _v("S2.s2.pose", "S2", 2, pose=True),
    _v("S1.s3.uneven", "S1", 3, uneven=True),
    _v("S2.s1.uneven.occl4", "S2", 1, uneven=True, occlusions=4),
    _v("S1.s1.bars+table", "S1", 1, clutter="bars,table", pair="S1.s1"),
    _v("S2.s2.pose.touching", "S2", 2, pose=True, clutter="touching", pair="S2.s2.pose"),
    _v("S1.s1.ply", "S1", 1, points="ply", pair="S1.s1"),
    _v("S2.s3.bars.xyz", "S2", 3, clutter="bars", points="xyz"),
    # design overrides (not a public option: see the module docstring)
    _v("S1.s1.sag6", "S1", 1, design=dict(elastic_sag_mm=6.0)),
    _v("S1.s2.R1500", "S1", 2, design=dict(surface=("sphere", 1500.0))),
    _v("S2.s3.R1500", "S2", 3, design=dict(surface=("saddle", 1500.0))),
    _v("R1.s3.sag30", "R1", 3, design=dict(bend_sag_mm=30.0)),
]


@contextlib.contextmanager
def design_override(changes: Optional[dict]) -> Iterator[None]:
    """While open, :func:`make_case` builds its design with ``changes`` applied (``bend_sag_mm``: the
    bend's sag; any other key: a :class:`~bofr_core.synthetic.designs.Design` field)."""
    if not changes:
        yield
        return
    from bofr_core.synthetic import assembly

    original = assembly.get_design

    def patched(name: str):
        d = original(name)
        ch = dict(changes)
        if "bend_sag_mm" in ch:
            ch["bend"] = dataclasses.replace(d.bend, sag_mm=float(ch.pop("bend_sag_mm")))
        return dataclasses.replace(d, **ch)

    assembly.get_design = patched
    try:
        yield
    finally:
        assembly.get_design = original


def build(v: dict, directory: Path):
    """The variant's case and its files: (case, paths, zones)."""
    base = resolve_case(v["case"])[1]
    c = v["conditions"]
    cond = conditions_from_options(base, c.get("clutter"), c.get("occlusions"), c.get("uneven"), c.get("points"))
    with design_override(v["design"]):
        case = make_case(v["case"], seed=v["seed"], pose=v["pose"], conditions=cond)
    paths = write_case(case, directory / v["id"])
    return case, paths, json.loads(paths["zones"].read_text())["zones"]


def rest_info(insp) -> Optional[dict]:
    """The sheet registrar's membrane rest metric on the mesh the selected member was refined on
    (what ``info["rest_metric"]`` of its registration says; prepared again, deterministic)."""
    from bofr_core.settings import make_registrar

    reg = make_registrar(insp.settings)
    if not hasattr(reg, "_rest_info"):
        return None
    reg.prepare(insp.work_scan, insp.cad, SurfaceQuery(insp.cad))
    return reg._rest_info()


def diagnostics(insp) -> dict:
    """What ``result.json`` says that explains a score: selection, warnings, exclusion, convergence, coverage."""
    d = result_dict(insp)
    sel = d["selected"]
    ev = next((e for e in d["evaluations"] if e["index"] == sel), None)
    return {
        "selected": sel, "selection_reason": d["selection_reason"], "selected_evaluation": ev,
        "warnings": d["warnings"], "excluded": d["excluded"], "convergence": d["convergence"],
        "registered": d["registered"], "alignment": {k: d["alignment"].get(k) for k in
                                                     ("method", "ambiguous", "rms", "score", "warnings")
                                                     if k in d["alignment"]},
        "registration_mesh": d["registration_mesh"], "search": {k: d["search"].get(k) for k in
                                                                ("stop_reason", "seconds", "time_guard")},
        "n_evaluations": len(d["evaluations"]), "n_failed": sum(not e["ok"] for e in d["evaluations"]),
    }


def targets(v: dict, s: dict, per_kvert: float) -> dict:
    """Issue 10's targets for this variant, each True/False."""
    t = {}
    if v["kind"] == "clean":
        t[f"hole_contour<={CLEAN_UM:.0f}um"] = s["worst_hole_contour_um"] <= CLEAN_UM
    else:
        t[f"hole_contour<={REAL_UM:.0f}um"] = s["worst_hole_contour_um"] <= REAL_UM
    t[f"dent<={REAL_UM:.0f}um"] = not (s["worst_dent_um"] > REAL_UM)
    # accuracy.score's max() skips a NaN estimate (a hole not found) unless it comes first: count them here
    t["every defect measured"] = all(np.isfinite(d["eda_mm"]) for d in s["defects"])
    t[f"<={S_PER_KVERT}s/kvert"] = per_kvert <= S_PER_KVERT
    return t


def run_one(v: dict, tmp: Path, workers: int, repeats: int = 1) -> tuple[dict, np.ndarray, Any]:
    """Build, inspect and score one variant: (row, registered vertices in input order, NaN where left out,
    the case). The inspection runs ``repeats`` times; the wall time is the fastest (the machine is shared)
    and every repeat must give the same registration (deterministic)."""
    t0 = time.perf_counter()
    case, paths, zones = build(v, tmp)
    build_s = time.perf_counter() - t0
    settings = InspectionSettings(tolerance=TOL, workers=workers, zones=zones)  # default method and budget
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    insp = run_inspection(paths["cad"], paths["scan"], settings)
    walls = [time.perf_counter() - t0]
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        again = run_inspection(paths["cad"], paths["scan"], settings)
        walls.append(time.perf_counter() - t0)
        if not np.array_equal(again.registered.vertices, insp.registered.vertices):
            raise RuntimeError(f"{v['id']}: a repeated inspection gave another registration (not deterministic)")
        del again
    seconds = min(walls)
    load1 = os.getloadavg()
    part_index = np.arange(insp.scan.n_vertices) if insp.isolation is None else insp.isolation.part_index
    s = score(case, insp.defects, insp.criteria.reg_to_cad, part_index)
    n = case.scan.n_vertices
    per_kvert = seconds / (n / 1000.0)
    diag = diagnostics(insp)
    try:
        diag["rest_metric"] = rest_info(insp)
    except Exception as exc:  # a diagnostic only; never lose the row for it
        diag["rest_metric"] = {"error": f"{type(exc).__name__}: {exc}"}
    row = {**{k: v[k] for k in ("id", "case", "seed", "pose", "kind", "pair", "design")},
           "conditions": case.info.get("scan_conditions"), "method": insp.settings.method,
           "evals": int(insp.settings.evals), "n_scan": n, "n_cad": case.cad.n_vertices,
           "n_clutter": int(case.clutter_mask().sum()), "build_seconds": build_s, "seconds": seconds, "wall_seconds_all": walls,
           "s_per_1000_vertices": per_kvert, "load_before": load0, "load_after": load1,
           "timing": insp.timing, **s, "hausdorff": insp.criteria.hausdorff, "targets": targets(v, s, per_kvert),
           "diagnostics": diag}
    full = np.full((n, 3), np.nan)
    full[part_index] = insp.registered.vertices
    return row, full, case


def met(row: dict) -> str:
    t = row["targets"]
    bad = [k for k, ok in t.items() if not ok]
    if row.get("versus_target") is False:
        bad.append(row["versus_rule"])
    return "all met" if not bad else "MISSED: " + ", ".join(bad)


def _md(header: list[str], cells: list[list[str]]) -> list[str]:
    """A markdown table: the header line, the rule, one line per row of cells."""
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(c) + " |" for c in cells])


def table(rows: list[dict]) -> str:
    """Markdown: one line per variant, then the twin comparisons and per-defect detail."""
    lines = _md(["variant", "kind", "scan vertices (clutter)", "worst hole/contour (um)", "dent (um)", "fit p95 (um)",
                 "excluded (wrongly / clutter kept)", "selected", "wall (s)", "s per 1,000 vertices", "load 1-min",
                 "targets"],
                [[f"{r['id']}" + (f" design {r['design']}" if r["design"] else ""), r["kind"],
                  f"{r['n_scan']} ({r['n_clutter']})", f"{r['worst_hole_contour_um']:.0f}",
                  f"{r['worst_dent_um']:.0f}", f"{r['fit_p95_um']:.0f}",
                  f"{r['excluded']} ({r['excluded_wrongly']} / {r['clutter_kept']})", f"{r['diagnostics']['selected']}",
                  f"{r['seconds']:.1f}", f"{r['s_per_1000_vertices']:.2f}",
                  f"{r['load_before'][0]:.1f}-{r['load_after'][0]:.1f}", met(r)] for r in rows])
    pairs = [r for r in rows if r.get("versus")]
    if pairs:
        lines += ["", "Twins (the same part scanned otherwise; um):", ""]
        lines += _md(["variant", "versus", "rule", "max defect difference", "max vertex difference",
                      "p95 vertex difference", "time ratio", "align stage extra (s)", "met"],
                     [[r["id"], r["pair"], r["versus_rule"], f"{r['versus']['max_eda_difference_um']:.1f}",
                       f"{r['versus']['max_vertex_difference_um']:.1f}", f"{r['versus']['p95_vertex_difference_um']:.1f}",
                       f"{r['versus']['time_ratio']:.2f}", f"{r['versus']['align_extra_s']:+.2f}",
                       "yes" if r["versus_target"] else "NO"] for r in pairs])
    lines += ["", "Diagnostics (result.json of each run):", ""]
    lines += _md(["variant", "warnings", "excluded by reason", "coverage", "selected converged",
                  "not converged / timed out", "rest metric", "alignment ambiguous"],
                 [_diagnostics(r) for r in rows])
    lines += ["", "Per defect, known amplitude (KDA) and estimated (EDA), um:", ""]
    lines += _md(["variant", "defect", "KDA", "EDA", "error"],
                 [[r["id"], d["id"], f"{1000 * d['kda_mm']:.0f}", f"{1000 * d['eda_mm']:.0f}", f"{d['error_um']:.0f}"]
                  for r in rows for d in r["defects"]])
    return "\n".join(lines) + "\n"


def _diagnostics(r: dict) -> list[str]:
    """The diagnostics row of one variant (from its result.json)."""
    d = r["diagnostics"]
    rm = d.get("rest_metric") or {}
    conv = d["convergence"]
    return [r["id"], "; ".join(map(str, d["warnings"])) or "-", _short(d["excluded"].get("by_reason")),
            _short(d["registered"].get("coverage")), f"{conv.get('selected_converged')}",
            f"{len(conv.get('not_converged', []))} / {len(conv.get('timed_out', []))}",
            ", ".join(f"{k}={_short(v)}" for k, v in rm.items()) if rm else "-", f"{d['alignment'].get('ambiguous')}"]


def _short(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in x.items()) + "}"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_short(v) for v in x) + "]"
    return str(x)


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def write(stem: Path, cmd: str, cpu: str, rows: list[dict], start: str, end: Optional[str]) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": cmd, "units": "um unless stated", "cpu": cpu, "uptime_start": start, "uptime_end": end,
           "targets": {"clean_hole_contour_um": CLEAN_UM, "real_hole_contour_and_dent_um": REAL_UM,
                       "seconds_per_1000_vertices": S_PER_KVERT, "point_cloud_vs_mesh_um": POINTS_UM,
                       "clutter_vs_clean_um": CLUTTER_UM},
           "rows": rows}
    atomic_write_text(stem.with_suffix(".json"), to_json(doc))   # strict JSON: a NaN is written as null
    head = (f"Command: `{cmd}`\n\nCPU: {cpu}\n\nuptime at start: `{start}`\n\nuptime at end: `{end or '(running)'}`\n\n"
            f"Default method and budget of `run_inspection`; wall time: the fastest of each variant's runs "
            f"(`wall_seconds_all` in the JSON); targets: clean <= {CLEAN_UM:.0f} um worst hole/contour, "
            f"real-scan kinds <= {REAL_UM:.0f} um hole/contour and dent, <= {S_PER_KVERT} s per 1,000 scan vertices; "
            f"twins: point cloud within {POINTS_UM:.0f} um of its mesh, clutter within {CLUTTER_UM:.0f} um of the "
            f"clutter-free scan and no slower.\n\n")
    atomic_write_text(stem.with_suffix(".md"), head + table(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default=None, help="comma-separated variant ids (default: all; --list)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="inspections per variant; the fastest wall time counts")
    ap.add_argument("--out", default=str(RESULTS / "held_out"), help="output path stem (.json and .md)")
    ap.add_argument("--list", action="store_true", help="list the variants and exit")
    a = ap.parse_args()
    if a.list:
        for v in VARIANTS:
            print(v["id"], v["case"], f"seed={v['seed']}", "pose" if v["pose"] else "", v["conditions"],
                  v["design"] or "", f"twin={v['pair']}" if v["pair"] else "")
        return
    want = None if a.variants is None else a.variants.split(",")
    todo = [v for v in VARIANTS if want is None or v["id"] in want]
    unknown = set(want or ()) - {v["id"] for v in VARIANTS}
    if unknown:
        raise SystemExit(f"unknown variants: {', '.join(sorted(unknown))} (see --list)")
    cmd = "python benchmarks/held_out.py " + " ".join(sys.argv[1:])
    cmd = cmd.strip()
    cpu = cpu_model()
    start = uptime()
    print(f"CPU: {cpu}\n{start}", flush=True)
    stem = Path(a.out)
    rows: list[dict] = []
    registered: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for v in todo:
            row, full, case = run_one(v, Path(tmp), a.workers, a.repeats)
            registered[v["id"]] = full
            twin = next((r for r in rows if r["id"] == v["pair"]), None)
            if twin is not None:
                row["versus"] = compare(case, row, full, twin, registered[v["pair"]])
                # the stage that isolates the part (and meshes a point cloud): where clutter costs time
                row["versus"]["align_extra_s"] = row["timing"]["align_s"] - twin["timing"]["align_s"]
                points = bool((row["conditions"] or {}).get("points"))
                limit = POINTS_UM if points else CLUTTER_UM
                row["versus_rule"] = f"{'point cloud' if points else 'clutter/occlusion'} within {limit:.0f} um"
                ok = row["versus"]["max_eda_difference_um"] <= limit
                if not points and row["n_clutter"]:
                    row["versus_rule"] += ", no slower"
                    ok = ok and row["versus"]["time_ratio"] <= 1.0
                row["versus_target"] = bool(ok)
            rows.append(row)
            print(f"{v['id']:28s} {row['seconds']:6.1f} s ({row['s_per_1000_vertices']:.2f} s/kv, load "
                  f"{row['load_after'][0]:.1f})  {score_line(row)}  excl {row['excluded']} "
                  f"(wrong {row['excluded_wrongly']})  {met(row)}", flush=True)
            write(stem, cmd, cpu, rows, start, None)
    end = uptime()
    write(stem, cmd, cpu, rows, start, end)
    print(f"\n{end}\n")
    print(table(rows))


if __name__ == "__main__":
    main()
