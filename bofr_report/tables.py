"""Report data
===========

Everything the inspection report *says*, as plain data: the header, the
summary verdict and every table. Pure (no rendering, no files, no VTK or
matplotlib), so the PDF and the HTML writers show exactly the same numbers and
the tests can check them without rendering anything.

The verdict is the core's one rule (:mod:`bofr_core.measure.verdict`, the
same for the report and the batch summary): a hole out of its position zone
or missing, a contour zone beyond ``±tol / 2`` or not measured, a defect
region or any surface vertex beyond ``±tol / 2`` fails the part. A cancelled
search makes the verdict *provisional* (it is shown, but from a partial
search).

Why one module of ~640 lines: one small function per table over the same
:class:`Table`, :func:`_feature_table` and formatting helpers, which every
table uses; split by report section, each piece would import all of them
back. The part to move out first if it grows: the header and summary tables.
"""
from __future__ import annotations

import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from bofr_core import __version__
from bofr_core.measure import inspection_verdict
from bofr_core.registration import METHODS

if TYPE_CHECKING:
    from bofr_core.measure import DefectRegion, DefectReport, HoleResult
    from bofr_core.measure.annotations import Annotations
    from bofr_core.pipeline import Inspection


def _method_description(name: str) -> str:
    """The registry's one-line description of a method ('' if unknown)."""
    m = METHODS.get(name)
    return m.description if m else ""


CRITERION_LABELS = {
    "hausdorff": "Hausdorff distance (mm)",
    "strain": "Strain (dimensionless)",
    "stretch": "Stretch (mm)",
    "qos": "QoS (% of vertices beyond the noise)",
    "fit": "Robust fit distance (mm)",
}


# =========================================================================== formatting
def fmt_mm(x: Optional[float], signed: bool = True, digits: int = 3) -> str:
    """A length in mm as text: ``+0.274`` (``n/a`` for None / NaN)."""
    if x is None or not math.isfinite(float(x)):
        return "n/a"
    return f"{float(x):+.{digits}f}" if signed else f"{float(x):.{digits}f}"


def fmt_xyz(v: Optional[Sequence[float]], digits: int = 3) -> str:
    """A point in mm as ``x, y, z`` text (``n/a`` for None)."""
    if v is None:
        return "n/a"
    return ", ".join(f"{float(c):.{digits}f}" for c in np.asarray(v, dtype=np.float64).ravel())


def fmt_g(x: Optional[float], digits: int = 4) -> str:
    """A general number: fixed for moderate magnitudes, scientific otherwise."""
    if x is None or not math.isfinite(float(x)):
        return "n/a"
    x = float(x)
    if x != 0 and (abs(x) < 1e-2 or abs(x) >= 1e5):
        return f"{x:.{max(digits - 1, 1)}e}"
    return f"{x:.{digits}g}"


def fmt_strain(x: Optional[float]) -> str:
    """A dimensionless strain in scientific notation."""
    if x is None or not math.isfinite(float(x)):
        return "n/a"
    return f"{float(x):.2e}"


def _noun(kind: str, n: int) -> str:
    """``"Contour zones"`` -> ``"contour zone"`` for one, lower case plural otherwise."""
    k = kind.lower()
    if n == 1 and k.endswith("s") and k != "surface profile":
        return k[:-1]
    return k


def plural(n: int, word: str) -> str:
    """``1 member``, ``2 members``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


# =========================================================================== structures
@dataclass
class Table:
    """One table of the report.

    Attributes
    ----------
    key : str
        Stable identifier (``"holes"``, ``"contours"``, ...).
    title : str
        Heading shown above the table.
    columns : list of str
        Column headings (with units).
    rows : list of list of str
        Cell texts, already formatted.
    status : list of bool or None
        Per row: True = within tolerance, False = out, None = not a pass/fail row.
    note : str
        One sentence under the table (rules, units).
    align : list of str
        Per column ``"l"`` or ``"r"``.
    widths : list of float
        Relative column widths (sum to any value).
    """

    key: str
    title: str
    columns: list[str]
    rows: list[list[str]]
    status: list[Optional[bool]] = field(default_factory=list)
    note: str = ""
    align: list[str] = field(default_factory=list)
    widths: list[float] = field(default_factory=list)
    empty: str = "none"

    def __post_init__(self) -> None:
        if not self.status:
            self.status = [None] * len(self.rows)
        if not self.align:
            self.align = ["l"] * len(self.columns)
        if not self.widths:
            self.widths = [1.0] * len(self.columns)


@dataclass
class FeatureCheck:
    """One line of the summary verdict: a feature class and how many failed."""

    kind: str
    inspected: int
    out_of_tolerance: int
    rule: str

    @property
    def passed(self) -> bool:
        return self.out_of_tolerance == 0


@dataclass
class Verdict:
    """Summary verdict of the part against the tolerance.

    Attributes
    ----------
    passed : bool
        No feature out of tolerance.
    provisional : bool
        The search was cancelled: the verdict comes from a partial search.
    checks : list of FeatureCheck
        Holes, contour zones, defect regions, surface profile.
    tolerance : float
        Profile tolerance range, mm (the zone is +-tolerance/2).
    """

    passed: bool
    provisional: bool
    checks: list[FeatureCheck]
    tolerance: float

    @property
    def n_out(self) -> int:
        """Features out of tolerance (all classes)."""
        return sum(c.out_of_tolerance for c in self.checks)

    @property
    def n_inspected(self) -> int:
        return sum(c.inspected for c in self.checks)

    @property
    def word(self) -> str:
        """``PASS`` or ``FAIL``."""
        return "PASS" if self.passed else "FAIL"

    @property
    def sentence(self) -> str:
        """One line that says it all."""
        half = 0.5 * self.tolerance
        if self.passed:
            s = f"All {self.n_inspected} inspected features are within tolerance (±{half:.3f} mm)."
        else:
            parts = [f"{c.out_of_tolerance} {_noun(c.kind, c.out_of_tolerance)}" for c in self.checks
                     if c.out_of_tolerance]
            s = (f"{self.n_out} of {self.n_inspected} inspected features are out of tolerance "
                 f"(±{half:.3f} mm): " + ", ".join(parts) + ".")
        if self.provisional:
            s += " PROVISIONAL: the search was cancelled before its budget was used."
        return s


@dataclass
class ReportData:
    """Everything the report shows, formatted (see the module docstring).

    Attributes
    ----------
    title, part_name, operator, created, software : str
    tolerance : float
        Profile tolerance range, mm.
    verdict : Verdict
    header : Table
        Part, operator, date, software, method.
    inputs : Table
        Input files with their SHA-256.
    settings : Table
    summary : Table
        The verdict checks.
    surface : Table
        Deviation statistics.
    holes, contours, regions : Table
    registration : Table
        Method parameters and figures of the selected member.
    evaluations : Table
        Every evaluation of the search.
    warnings : list of str
    captions : dict
        Image key -> caption.
    probes, sections : Table or None
        The probe callouts and the cross-sections (None: none requested).
    section_names : list of str
        Name of each ``section_<i>`` image.
    """

    title: str
    part_name: str
    operator: str
    created: str
    software: str
    tolerance: float
    verdict: Verdict
    header: Table
    inputs: Table
    settings: Table
    summary: Table
    surface: Table
    holes: Table
    contours: Table
    regions: Table
    registration: Table
    evaluations: Table
    warnings: list[str]
    captions: dict[str, str]
    n_region_labels: int = 15
    probes: Optional[Table] = None
    sections: Optional[Table] = None
    section_names: list[str] = field(default_factory=list)


# =========================================================================== verdict
def region_out_of_tolerance(peak: float, tolerance: float) -> bool:
    """A defect region fails when ``|peak| > tolerance / 2``."""
    return bool(math.isfinite(peak) and abs(peak) > 0.5 * tolerance)


def verdict(insp: Inspection) -> Verdict:
    """Pass/fail of an inspection against its tolerance (module docstring rules).

    Parameters
    ----------
    insp : bofr_core.pipeline.Inspection

    Returns
    -------
    Verdict
    """
    v = inspection_verdict(insp.defects, float(insp.settings.tolerance))  # the one rule: bofr_core.measure.verdict
    return Verdict(
        passed=v.passed,
        provisional=bool(getattr(insp.search, "cancelled", False)),
        checks=[FeatureCheck(c.kind, c.inspected, c.out_of_tolerance, c.rule) for c in v.checks],
        tolerance=v.tolerance,
    )


# =========================================================================== tables
def _pf(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def summary_table(v: Verdict) -> Table:
    rows = [[c.kind, str(c.inspected), str(c.out_of_tolerance), c.rule, _pf(c.passed)] for c in v.checks]
    return Table(
        "summary", "Summary", ["Feature", "Inspected", "Out of tolerance", "Acceptance rule", "Result"], rows,
        status=[c.passed for c in v.checks], align=["l", "r", "r", "l", "l"], widths=[1.3, 0.8, 1.1, 3.2, 0.7],
    )


def _feature_table(key: str, title: str, columns: Sequence[tuple[str, str, float]],
                   rows: Sequence[tuple[list[str], bool]], note: str, empty: str) -> Table:
    """A pass/fail table of features: ``columns`` as (heading, align, width), ``rows`` as (cells, passed)."""
    return Table(key, title, [c[0] for c in columns], [r[0] for r in rows], [bool(r[1]) for r in rows],
                 note=note, align=[c[1] for c in columns], widths=[c[2] for c in columns], empty=empty)


def _hole_row(h: HoleResult) -> tuple[list[str], bool]:
    nom_d = 2.0 * float(h.nominal_radius)
    if h.missing:
        return [h.name, fmt_xyz(h.nominal_center), "not found on the scan", f"{nom_d:.3f}", "n/a", "n/a", "n/a",
                "FAIL"], h.passed
    return [h.name, fmt_xyz(h.nominal_center), fmt_xyz(h.measured_center), f"{nom_d:.3f}",
            f"{2.0 * float(h.radius):.3f}", f"{float(h.deviation):.3f}", fmt_mm(h.normal_offset),
            _pf(h.passed)], h.passed


def hole_table(df: DefectReport) -> Table:
    """Holes: nominal and measured centre, diameters, position deviation, pass/fail."""
    ptol = float(df.position_tolerance)
    return _feature_table(
        "holes", "Holes",
        [("Hole", "l", 0.5), ("Nominal centre x, y, z (mm)", "l", 2.0), ("Measured centre x, y, z (mm)", "l", 2.0),
         ("Nominal Ø (mm)", "r", 0.9), ("Measured Ø (mm)", "r", 0.9), ("Position dev. (mm)", "r", 0.9),
         ("Normal offset (mm)", "r", 0.9), ("Result", "l", 0.6)],
        [_hole_row(h) for h in df.holes],
        note=(f"Position deviation: measured minus nominal centre in the CAD tangent plane. ISO 1101 position, "
              f"zone Ø{ptol:.3f} mm: a hole passes when 2 × deviation <= {ptol:.3f} mm "
              f"(deviation <= {0.5 * ptol:.3f} mm). The normal offset is reported, not toleranced."),
        empty="The CAD has no holes (no inner boundary loops).",
    )


def contour_table(df: DefectReport) -> Table:
    """Contour zones: in-plane edge deviation statistics, pass/fail."""
    half = 0.5 * float(df.tolerance)
    return _feature_table(
        "contours", "Contour zones",
        [("Zone", "l", 0.7), ("Kind", "l", 0.5), ("Length (mm)", "r", 0.8), ("Points", "r", 0.6),
         ("Median (mm)", "r", 0.8), ("Mean (mm)", "r", 0.8), ("Min (mm)", "r", 0.8), ("Max (mm)", "r", 0.8),
         ("Result", "l", 0.6)],
        [([z.name, z.kind, f"{float(z.length):.1f}", str(int(z.n_points)), fmt_mm(z.median), fmt_mm(z.mean),
           fmt_mm(z.min), fmt_mm(z.max),
           "NOT MEASURED" if getattr(z, "status", "") == "not measured" else _pf(z.passed)], z.passed)
          for z in df.contours],
        note=(f"Signed in-plane distance of the scan's outer edge to the CAD contour (+ = material added, "
              f"- = missing). A zone passes when every point is within ±{half:.3f} mm; the median is its "
              "estimated defect amplitude. Zones split at corners."),
        empty="No contour measured (closed surface or no outer boundary).",
    )


def _region_row(r: DefectRegion, tolerance: float) -> tuple[list[str], bool]:
    out = region_out_of_tolerance(r.peak_deviation, tolerance)
    return [f"R{int(r.id)}", str(int(r.size)), f"{float(r.area):.1f}", fmt_mm(r.peak_deviation),
            fmt_mm(r.mean_deviation), fmt_xyz(r.location), f"{float(r.radius):.1f}", fmt_strain(r.max_strain),
            "FAIL" if out else "PASS"], not out


def region_table(df: DefectReport, tolerance: float) -> Table:
    """Defect regions (ESD outliers): size, peak, location, strain, within/beyond +-tol/2."""
    half = 0.5 * tolerance
    return _feature_table(
        "regions", "Defect regions",
        [("Region", "l", 0.6), ("Vertices", "r", 0.7), ("Area (mm²)", "r", 0.8), ("Peak dev. (mm)", "r", 0.9),
         ("Mean dev. (mm)", "r", 0.9), ("Peak at x, y, z (mm)", "l", 2.0), ("Radius (mm)", "r", 0.7),
         ("Max strain", "r", 0.8), ("Result", "l", 0.6)],
        [_region_row(r, tolerance) for r in df.regions],
        note=(f"Connected regions of vertices flagged by the generalised ESD (Grubbs) test, alpha = "
              f"{float(df.alpha):g}. A region is out of tolerance when |peak| > {half:.3f} mm. A high registration "
              "strain inside a region hints at a registration artefact rather than a defect."),
        empty="No outlier region: the deviations are consistent with the scanner noise.",
    )


def surface_table(insp: Inspection) -> Table:
    """Deviation statistics of the registered surface."""
    df = insp.defects
    s = df.surface_stats()
    dev = np.asarray(df.deviation, dtype=np.float64)
    half = 0.5 * float(insp.settings.tolerance)
    n_out = int(np.count_nonzero(np.abs(dev) > half))
    rows = [
        ["Vertices", str(s["n_vertices"])],
        ["Mean (mm)", fmt_mm(s["mean"])],
        ["Standard deviation (mm)", fmt_mm(s["std"], signed=False)],
        ["RMS (mm)", fmt_mm(s["rms"], signed=False)],
        ["Min / max (mm)", f"{fmt_mm(s['min'])} / {fmt_mm(s['max'])}"],
        [f"Vertices beyond ±{half:.3f} mm", f"{n_out} ({100.0 * n_out / max(dev.size, 1):.2f} %)"],
        ["Off-edge vertices (normal component used)", str(s["n_off_edge"])],
        ["ESD outliers / regions", f"{s['n_outliers']} / {s['n_regions']}"],
    ]
    return Table("surface", "Surface deviation", ["Quantity", "Value"], rows, align=["l", "r"], widths=[2.2, 1.2])


def header_table(insp: Inspection, part_name: str, operator: str, created: str) -> Table:
    import sys

    rows = [
        ["Part", part_name],
        ["Nominal (CAD)", insp.cad_info.name],
        ["Scan", insp.scan_info.name],
        ["Date", created],
        ["Operator", operator or ""],
        ["Software", f"BOFR Inspect {__version__} (Python {platform.python_version()}, "
                     f"{sys.platform}); units mm"],
        ["Method", f"{insp.settings.method}: {_method_description(insp.settings.method)}"],
        ["Tolerance", f"profile {float(insp.settings.tolerance):.3f} mm (zone ±"
                      f"{0.5 * float(insp.settings.tolerance):.3f} mm), hole position Ø"
                      f"{float(insp.defects.position_tolerance):.3f} mm"],
    ]
    return Table("header", "Inspection", ["Item", "Value"], rows, widths=[1.0, 4.0])


def inputs_table(insp: Inspection) -> Table:
    rows = []
    for role, info in (("CAD", insp.cad_info), ("Scan", insp.scan_info)):
        rows.append([role, info.path or info.name, f"{info.n_vertices} / {info.n_faces}", info.sha256 or "n/a"])
    return Table("inputs", "Input files", ["Role", "File", "Vertices / triangles", "SHA-256"], rows,
                 widths=[0.45, 2.3, 1.0, 3.65])


def settings_table(insp: Inspection, extra_rows: Sequence[list[str]] = ()) -> Table:
    s = insp.settings
    rows = [
        ["Method", s.method],
        ["Evaluation budget", str(s.evals)],
        ["Profile tolerance (mm)", f"{s.tolerance:.3f}"],
        ["Scanner noise / QoS threshold (mm)", f"{s.noise:.3f}"],
        ["Seed", str(s.seed)],
        ["Rigid pre-alignment", getattr(s, "alignment", "best-fit") if s.align else "none"],
        ["Scan simplified above (triangles)", str(s.max_scan_triangles)],
        ["Outlier test significance alpha", f"{s.alpha:g}"],
        ["Elastic limit", (f"yes (yield {s.yield_strength_mpa:g} MPa, E {s.youngs_modulus_mpa:g} MPa)"
                           if s.elastic_limit else "no")],
        ["Workers", str(s.workers)],
    ]
    if s.method in METHODS and METHODS[s.method].uses_outlier_weight:
        rows.insert(2, ["CPD outlier weight w", f"{s.w:g}"])
    if getattr(s, "time_limit", None):
        rows.append(["Search time limit (s)", f"{s.time_limit:g}"])
    if getattr(s, "exclude_vertices", None):
        rows.append(["Scan vertices excluded by hand", str(len(s.exclude_vertices))])
    if s.select is not None:
        rows.append(["Member chosen by the user", f"evaluation {s.select}"])
    for k, (lo, hi) in sorted(s.bounds.items()):
        rows.append([f"Search bounds of {k}", f"{lo:g} .. {hi:g}"])
    rows += [list(r) for r in extra_rows]
    return Table("settings", "Settings", ["Setting", "Value"], rows, widths=[2.0, 2.0])


def registration_table(insp: Inspection) -> Table:
    """The method's parameters and the selected member's registration figures."""
    sr = insp.search
    ev = sr.evaluations[insp.selected]
    crit = insp.criteria
    docs = {p.get("name"): p for p in (sr.parameters or [])}
    rows: list[list[str]] = [
        ["Method", insp.settings.method, _method_description(insp.settings.method)],
        ["Selected member", f"evaluation {insp.selected} of {len(sr.evaluations)}",
         sr.selection_reason or ""],
    ]
    for name, val in ev.params.items():
        p = docs.get(name, {})
        rng = f"search range {fmt_g(p['lower'])} .. {fmt_g(p['upper'])}" if "lower" in p else ""
        rows.append([f"Parameter {name}", fmt_g(val), "; ".join(x for x in (p.get("doc", ""), rng) if x)])
    p95 = float(np.percentile(crit.reg_to_cad, 95)) if np.size(crit.reg_to_cad) else float("nan")
    rows += [
        ["Hausdorff distance (mm)", fmt_mm(crit.hausdorff, signed=False, digits=4),
         "symmetric, registered scan vs CAD, full resolution"],
        ["95th percentile distance (mm)", fmt_mm(p95, signed=False, digits=4), "registered scan to CAD"],
        ["Strain", fmt_strain(crit.strain), "registration strain (dimensionless), full resolution"],
        ["Stretch (mm)", fmt_g(crit.stretch), ""],
        ["QoS (%)", f"{float(crit.qos):.2f}",
         f"vertices farther than the noise ({float(insp.settings.noise):.3f} mm) from the CAD"],
        ["Max vertex strain", fmt_strain(ev.max_vertex_strain), "on the registration mesh"],
        ["Iterations", str(int(ev.iterations)), "of the selected registration"],
        convergence_row(sr, ev),
        ["Registration runtime (s)", f"{float(ev.seconds):.2f}", "selected member, incl. its criteria"],
        ["Evaluations / Pareto front", f"{len(sr.evaluations)} / {len(sr.pareto)}",
         ("search cancelled; " if sr.cancelled else "") + (f"NOMAD: {sr.stop_reason}" if sr.stop_reason else "")],
        ["Search runtime (s)", f"{float(insp.timing.get('search_s', sr.seconds)):.1f}", ""],
        ["Total runtime (s)", f"{float(insp.timing.get('total_s', float('nan'))):.1f}",
         "read, align, search, defects"],
        ["Registration mesh", f"{insp.work_scan.n_vertices} vertices / {insp.work_scan.n_faces} triangles",
         "simplified scan" if insp.work_scan is not insp.aligned_scan else "the scan as read"],
    ]
    al = insp.alignment
    if getattr(al, "hypotheses", None) and getattr(al, "method", "best-fit") != "none":
        rows.append(["Rigid pre-alignment score (mm)", fmt_g(al.score),
                     f"rms {fmt_g(getattr(al, 'rms_mm', float('nan')))} mm; runner-up "
                     f"{fmt_g(al.runner_up_score)} mm" + (" (AMBIGUOUS)" if al.ambiguous else "")])
        if getattr(al, "datums", None):  # a datum alignment after that best fit
            res = al.residuals
            rows.append([f"Datum alignment {al.spec}", f"residual {fmt_g(res.get('max_mm'))} mm",
                         f"datums {', '.join(str(d['name']) for d in al.datums)}; "
                         f"{fmt_g(res.get('from_best_fit_mm'))} mm RMS, {fmt_g(res.get('from_best_fit_deg'))}° "
                         "from the best fit"])
    else:
        rows.append(["Rigid pre-alignment", "none", "the scan was used in its own frame"])
    return Table("registration", "Registration", ["Quantity", "Value", "Note"], rows, widths=[1.5, 1.5, 3.4])


def convergence_row(sr, ev) -> list[str]:
    """The registration table's plain answer for the search ``sr`` and its selected evaluation ``ev``:
    did the registrations converge, did the time guard stop any."""
    ok = [e for e in sr.evaluations if e.ok]
    known = [e for e in ok if getattr(e, "converged", None) is not None]
    capped = sum(1 for e in known if e.converged is False)
    guard = getattr(sr, "time_guard", None) or {}
    sel = {True: "yes", False: "NO: stopped at its iteration cap", None: "not recorded"}[getattr(ev, "converged", None)]
    note = [f"{capped} of {len(ok)} registrations did not converge" if capped
            else "every registration converged" if known else "not recorded by this registrar"]
    if guard.get("timed_out"):
        note.append(f"{len(guard['timed_out'])} stopped by the time guard")
    if guard.get("search_time_up"):
        note.append(f"search stopped at its time limit ({fmt_g(guard.get('search_limit_s'))} s)")
    return ["Converged", sel, "; ".join(note)]


def evaluations_table(insp: Inspection) -> Table:
    """Every evaluation of the search (front and selection marked)."""
    sr = insp.search
    names = list(sr.evaluations[insp.selected].params) if sr.evaluations else []
    front = set(sr.pareto)
    rows, status = [], []
    for e in sr.evaluations:
        mark = ("selected" if e.index == insp.selected else "front" if e.index in front else
                "" if e.ok and e.feasible else "infeasible" if e.ok else "failed")
        rows.append([str(e.index)] + [fmt_g(e.params.get(n)) for n in names] + [
            fmt_mm(e.hausdorff, signed=False, digits=4), fmt_strain(e.strain), fmt_g(e.stretch),
            f"{e.qos:.2f}" if math.isfinite(e.qos) else "n/a", str(int(e.iterations)), f"{e.seconds:.2f}", mark,
        ])
        status.append(None)
    return Table(
        "evaluations", "Search evaluations",
        ["#"] + names + ["Hausdorff (mm)", "Strain", "Stretch (mm)", "QoS (%)", "Iter.", "Time (s)", "Status"],
        rows, status, note="Criteria on the registration mesh; objectives " + " / ".join(sr.objectives) + ".",
        align=["r"] + ["r"] * len(names) + ["r", "r", "r", "r", "r", "r", "l"],
        widths=[0.4] + [0.9] * len(names) + [1.0, 0.9, 0.9, 0.8, 0.5, 0.7, 0.8],
    )


def captions(insp: Inspection, n_labels: int) -> dict[str, str]:
    tol = float(insp.settings.tolerance)
    half = 0.5 * tol
    n_reg = len(insp.defects.regions)
    sr = insp.search
    lab = f"; labels on the {n_labels} largest" if n_reg > n_labels else ""
    return {
        "deviation_top": (f"Signed surface deviation of the registered scan from the CAD, top view (mm). Green: "
                          f"within ±{half:.3f} mm; blue: below, yellow to orange: above the nominal (along the "
                          f"CAD normal); navy / red: beyond ±{tol:.3f} mm. Thick edge: contour deviation, same "
                          "scale; black line: CAD contour; labels: holes (green pass, red fail)."),
        "deviation_iso": "Signed surface deviation, isometric view (mm), same scale.",
        "histogram": (f"Distribution of the signed deviation (mm), bars on the map's scale; dashed lines: the zone "
                      f"±{half:.3f} mm (drawn unless every deviation is within a quarter of it)."),
        "strain": ("Registration strain per vertex (dimensionless): where the registration stretched the scan; "
                   "scale clipped at the 99.5th percentile, magenta above."),
        "defects": (f"Defect regions (generalised ESD outliers): red beyond ±{half:.3f} mm, orange within; "
                    f"labels: region id and peak deviation (mm){lab}."),
        "pareto": (f"Search: {len(sr.evaluations)} evaluations coloured by QoS, the Pareto front "
                   f"({plural(len(sr.pareto), 'member')}) as a line, the selected member (#{insp.selected}) ringed."),
    }


def default_part_name(insp: Inspection) -> str:
    """The CAD file's stem (the nominal names the part)."""
    return Path(insp.cad_info.name or insp.cad.name or "part").stem


def report_data(insp: Inspection, *, operator: str = "", part_name: Optional[str] = None,
                created: Optional[str] = None, n_region_labels: int = 15,
                annotations: Optional[Annotations] = None) -> ReportData:
    """All the report's text and tables from an inspection.

    Parameters
    ----------
    insp : bofr_core.pipeline.Inspection
        A finished inspection: its shown member is reported.
    operator : str
        Operator name printed in the header (blank line when empty).
    part_name : str, optional
        Default: the CAD file's stem.
    created : str, optional
        Date shown; default now (local time, ISO 8601).
    n_region_labels : int
        Defect regions labelled in the defects image.
    annotations : Annotations, optional
        The colour scale, probes and sections shown (captions and tables).

    Returns
    -------
    ReportData
    """
    from .annotations import annotation_parts

    part = part_name if part_name else default_part_name(insp)
    when = created or time.strftime("%Y-%m-%d %H:%M:%S %z")
    v = verdict(insp)
    df = insp.defects
    extra = annotation_parts(annotations, float(insp.settings.tolerance))
    return ReportData(
        title="Dimensional inspection report",
        part_name=part,
        operator=operator or "",
        created=when,
        software=f"BOFR Inspect {__version__}",
        tolerance=float(insp.settings.tolerance),
        verdict=v,
        header=header_table(insp, part, operator, when),
        inputs=inputs_table(insp),
        settings=settings_table(insp, extra["settings_rows"]),
        summary=summary_table(v),
        surface=surface_table(insp),
        holes=hole_table(df),
        contours=contour_table(df),
        regions=region_table(df, float(insp.settings.tolerance)),
        registration=registration_table(insp),
        evaluations=evaluations_table(insp),
        warnings=list(insp.warnings),
        captions={**captions(insp, n_region_labels), **extra["captions"]},
        n_region_labels=n_region_labels,
        probes=extra["probes"],
        sections=extra["sections"],
        section_names=[sec.name for sec in annotations.sections] if annotations is not None else [],
    )
