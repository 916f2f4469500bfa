"""Pareto figure
=============

The matplotlib side of the live Pareto plot (:mod:`app.pareto_plot`): an
immutable :class:`PlotState` snapshot and :class:`ParetoFigure`, which draws a
state with the Agg renderer into a :class:`Frame` (an image plus where each
point is, for picking). A figure is used by one render thread at a time and
never by the GUI thread; no pyplot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import LogFormatter, NullFormatter, ScalarFormatter
from PySide6.QtGui import QImage

LABELS = {"hausdorff": "Hausdorff distance (mm)", "strain": "strain (-)", "stretch": "stretch (mm)",
          "fit": "robust fit distance (mm)"}
#: Keys of an evaluation record that are not registrar parameters.
RECORD_KEYS = frozenset({"index", "hausdorff", "strain", "stretch", "qos", "fit", "max_vertex_strain", "seconds",
                         "iterations", "ok", "error", "feasible", "warm_start_from", "params"})


def objectives_of(method: str) -> tuple[str, str]:
    """The two plotted objectives of a method (BOFR-1 trades stretch, the others strain)."""
    from bofr_core.registration import get_method

    return get_method(method).objectives


def finite(x: object) -> bool:
    """A real, finite number (not None, not NaN)."""
    return isinstance(x, (int, float, np.floating, np.integer)) and math.isfinite(float(x))


def params_of(ev: dict, names: Optional[Sequence[str]] = None) -> dict:
    """The registrar parameters of an evaluation record (stored flat, under their
    own ``names``; without names, every numeric key that is not a known criterion)."""
    if isinstance(ev.get("params"), dict):
        return dict(ev["params"])
    if names:
        return {k: ev[k] for k in names if k in ev}
    return {k: v for k, v in ev.items() if k not in RECORD_KEYS and not k.endswith("_seconds") and finite(v)}


@dataclass(frozen=True)
class PlotState:
    """What one frame shows (an immutable snapshot handed to the render thread)."""

    evaluations: dict[int, dict] = field(default_factory=dict)
    front: tuple[int, ...] = ()
    selected: Optional[int] = None
    recommended: Optional[int] = None
    provisional: bool = True
    objectives: tuple[str, str] = ("hausdorff", "strain")

    def xy(self, index: Optional[int]) -> Optional[tuple[float, float]]:
        """Objective values of evaluation ``index``, or None when it has none."""
        ev = self.evaluations.get(index) if index is not None else None
        if ev is None:
            return None
        x, y = ev.get(self.objectives[0]), ev.get(self.objectives[1])
        if not (ev.get("ok", True) and finite(x) and finite(y)):
            return None
        return float(x), float(y)

    def points(self) -> tuple[list[int], list[int]]:
        """Indices of the plotted (feasible, infeasible) evaluations."""
        good = [i for i in sorted(self.evaluations) if self.xy(i) and self.evaluations[i].get("feasible", True)]
        bad = [i for i in sorted(self.evaluations) if self.xy(i) and not self.evaluations[i].get("feasible", True)]
        return good, bad

    def front_xy(self) -> np.ndarray:
        """The front's points sorted along the first objective, shape (k, 2)."""
        pts = sorted(p for p in (self.xy(i) for i in self.front) if p is not None)
        return np.array(pts, dtype=float).reshape(-1, 2)


@dataclass
class Frame:
    """A rendered image and where its points are (display pixels, origin bottom-left)."""

    image: QImage
    indices: list[int]
    display_xy: np.ndarray
    height_px: int
    ratio: float
    state: PlotState


class ParetoFigure:
    """The matplotlib figure; used by one render thread at a time, never by the GUI thread."""

    #: Fixed margins, logical pixels (left, bottom, right incl. colour bar, top): a layout
    #: engine ("constrained") triples the cost of a draw.
    MARGINS = (80, 44, 100, 20)
    COLORBAR_PX = (14, 12)  # width, gap to the axes

    def __init__(self) -> None:
        self.figure = Figure(figsize=(4.5, 3.6), dpi=100)
        self.canvas = FigureCanvasAgg(self.figure)
        ax = self.ax = self.figure.add_axes((0.1, 0.1, 0.7, 0.8))
        self.cax = self.figure.add_axes((0.85, 0.1, 0.03, 0.8))
        self.scatter = ax.scatter(np.empty(0), np.empty(0), c=np.empty(0), cmap="viridis_r", s=30, edgecolors="k",
                                  linewidths=0.4, zorder=3, vmin=0, vmax=1)
        self.bad = ax.plot([], [], "x", color="0.55", ms=6, zorder=2, label="infeasible")[0]
        self.front = ax.plot([], [], "-", color="tab:red", lw=1.4, zorder=2, label="Pareto front")[0]
        self.rec = ax.plot([], [], "*", color="gold", mec="k", ms=15, zorder=4, label="recommended")[0]
        self.sel = ax.plot([], [], "o", mfc="none", mec="tab:red", mew=2.0, ms=13, zorder=5, label="shown")[0]
        self.colorbar = self.figure.colorbar(self.scatter, cax=self.cax)
        self.colorbar.set_label("QoS: % of vertices beyond the noise")
        ax.grid(True, which="both", alpha=0.3)

    def render(self, s: PlotState, width: int, height: int, ratio: float) -> Frame:
        """Draw ``s`` at ``width`` x ``height`` logical pixels (device ratio ``ratio``)."""
        dpi = 100.0 * ratio
        width, height = max(width, 200), max(height, 150)
        self.figure.set_dpi(dpi)
        self.figure.set_size_inches(width * ratio / dpi, height * ratio / dpi)
        left, bottom, right, top = self.MARGINS
        cw, gap = self.COLORBAR_PX
        ax_w = width - left - right
        self.ax.set_position((left / width, bottom / height, ax_w / width, (height - bottom - top) / height))
        self.cax.set_position(((left + ax_w + gap) / width, bottom / height, cw / width,
                               (height - bottom - top) / height))
        ax = self.ax
        ax.set_xlabel(LABELS.get(s.objectives[0], s.objectives[0]))
        ax.set_ylabel(LABELS.get(s.objectives[1], s.objectives[1]))
        good, bad = s.points()
        gxy = np.array([s.xy(i) for i in good], dtype=float).reshape(-1, 2)
        bxy = np.array([s.xy(i) for i in bad], dtype=float).reshape(-1, 2)
        q = np.array([float(s.evaluations[i]["qos"]) if finite(s.evaluations[i].get("qos")) else np.nan
                      for i in good], dtype=float)
        self.scatter.set_offsets(gxy)
        self.scatter.set_array(q)
        if np.isfinite(q).any():
            lo, hi = float(np.nanmin(q)), float(np.nanmax(q))
            self.scatter.set_clim(lo, hi if hi > lo else lo + 1.0)
        self.bad.set_data(bxy[:, 0], bxy[:, 1])
        fxy = s.front_xy()
        self.front.set_data(fxy[:, 0], fxy[:, 1])
        for marker, idx in ((self.rec, s.recommended), (self.sel, s.selected)):
            p = s.xy(idx)
            marker.set_data([p[0]] if p else [], [p[1]] if p else [])
        self.rec.set_label("recommended so far" if s.provisional else "recommended")
        allxy = np.vstack([gxy, bxy])
        self._autoscale(allxy, s.objectives)
        handles = [a for a in (self.front, self.rec, self.sel, self.bad) if len(a.get_xdata())]
        legend = ax.get_legend()
        if legend is not None:
            legend.remove()
        if handles:
            ax.legend(handles=handles, fontsize=7, loc="upper right")
        self.canvas.draw()
        buf = np.asarray(self.canvas.buffer_rgba())
        h, w = buf.shape[:2]
        data = buf.tobytes()  # kept alive until the deep copy is made
        img = QImage(data, w, h, 4 * w, QImage.Format.Format_RGBA8888).copy()
        img.setDevicePixelRatio(ratio)
        disp = ax.transData.transform(allxy) if len(allxy) else np.empty((0, 2))
        return Frame(img, good + bad, np.asarray(disp, dtype=float), h, ratio, s)

    def _autoscale(self, xy: np.ndarray, objectives: Sequence[str] = ()) -> None:
        if not len(xy):
            return
        from bofr_core.search import CRITERIA_RESOLUTION  # spans below it are one value, not a trade-off

        floor = [CRITERIA_RESOLUTION.get(o, 0.0) for o in objectives] + [0.0, 0.0]
        # Plain-text tick labels: matplotlib's default mathtext labels ("10^{-5}", "x10^-4")
        # go through pyparsing, hundreds of ms of pure Python per new label.
        for k, (axis, set_scale, set_lim) in enumerate(((self.ax.xaxis, self.ax.set_xscale, self.ax.set_xlim),
                                                        (self.ax.yaxis, self.ax.set_yscale, self.ax.set_ylim))):
            lo, hi = float(np.min(xy[:, k])), float(np.max(xy[:, k]))
            log = lo > 0 and hi / lo > 20  # objectives spanning decades read better on log axes
            set_scale("log" if log else "linear")
            if log:
                set_lim(lo / 1.3, hi * 1.3)
                axis.set_major_formatter(LogFormatter(labelOnlyBase=True))
                axis.set_minor_formatter(NullFormatter())
            else:
                if hi - lo < floor[k]:
                    lo, hi = 0.5 * (lo + hi) - 0.5 * floor[k], 0.5 * (lo + hi) + 0.5 * floor[k]
                pad = (hi - lo) * 0.08 or max(abs(hi) * 0.1, 1e-9)
                set_lim(lo - pad, hi + pad)
                fmt = ScalarFormatter(useMathText=False)
                fmt.set_powerlimits((-3, 4))
                axis.set_major_formatter(fmt)
