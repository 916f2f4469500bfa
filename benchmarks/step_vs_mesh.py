"""STEP CAD against mesh CAD: the same scan inspected against both nominals
=======================================================================

Issue 13's "done when": a STEP surface model of a held-out panel, inspected
with the held-out scan, gives hole/contour errors within 5 um of the same
inspection against the mesh CAD. For each flat virtual case (A1, B, D by
default) the nominal of :mod:`bofr_core.synthetic`'s design is built as a
STEP surface model with gmsh's OpenCASCADE API (its lines, fillet and bulge
arcs and hole circles, as they are), then the case's scan is inspected
(sheet method, default settings, seed 0, the case's named zones, like
``benchmarks/accuracy.py``) against ``cad.ply`` and against the STEP. Per
case: the worst hole/contour error of each against the known truth, the
largest difference of a hole/contour estimate between the two, the member
each selected, the mesh path's registered scan measured against both
nominals (what the B-rep features change alone), and the largest difference
of a contour zone's median and of its extremes (minimum, maximum) between
the two, over every zone (the named ones and the automatic ``E1, E2, ...``,
matched by name).

Usage::

    python benchmarks/step_vs_mesh.py                      # A1, B, D
    python benchmarks/step_vs_mesh.py --cases B --evals 20
    python benchmarks/step_vs_mesh.py --mesh-chord-tol 0.005  # mesh CAD's arcs as close as the STEP's facets

Writes ``benchmarks/results/step_vs_mesh.json`` and ``.md`` and prints the table.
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import case_files  # noqa: E402
from accuracy import TOL, score  # noqa: E402
from profile_default import cpu_model  # noqa: E402

from bofr_core.brep import nominal_specs, quiet  # noqa: E402
from bofr_core.measure import identify_defects  # noqa: E402
from bofr_core.pipeline import InspectionSettings, run_inspection  # noqa: E402
from bofr_core.synthetic.contour import Arc, outline  # noqa: E402
from bofr_core.synthetic.designs import get_design  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def write_step(name: str, path: Path) -> Path:
    """The nominal of design ``name`` (flat) as a STEP surface model: its outline's lines and
    arcs joined at shared points, minus the hole disks at their nominal centres, in z = 0."""
    import gmsh

    design = get_design(name)
    if design.radius is not None or design.surface is not None:
        raise SystemExit(f"case {name}: only flat designs are built as STEP here")
    segs, _ = outline(design.corners, design.fillets, design.bulges)
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(name)
        occ = gmsh.model.occ
        starts = [occ.addPoint(*seg.point(np.zeros(1))[0], 0.0) for seg in segs]
        curves = []
        for k, seg in enumerate(segs):
            a, b = starts[k], starts[(k + 1) % len(segs)]
            if isinstance(seg, Arc):
                c = occ.addPoint(*seg.centre, 0.0)
                curves.append(occ.addCircleArc(a, c, b))  # sweeps below pi: the short arc is the one
            else:
                curves.append(occ.addLine(a, b))
        face = occ.addPlaneSurface([occ.addCurveLoop(curves)])
        disks = [(2, occ.addDisk(h.centre[0], h.centre[1], 0.0, h.radius, h.radius)) for h in design.holes]
        occ.cut([(2, face)], disks)
        occ.synchronize()
        with quiet():  # OpenCASCADE's writers print to fd 1
            gmsh.write(str(path))
    finally:
        gmsh.finalize()
    return path


def _estimates(s: dict) -> dict[str, float]:
    """Hole and contour estimates (mm) by defect id."""
    return {d["id"]: d["eda_mm"] for d in s["defects"] if d["kind"] != "dent"}


def _largest_difference(a: dict, b: dict) -> float:
    ea, eb = _estimates(a), _estimates(b)
    return 1000 * max(abs(ea[k] - eb[k]) for k in ea)


def _zones(defects) -> list[dict]:
    """Every contour zone's statistics (mm) of a :class:`~bofr_core.measure.DefectReport`."""
    return [{"name": z.name, "kind": z.kind, "median": z.median, "min": z.min, "max": z.max, "n_points": z.n_points,
             "length": z.length, "start": z.start.tolist()} for z in defects.contours]


def _diff_um(a: float, b: float) -> float:
    """|a - b| in um; 0 when both are NaN (a zone not measured by either), inf when one is."""
    if np.isnan(a) or np.isnan(b):
        return 0.0 if np.isnan(a) and np.isnan(b) else float("inf")
    return 1000 * abs(a - b)


def _zone_difference(a: list[dict], b: list[dict]) -> dict:
    """Largest difference (um) of a zone's median and of its extremes between two lists of
    :func:`_zones`, zones matched by name (the names found in only one are listed)."""
    zb = {z["name"]: z for z in b}
    out = {"median_um": 0.0, "median_zone": "", "extreme_um": 0.0, "extreme_zone": "",
           "unmatched": sorted({z["name"] for z in a} ^ set(zb))}
    for za in a:
        if za["name"] not in zb:
            continue
        o = zb[za["name"]]
        med = _diff_um(za["median"], o["median"])
        ext = max(_diff_um(za["min"], o["min"]), _diff_um(za["max"], o["max"]))
        if med > out["median_um"]:
            out["median_um"], out["median_zone"] = med, za["name"]
        if ext > out["extreme_um"]:
            out["extreme_um"], out["extreme_zone"] = ext, za["name"]
    return out


def run_case(name: str, evals: int | None, workers: int, tmp: Path, chord_tol: float | None = None) -> dict:
    case, paths, zones = case_files(name, tmp)
    step = write_step(name, tmp / name / "cad.step")
    kw = {} if evals is None else {"evals": evals}
    if chord_tol is not None:  # the STEP's tessellation (a mesh CAD is read as it is)
        kw["cad_chord_tol"] = chord_tol
    settings = InspectionSettings(method="sheet", tolerance=TOL, workers=workers, zones=zones, **kw)
    out: dict = {"case": name, "n_scan": case.scan.n_vertices}
    insp = {}
    for key, cad in (("mesh", paths["cad"]), ("step", step)):
        t0 = time.perf_counter()
        i = run_inspection(cad, paths["scan"], settings)
        seconds = time.perf_counter() - t0
        part = np.arange(i.scan.n_vertices) if i.isolation is None else i.isolation.part_index
        s = score(case, i.defects, i.criteria.reg_to_cad, part)
        ev = i.search.evaluations[i.selected]
        out[key] = {"seconds": seconds, "n_cad": i.cad.n_vertices, "selected": i.selected, "params": ev.params,
                    "fit": ev.fit, "strain": ev.strain, "selection_reason": i.search.selection_reason,
                    "evaluations": len(i.search.evaluations), "pareto": list(i.search.pareto),
                    "worst_hole_contour_um": s["worst_hole_contour_um"], "worst_dent_um": s["worst_dent_um"],
                    "fit_p95_um": s["fit_p95_um"], "defects": s["defects"], "zones": _zones(i.defects)}
        insp[key] = (i, s, part)
        print(f"{name:3s} {key:4s} {seconds:6.1f} s  member {i.selected} {ev.params}  holes/contours worst "
              f"{s['worst_hole_contour_um']:6.2f} um  dent {s['worst_dent_um']:6.2f} um", flush=True)
    (im, sm, part), (istep, _, _) = insp["mesh"], insp["step"]
    out["largest_difference_um"] = _largest_difference(sm, insp["step"][1])
    out["same_member"] = out["mesh"]["selected"] == out["step"]["selected"]
    out["zone_difference"] = _zone_difference(out["mesh"]["zones"], out["step"]["zones"])
    # The mesh path's registered scan against the STEP nominal (its mesh and B-rep features):
    # what the nominal changes alone, the registration kept.
    holes, edges = nominal_specs(istep.cad_info.features)
    m = im.member
    d = identify_defects(m.registered, istep.cad, tolerance=settings.tolerance, alpha=settings.alpha,
                         vertex_strain=m.criteria.vertex_strain, zones=zones, nominal_holes=holes, nominal_zones=edges)
    out["same_registration_difference_um"] = _largest_difference(sm, score(case, d, m.criteria.reg_to_cad, part))
    out["same_registration_zone_difference"] = _zone_difference(out["mesh"]["zones"], _zones(d))
    return out


def _zone_cell(zd: dict, what: str) -> str:
    """``"0.12 um (E5)"``, and the zones only one nominal has."""
    cell = f"{zd[what + '_um']:.2f} um ({zd[what + '_zone'] or '-'})"
    return cell + (f", unmatched {', '.join(zd['unmatched'])}" if zd["unmatched"] else "")


def table(rows: list[dict]) -> str:
    lines = ["| case | worst hole/contour error, mesh CAD | STEP CAD | largest difference | member (mesh / STEP) "
             "| same registration, both nominals | largest zone difference, median | zone min/max |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ms, st = r["mesh"], r["step"]
        lines.append(f"| {r['case']} | {ms['worst_hole_contour_um']:.1f} um | {st['worst_hole_contour_um']:.1f} um | "
                     f"{r['largest_difference_um']:.2f} um | {ms['selected']} / {st['selected']}"
                     f"{'' if r['same_member'] else ' (another member)'} | "
                     f"{r['same_registration_difference_um']:.2f} um | {_zone_cell(r['zone_difference'], 'median')} | "
                     f"{_zone_cell(r['zone_difference'], 'extreme')} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="A1,B,D")
    ap.add_argument("--evals", type=int, default=None, help="search budget (default: the sheet method's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cad-chord-tol", type=float, default=None,
                    help="the STEP's chordal tolerance, mm (default: the inspection's, 5 um)")
    ap.add_argument("--mesh-chord-tol", type=float, default=None,
                    help="chord-to-arc deviation of the virtual case's curved contour edges, mm (default: "
                         "bofr_core.synthetic's CHORD_TOL_MM, 20 um): the mesh CAD's own error on arcs")
    ap.add_argument("--out", default=str(RESULTS / "step_vs_mesh"), help="output path stem (.json and .md)")
    a = ap.parse_args()
    if a.mesh_chord_tol is not None:  # read at call time by the outline's arcs (scan, truth and cad.ply alike)
        import bofr_core.synthetic.contour as contour
        contour.CHORD_TOL_MM = a.mesh_chord_tol
    cpu = cpu_model()
    print(f"CPU: {cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.cases.split(","):
            rows.append(run_case(name, a.evals, a.workers, Path(tmp), a.cad_chord_tol))
    md = table(rows)
    print()
    print(md)
    cmd = ("python benchmarks/step_vs_mesh.py " + " ".join(sys.argv[1:])).strip()
    load = os.getloadavg()
    stem = Path(a.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps({"command": cmd, "cpu": cpu, "load_at_end": load,
                                                     "units": "um unless stated", "rows": rows},
                                                    indent=1, default=float) + "\n")
    stem.with_suffix(".md").write_text(f"Command: `{cmd}` ({cpu}, load at the end {load[0]:.1f}, "
                                       f"{time.strftime('%Y-%m-%d')})\n\n" + md)


if __name__ == "__main__":
    main()
