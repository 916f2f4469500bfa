"""Batch trend report
==================

``trend.pdf`` and ``trend.html`` of a batch (:class:`bofr_core.batch.BatchResult`):
for every feature an individuals (X) control chart across the parts, in batch
order -- centre line at the mean, control limits at +-3 sigma with sigma
estimated from the average moving range (``MR / d2``, ``d2 = 1.128``), and
the tolerance limits -- the process capability ``Cp`` and ``Cpk`` of each
feature from that same sigma, and the list of the parts that failed.

Features and their limits (mm, ``tol`` the profile tolerance range):
a hole's position deviation (upper limit half the position zone, one-sided:
``Cpk`` only), a contour zone's median (``+-tol / 2``) and the surface's
largest ``|deviation|`` (upper limit ``tol / 2``). Parts not inspected are
left out of the statistics and listed as failed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Sequence

import numpy as np

from bofr_core import __version__

from .tables import Table

if TYPE_CHECKING:
    from bofr_core.batch import BatchResult

D2 = 1.128
"""d2 of a moving range of two consecutive parts (the individuals chart's constant)."""
TREND_FILES = {"trend_pdf": "trend.pdf", "trend_html": "trend.html"}


@dataclass
class FeatureTrend:
    """One feature across the parts of a batch.

    Attributes
    ----------
    column : str
        Its ``summary.csv`` column (e.g. ``"H1_position_mm"``).
    label : str
        Readable name with unit.
    serials : list of str
        The inspected parts, in batch order.
    values : ndarray, shape (n,)
        The feature per part, mm (NaN where a part lacks it).
    lsl, usl : float or None
        Tolerance limits, mm (None: no such limit).
    mean, sigma, lcl, ucl : float
        Centre line, moving-range sigma and the +-3 sigma control limits
        (NaN with fewer than two values).
    cp, cpk : float or None
        Capability from ``sigma``: ``(usl - lsl) / 6 sigma`` (both limits
        only) and ``min(usl - mean, mean - lsl) / 3 sigma``; None when sigma
        is zero or unknown, or the limit is missing.
    """

    column: str
    label: str
    serials: list[str]
    values: np.ndarray
    lsl: Optional[float]
    usl: Optional[float]
    mean: float
    sigma: float
    lcl: float
    ucl: float
    cp: Optional[float]
    cpk: Optional[float]

    @property
    def n(self) -> int:
        """Parts with a value."""
        return int(np.count_nonzero(np.isfinite(self.values)))

    @property
    def out_of_control(self) -> list[int]:
        """Indices of the parts beyond the control limits."""
        v = self.values
        with np.errstate(invalid="ignore"):
            return np.nonzero(np.isfinite(v) & ((v > self.ucl) | (v < self.lcl)))[0].tolist()

    @property
    def out_of_tolerance(self) -> list[int]:
        """Indices of the parts beyond the tolerance limits."""
        v = self.values
        bad = np.zeros(len(v), dtype=bool)
        with np.errstate(invalid="ignore"):
            if self.usl is not None:
                bad |= v > self.usl
            if self.lsl is not None:
                bad |= v < self.lsl
        return np.nonzero(bad & np.isfinite(v))[0].tolist()


def individuals(values: np.ndarray) -> tuple[float, float]:
    """Mean and moving-range sigma (``mean |x_i - x_{i-1}| / 1.128``) of the
    finite values in order; NaN sigma with fewer than two."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(np.mean(np.abs(np.diff(v))) / D2)


def capability(mean: float, sigma: float, lsl: Optional[float], usl: Optional[float]
               ) -> tuple[Optional[float], Optional[float]]:
    """``(Cp, Cpk)``; None where undefined (see :class:`FeatureTrend`)."""
    if not (math.isfinite(sigma) and sigma > 0 and math.isfinite(mean)):
        return None, None
    cp = (usl - lsl) / (6.0 * sigma) if lsl is not None and usl is not None else None
    sides = [x for x in ((usl - mean) if usl is not None else None, (mean - lsl) if lsl is not None else None)
             if x is not None]
    return cp, (min(sides) / (3.0 * sigma) if sides else None)


def _label_and_limits(col: str, tol: float, ptol: float) -> Optional[tuple[str, Optional[float], Optional[float]]]:
    if col.endswith("_position_mm"):
        return f"{col[:-12]} position deviation (mm)", None, 0.5 * ptol
    if col.endswith("_median_mm"):
        return f"Zone {col[:-10]} median (mm)", -0.5 * tol, 0.5 * tol
    if col == "surface_absmax_mm":
        return "Surface largest |deviation| (mm)", None, 0.5 * tol
    return None


def feature_trends(batch: BatchResult) -> list[FeatureTrend]:
    """Every charted feature of a batch with its statistics, in summary-column order."""
    from bofr_core.batch import feature_columns

    parts = [p for p in batch.parts if p.verdict != "ERROR"]
    serials = [p.serial for p in parts]
    out = []
    for col in feature_columns(parts):
        spec = _label_and_limits(col, batch.tolerance, batch.position_tolerance)
        if spec is None:
            continue
        label, lsl, usl = spec
        v = np.array([p.features.get(col, float("nan")) for p in parts], dtype=np.float64)
        mean, sigma = individuals(v)
        cp, cpk = capability(mean, sigma, lsl, usl)
        out.append(FeatureTrend(col, label, serials, v, lsl, usl, mean, sigma, mean - 3 * sigma, mean + 3 * sigma,
                                cp, cpk))
    return out


# ============================================================== images
def chart_png(tr: FeatureTrend) -> bytes:
    """The individuals chart of one feature (PNG bytes)."""
    from .render import FAIL_COLOR, _fig_png, _figure

    fig, ax = _figure(7.2, 2.35)
    x = np.arange(1, len(tr.values) + 1)
    ok = np.isfinite(tr.values)
    ax.plot(x[ok], tr.values[ok], "-", color="0.6", lw=0.8, zorder=2)
    ax.scatter(x[ok], tr.values[ok], s=16, color="#1f5fa8", zorder=3, label="part")
    for idx, style in ((tr.out_of_control, dict(s=34, color="#f28e2b", label="beyond ±3σ")),
                       (tr.out_of_tolerance, dict(s=60, marker="x", color=FAIL_COLOR, label="out of tolerance"))):
        if idx:
            ax.scatter(x[idx], tr.values[idx], zorder=4, **style)
    if math.isfinite(tr.mean):
        ax.axhline(tr.mean, color="#1f5fa8", lw=1.0, label=f"mean {tr.mean:+.4f}")
    if math.isfinite(tr.sigma):
        ax.axhline(tr.ucl, color="#1f5fa8", lw=0.8, ls="--", label=f"±3σ (σ {tr.sigma:.4f}, moving range)")
        ax.axhline(tr.lcl, color="#1f5fa8", lw=0.8, ls="--")
    for lim, name in ((tr.usl, "USL"), (tr.lsl, "LSL")):
        if lim is not None:
            ax.axhline(lim, color=FAIL_COLOR, lw=1.1, label=f"{name} {lim:+.3f}")
    ax.set_xlim(0.5, len(x) + 0.5)
    ax.set_xticks(x)
    ax.set_xticklabels(tr.serials, rotation=90 if len(x) > 12 else 0, fontsize=6.5)
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(True, lw=0.4, alpha=0.5)
    cap = f"Cp {_cap(tr.cp)}   Cpk {_cap(tr.cpk)}   n {tr.n}"
    ax.set_title(f"{tr.label}    {cap}", fontsize=8.5, loc="left")
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.9)
    return _fig_png(fig)


# ============================================================== tables
def _cap(x: Optional[float]) -> str:
    if x is None:
        return "n/a"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def _mm(x: Optional[float]) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:+.4f}"


def capability_table(trends: Sequence[FeatureTrend]) -> Table:
    """Cp/Cpk per feature; a row is out (False) when Cpk < 1.33 or a part is out of tolerance."""
    rows, status = [], []
    for t in trends:
        rows.append([t.label.replace(" (mm)", ""), str(t.n), _mm(t.mean), _mm(t.sigma).lstrip("+"), _mm(t.lcl),
                     _mm(t.ucl), _mm(t.lsl), _mm(t.usl), _cap(t.cp), _cap(t.cpk), str(len(t.out_of_control)),
                     str(len(t.out_of_tolerance))])
        status.append(None if t.cpk is None else bool(t.cpk >= 1.33 and not t.out_of_tolerance))
    return Table("capability", "Process capability per feature",
                 ["Feature", "n", "Mean", "σ (MR)", "LCL", "UCL", "LSL", "USL", "Cp", "Cpk", "Beyond ±3σ",
                  "Out of tol."], rows, status=status, align=["l"] + ["r"] * 11,
                 widths=[2.1, 0.4, 0.95, 0.85, 0.95, 0.95, 0.95, 0.95, 0.75, 0.75, 1.0, 0.9],
                 note="mm. σ from the average moving range (MR/1.128); control limits mean ± 3σ; "
                      "Cp = (USL - LSL)/6σ, Cpk = min(USL - mean, mean - LSL)/3σ; rows with Cpk < 1.33 are marked.",
                 empty="No feature was measured on any part.")


def failed_table(batch: BatchResult) -> Table:
    """The parts that did not pass, with why."""
    rows = [[p.serial, p.verdict, "; ".join(p.failures) if p.failures else p.error] for p in batch.failed]
    return Table("failed", "Failed parts", ["Serial", "Verdict", "Why"], rows, status=[False] * len(rows),
                 align=["l", "l", "l"], widths=[1.0, 0.7, 6.0],
                 note="FAIL: a feature out of tolerance; ERROR: not inspected (the file or the registration failed).",
                 empty="Every part passed.")


def _header(batch: BatchResult) -> tuple[str, str]:
    c = batch.counts()
    line = f"{c['parts']} parts: {c['passed']} pass, {c['failed']} fail, {c['not_inspected']} not inspected"
    meta = (f"CAD {Path(batch.cad).name} · {time.strftime('%Y-%m-%d %H:%M')} · BOFR Inspect {__version__} · "
            f"tolerance {batch.tolerance:g} mm · all lengths in mm")
    return line, meta


# ============================================================== documents
def build_trend_pdf(batch: BatchResult, trends: Sequence[FeatureTrend], charts: Sequence[bytes]) -> bytes:
    """The trend report as PDF bytes (A4: summary, capability, failed parts, then the charts)."""
    import io

    from reportlab.lib.colors import HexColor
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.units import mm
    from reportlab.platypus import KeepTogether, PageBreak, SimpleDocTemplate, Spacer

    from .pdf import RULE, _image, _p, _styles, fonts, table_flowable

    st, f = _styles(), fonts()
    page_w, _ = A4
    margin = 14 * mm
    width = page_w - 2 * margin
    line, meta = _header(batch)

    def on_page(canv: Any, doc: Any) -> None:
        canv.saveState()
        canv.setStrokeColor(HexColor(RULE))
        canv.line(margin, 11 * mm, page_w - margin, 11 * mm)
        canv.setFont(f["regular"], 6.8)
        canv.setFillColor(HexColor("#555555"))
        canv.drawString(margin, 7.5 * mm, f"Batch trend · {meta}")
        canv.drawRightString(page_w - margin, 7.5 * mm, f"page {doc.page}")
        canv.restoreState()

    buf = io.BytesIO()
    doc = SimpleDocTemplate(buf, pagesize=A4, leftMargin=margin, rightMargin=margin, topMargin=13 * mm,
                            bottomMargin=15 * mm, title=f"Batch trend: {Path(batch.cad).stem}",
                            author="BOFR Inspect", creator=f"BOFR Inspect {__version__}")
    story: list[Any] = [_p("Batch trend report", st["title"]), _p(f"Part: {Path(batch.cad).stem}", st["subtitle"]),
                        _p(meta, st["note"]), Spacer(1, 4), _p(line, st["sentence"])]
    story += [_p(failed_table(batch).title, st["h2"])] + table_flowable(failed_table(batch), width, st)
    cap = capability_table(trends)
    story += [_p(cap.title, st["h2"])] + table_flowable(cap, width, st)
    if trends:
        story += [PageBreak(), _p("Individuals control charts", st["h1"])]
    for t, png in zip(trends, charts):
        story.append(KeepTogether([_image(png, width, 62 * mm), Spacer(1, 3)]))
    doc.build(story, onFirstPage=on_page, onLaterPages=on_page)
    return buf.getvalue()


def build_trend_html(batch: BatchResult, trends: Sequence[FeatureTrend], charts: Sequence[bytes]) -> str:
    """The trend report as one self-contained HTML page."""
    from html import escape

    from .html import CSS, data_uri, table_html

    line, meta = _header(batch)
    figs = "".join(f'<figure id="chart-{escape(t.column)}"><img src="{data_uri(png)}" '
                   f'alt="individuals chart of {escape(t.label)}"></figure>' for t, png in zip(trends, charts))
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f'<meta name="generator" content="BOFR Inspect {__version__}">',
        f"<title>Batch trend: {escape(Path(batch.cad).stem)}</title>", f"<style>{CSS}</style></head><body>",
        '<header class="top"><div><h1>Batch trend report</h1>',
        f'<div class="part">Part: {escape(Path(batch.cad).stem)}</div><div class="meta">{escape(meta)}</div>',
        "</div></header>", f'<p class="sentence">{escape(line)}</p>',
        f"<h3>{escape(failed_table(batch).title)}</h3>", table_html(failed_table(batch)),
        f"<h3>{escape(capability_table(trends).title)}</h3>", table_html(capability_table(trends)),
        '<section class="page" id="charts"><h2>Individuals control charts</h2>', figs, "</section>",
        f"<footer>Batch trend · {escape(meta)}</footer>", "</body></html>",
    ]
    return "\n".join(parts) + "\n"


def write_trend(batch: BatchResult, outdir: Optional[Path | str] = None) -> dict[str, Path]:
    """Write ``trend.pdf`` and ``trend.html`` (atomically) into ``outdir``
    (default the batch folder).

    Returns
    -------
    dict
        ``trend_pdf``, ``trend_html`` -> path written.
    """
    from bofr_core.files import atomic_write_bytes, atomic_write_text

    out = Path(outdir if outdir is not None else batch.outdir)
    out.mkdir(parents=True, exist_ok=True)
    trends = feature_trends(batch)
    charts = [chart_png(t) for t in trends]
    paths = {k: out / name for k, name in TREND_FILES.items()}
    atomic_write_bytes(paths["trend_pdf"], build_trend_pdf(batch, trends, charts))
    atomic_write_text(paths["trend_html"], build_trend_html(batch, trends, charts))
    return paths
