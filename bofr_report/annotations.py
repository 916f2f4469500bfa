"""Report annotations
==================

What the report says about the inspector's requests (pure data, like
:mod:`bofr_report.tables`): the colour scale in words, the probe table (one
row per numbered callout of the maps) and the cross-section table and
captions (one figure each).
"""
from __future__ import annotations

from typing import Any, Optional

from bofr_core.measure.annotations import Annotations
from bofr_core.measure.colour_scale import ColourScale, rgb_to_hex
from bofr_core.measure.probes import nearest_text

from .tables import Table, fmt_mm, fmt_strain, fmt_xyz


#: Words for the presets' out-of-range colours (others are named by their hex code).
COLOUR_NAMES = {"#141f6e": "navy", "#d62728": "red", "#3f007d": "purple", "#c51b7d": "magenta", "#9e9e9e": "grey"}


def _g(x: float) -> str:
    return f"{x:.4g}"


def colour_name(rgb: tuple[int, int, int]) -> str:
    h = rgb_to_hex(rgb)
    return COLOUR_NAMES.get(h, h)


def scale_sentence(scale: ColourScale) -> str:
    """The colour scale in one sentence (preset, range, bands, out-of-range colours)."""
    bands = (f"{scale.n_bands} bands of {_g(scale.step)} mm" if scale.banded else "a continuous ramp")
    return (f"Colour scale: {scale.preset} preset, {bands} over [{_g(scale.low)}, {_g(scale.high)}] mm; "
            f"{colour_name(scale.below)} below the range, {colour_name(scale.above)} above it.")


def deviation_caption(scale: ColourScale, tolerance: float) -> str:
    """Caption of the top-view deviation map on ``scale``."""
    half = 0.5 * tolerance
    if scale.preset == "tolerance":
        colours = (f"Green: within ±{half:.3f} mm; blue: below, yellow to orange: above the nominal (along the "
                   f"CAD normal); navy / red: beyond ±{tolerance:.3f} mm.")
    else:
        colours = (f"{scale_sentence(scale)} Blue: below, green: near, yellow to red: above the nominal (along "
                   f"the CAD normal); the tolerance zone is ±{half:.3f} mm.")
    return (f"Signed surface deviation of the registered scan from the CAD, top view (mm). {colours} Thick edge: "
            "contour deviation, same scale; black line: CAD contour; labels: holes (green pass, red fail), "
            "numbered probes with their deviation (mm), section planes by name.")


def probe_table(probes: list[dict[str, Any]], tolerance: float) -> Table:
    """One row per probe, numbered as the maps' callouts."""
    rows, status = [], []
    for i, p in enumerate(probes, start=1):
        ok = p.get("in_tolerance")
        rows.append([str(i), p["name"], fmt_xyz(p["snapped"]), fmt_mm(p["deviation"]), fmt_strain(p.get("strain")),
                     nearest_text(p) or "none", "n/a" if ok is None else ("PASS" if ok else "FAIL")])
        status.append(ok)
    return Table(
        "probes", "Probes", ["#", "Probe", "Point on the scan x, y, z (mm)", "Deviation (mm)", "Strain",
                             "Nearest region / hole / edge", "Result"],
        rows, status,
        note=(f"Each probe is snapped to the registered scan; deviation signed along the CAD normal, as on the map. "
              f"A probe passes when |deviation| <= {0.5 * tolerance:.3f} mm."),
        align=["r", "l", "l", "r", "r", "l", "l"], widths=[0.3, 0.7, 1.9, 0.9, 0.8, 2.4, 0.6],
    )


def section_table(sections: list[Any]) -> Table:
    """One row per cross-section: plane, samples, extremes, mean."""
    rows = []
    for s in sections:
        e = s.extremes()
        ok = s.measured
        mean = float(s.deviation[ok].mean()) if ok.any() else None

        def at(key: str) -> str:
            x = e[key]
            return "n/a" if x is None else f"{fmt_mm(x['deviation'])} at s = {x['s']:.1f}"

        rows.append([s.name, s.plane.label, f"{int(ok.sum())} / {s.s.size}", at("min"), at("max"), fmt_mm(mean)])
    return Table(
        "sections", "Cross-sections", ["Section", "Plane", "Measured / samples", "Min (mm)", "Max (mm)", "Mean (mm)"],
        rows, note=("Samples along the CAD profile (s: arc length, mm); deviation: where the registered scan "
                    "crosses the CAD normal, signed along it."),
        align=["l", "l", "r", "r", "r", "r"], widths=[0.6, 2.0, 1.0, 1.4, 1.4, 0.8],
    )


def annotation_parts(ann: Optional[Annotations], tolerance: float) -> dict[str, Any]:
    """``ReportData`` parts for the annotations: ``probes``, ``sections``
    (None when there are none), the captions they add or change and the
    settings rows (the colour scale)."""
    if ann is None:
        return {"probes": None, "sections": None, "captions": {}, "settings_rows": []}
    caps = {"deviation_top": deviation_caption(ann.scale, tolerance)}
    for i, s in enumerate(ann.sections):
        amp = s.amplification()
        caps[f"section_{i}"] = (f"Section {s.name} ({s.plane.label}): above, the CAD profile (black) and the "
                                f"deviation whiskers along the CAD normal, magnified ×{amp:g} and coloured on the "
                                "maps' scale, through the magnified scan profile; below, the deviation along "
                                "the section (mm).")
    sc = ann.scale
    bands = f"{sc.n_bands} x {_g(sc.step)}" if sc.banded else "continuous"
    return {"probes": probe_table(ann.probes, tolerance) if ann.probes else None,
            "sections": section_table(ann.sections) if ann.sections else None, "captions": caps,
            "settings_rows": [["Colour scale (mm)", f"{sc.preset}: {_g(sc.low)} .. {_g(sc.high)}, {bands}"]]}
