"""Section figures
===============

One report figure per cross-section (matplotlib Agg, no pyplot): above, the
CAD profile in the section plane with the deviation whiskers along the CAD
normal, magnified and coloured on the maps' scale, the magnified scan profile
through their tips and the extremes labelled; below, the deviation along the
section with the tolerance zone.
"""
from __future__ import annotations

import numpy as np

from bofr_core.measure.colour_scale import ColourScale
from bofr_core.measure.sections import Section

from .render import _fig_png as _png


def _rgb(scale: ColourScale, values: np.ndarray) -> np.ndarray:
    return scale.colours(values).astype(np.float64) / 255.0


def section_png(section: Section, scale: ColourScale, *, width: float = 7.0, height: float = 3.9) -> bytes:
    """The section's figure as PNG bytes (see the module docstring)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=160)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[1.5, 1.0], hspace=0.12)
    ax = fig.add_subplot(gs[0])
    ax2 = fig.add_subplot(gs[1], sharex=ax)
    title = f"Section {section.name}: {section.plane.label}"
    if section.s.size == 0:
        ax.set_title(title, fontsize=9)
        ax.text(0.5, 0.5, "the plane does not cut the part", transform=ax.transAxes, ha="center", fontsize=9)
        return _png(fig)
    v = section.view()
    ok = section.measured
    dev = v["deviation"]
    ax.add_collection(LineCollection(v["cad"], colors="black", linewidths=1.3, zorder=3, label="CAD"))
    ax.add_collection(LineCollection(v["whiskers"][ok], colors=_rgb(scale, dev[ok]), linewidths=1.1, zorder=2))
    ax.plot(v["tips"][:, 0], v["tips"][:, 1], "-", color="#444444", lw=0.8, zorder=4,
            label=f"scan, deviation ×{v['amplification']:g}")
    ax.autoscale_view()
    ext = section.extremes()
    for key, va in (("max", "bottom"), ("min", "top")):
        e = ext[key]
        if e is None:
            continue
        tip = v["whiskers"][e["index"], 1]
        ax.plot([tip[0]], [tip[1]], "o", ms=4, color="black", zorder=5)
        ax.annotate(f"{key} {e['deviation']:+.3f} mm", tip, textcoords="offset points",
                    xytext=(0, 6 if va == "bottom" else -6), ha="center", va=va, fontsize=7, fontweight="bold")
    lo, hi = ax.get_ylim()
    pad = 0.25 * (hi - lo) if hi > lo else 1.0
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_ylabel("w (mm)", fontsize=8)
    ax.set_title(title, fontsize=9, loc="left")
    ax.legend(fontsize=6.5, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False,
              borderaxespad=0.1)
    ax.tick_params(labelsize=7, labelbottom=False)
    ax.grid(True, lw=0.3, alpha=0.5)

    u = v["u"]
    ax2.axhline(0.0, color="0.5", lw=0.6)
    ax2.plot(np.where(ok, u, np.nan), np.where(ok, dev, np.nan), "-", color="0.35", lw=0.7)
    ax2.scatter(u[ok], dev[ok], c=_rgb(scale, dev[ok]), s=6, zorder=3, edgecolors="none")
    tol = section.tolerance
    reach = float(np.max(np.abs(dev[ok]))) if ok.any() else 0.0
    if tol is not None and reach >= 0.125 * tol:  # else the zone lines would flatten the profile
        for y in (-0.5 * tol, 0.5 * tol):
            ax2.axhline(y, ls="--", color="black", lw=0.8)
        ax2.text(1.0, 0.5 * tol, f" ±{0.5 * tol:.3f}", transform=ax2.get_yaxis_transform(), fontsize=6.5,
                 va="center")
    note = "" if tol is None or reach >= 0.125 * tol else f"; all within a quarter of the zone ±{0.5 * tol:.3f} mm"
    ax2.set_xlabel("position along the section, u (mm)" + note, fontsize=8)
    ax2.set_ylabel("deviation (mm)", fontsize=8)
    ax2.tick_params(labelsize=7)
    ax2.grid(True, lw=0.3, alpha=0.5)
    return _png(fig)

