"""Report plots
============

The report's 2-D pictures as PNG bytes, drawn with matplotlib's Agg canvas
(``matplotlib.figure.Figure``, never ``pyplot``, so a GUI's pyplot backend is
not touched): the Pareto front of the search and the deviation histogram,
coloured on the maps' scale. The 3-D maps are in :mod:`bofr_report.render`.
"""
from __future__ import annotations

import io
import math
from typing import Any, Optional

import numpy as np

from bofr_core.measure.annotations import resolve
from bofr_core.measure.colour_scale import ColourScale

ZONE_GREEN = "#2b9e3e"


def _figure(w: float, h: float) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=160)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _fig_png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=160, bbox_inches="tight", pad_inches=0.05,
                metadata={"Software": None})
    return buf.getvalue()


def pareto_png(insp: Any) -> bytes:
    """The search's objective space: every evaluation coloured by QoS, the
    front as a line, the selected member ringed (PNG bytes)."""
    from bofr_core.search import CRITERIA_RESOLUTION

    from .tables import CRITERION_LABELS

    sr = insp.search
    ox, oy = sr.objectives
    evs = sr.evaluations
    fig, ax = _figure(6.4, 4.0)
    ok = [e for e in evs if e.ok and e.feasible and math.isfinite(e.value(ox)) and math.isfinite(e.value(oy))]
    infeasible = [e for e in evs if e.ok and not e.feasible]
    n_failed = sum(1 for e in evs if not e.ok)
    if ok:
        x = np.array([e.value(ox) for e in ok])
        y = np.array([e.value(oy) for e in ok])
        q = np.array([e.qos for e in ok])
        sc = ax.scatter(x, y, c=q, cmap="viridis", s=28, edgecolors="0.25", linewidths=0.4, zorder=3,
                        label="evaluation")
        cb = fig.colorbar(sc, ax=ax, pad=0.02)
        cb.set_label("QoS (% of vertices beyond the noise)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    if infeasible:
        ax.scatter([e.value(ox) for e in infeasible], [e.value(oy) for e in infeasible], marker="o",
                   facecolors="none", edgecolors="0.55", s=28, zorder=2, label="infeasible (elastic limit)")
    front = sorted((evs[i] for i in sr.pareto), key=lambda e: (e.value(ox), e.value(oy)))
    if front:
        ax.plot([e.value(ox) for e in front], [e.value(oy) for e in front], "-", color="#d62728", lw=1.4,
                zorder=4, label=f"Pareto front ({len(front)})")
    sel = evs[insp.selected]
    if math.isfinite(sel.value(ox)) and math.isfinite(sel.value(oy)):
        ax.scatter([sel.value(ox)], [sel.value(oy)], s=220, facecolors="none", edgecolors="black",
                   linewidths=2.0, zorder=5, label=f"selected #{sel.index}")
        ax.annotate(f"#{sel.index}", (sel.value(ox), sel.value(oy)), textcoords="offset points", xytext=(9, 7),
                    fontsize=8, fontweight="bold")
    for axis_name, values, setter in (
        (ox, [e.value(ox) for e in ok], ax.set_xscale),
        (oy, [e.value(oy) for e in ok], ax.set_yscale),
    ):
        v = np.asarray(values)
        if v.size >= 2 and np.all(v > 0) and v.max() / v.min() > 30:
            setter("log")
        elif v.size:  # a span below the criterion's resolution is drawn as one value, not stretched
            res = CRITERIA_RESOLUTION.get(axis_name, 0.0)
            if v.max() - v.min() < res:
                mid = 0.5 * (v.max() + v.min())
                (ax.set_xlim if setter == ax.set_xscale else ax.set_ylim)(mid - 0.6 * res, mid + 0.6 * res)
    ax.set_xlabel(CRITERION_LABELS.get(ox, ox), fontsize=9)
    ax.set_ylabel(CRITERION_LABELS.get(oy, oy), fontsize=9)
    ax.tick_params(labelsize=7.5)
    ax.grid(True, lw=0.4, alpha=0.5)
    title = f"{len(evs)} evaluations"
    if n_failed:
        title += f" ({n_failed} failed, not shown)"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7.5, loc="best", framealpha=0.9)
    return _fig_png(fig)


def histogram_png(insp: Any, scale: Optional[ColourScale] = None) -> bytes:
    """Histogram of the signed surface deviation with the tolerance zone, bars
    coloured on the maps' scale (PNG bytes)."""
    scale = scale if scale is not None else resolve(insp).scale
    dev = np.asarray(insp.defects.deviation, dtype=np.float64)
    dev = dev[np.isfinite(dev)]
    tol = float(insp.settings.tolerance)
    half = 0.5 * tol
    fig, ax = _figure(6.4, 4.0)
    lines_shown = True
    if dev.size:
        lo, hi = float(dev.min()), float(dev.max())
        if hi - lo < 1e-9:
            lo, hi = lo - 1e-3, hi + 1e-3
        edges = np.linspace(lo, hi, 61)
        counts, _ = np.histogram(dev, bins=edges)
        centers = 0.5 * (edges[:-1] + edges[1:])
        ax.bar(centers, counts, width=np.diff(edges), color=scale.hex_colours(centers), edgecolor="0.3",
               linewidth=0.3, align="center")
        log_y = counts.max() > 0.6 * counts.sum()  # one bin holds most: show the tails too
        if log_y:
            ax.set_yscale("log")
        reach = max(hi, -lo)
        if reach < 0.25 * half:
            # Far inside the zone: plot the data's own range (the zone lines
            # would squash it into one bar) and say where the zone is.
            span = 1.15 * reach
            lines_shown = False
        else:
            span = max(reach, half) * 1.12
        ax.set_xlim(-span, span)
        s = f"n = {dev.size}\nmean {dev.mean():+.4f} mm\nstd {dev.std(ddof=1) if dev.size > 1 else 0.0:.4f} mm\n" \
            f"min {lo:+.4f} mm\nmax {hi:+.4f} mm"
        if not lines_shown:
            s += f"\nall within 25 % of\nthe zone ±{half:.3f} mm"
        ax.text(0.02, 0.97, s, transform=ax.transAxes, va="top", ha="left", fontsize=7.5, family="monospace",
                bbox=dict(boxstyle="round", fc="white", ec="0.7"))
    if lines_shown:
        ax.axvspan(-half, half, color=ZONE_GREEN, alpha=0.10, lw=0)
        for xv in (-half, half):
            ax.axvline(xv, ls="--", color="black", lw=1.0)
        ax.text(half, 1.0, f" +{half:.3f}", transform=ax.get_xaxis_transform(), fontsize=7.5, va="bottom")
        ax.text(-half, 1.0, f"-{half:.3f} ", transform=ax.get_xaxis_transform(), fontsize=7.5, va="bottom",
                ha="right")
    ax.set_xlabel("Signed deviation (mm)", fontsize=9)
    ax.set_ylabel("Vertices (log scale)" if dev.size and log_y else "Vertices", fontsize=9)
    ax.tick_params(labelsize=7.5)
    ax.grid(True, axis="y", lw=0.4, alpha=0.5)
    return _fig_png(fig)
