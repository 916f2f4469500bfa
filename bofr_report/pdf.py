"""PDF report
==========

:func:`build_pdf` lays out a :class:`~bofr_report.tables.ReportData` and its
images on A4 pages with reportlab: page 1 is the summary (header, verdict,
feature checks, inputs with SHA-256, settings, sign-off), then the deviation
maps and histogram; the defect regions (image and table), holes and contour
zones; the registration (strain map, Pareto front, figures, every
evaluation). Every page has a footer with the part, the date, the software
version, "units mm" and "page i of n"; the PDF has bookmarks per section.

Text uses DejaVu Sans (shipped with matplotlib; embedded as a subset) so ±, Ø,
µ, ² print on every viewer; Helvetica is the fallback.
"""
from __future__ import annotations

import io
import os
import struct
from typing import Any, Optional
from xml.sax.saxutils import escape

from .tables import ReportData, Table

_FONTS: Optional[dict[str, str]] = None

PASS_HEX = "#2b9e3e"
FAIL_HEX = "#d62728"
INK = "#1a1a1a"
RULE = "#b0b0b0"
HEAD_BG = "#e6e9ee"


def fonts() -> dict[str, str]:
    """Register the report fonts once; names of regular, bold and mono."""
    global _FONTS
    if _FONTS is not None:
        return _FONTS
    from reportlab.pdfbase import pdfmetrics
    from reportlab.pdfbase.ttfonts import TTFont

    names = {"regular": "Helvetica", "bold": "Helvetica-Bold", "mono": "Courier"}
    try:
        import matplotlib

        d = os.path.join(matplotlib.get_data_path(), "fonts", "ttf")
        files = {"regular": "DejaVuSans.ttf", "bold": "DejaVuSans-Bold.ttf", "mono": "DejaVuSansMono.ttf"}
        for key, fn in files.items():
            name = "BofrDejaVu-" + key
            pdfmetrics.registerFont(TTFont(name, os.path.join(d, fn)))
            names[key] = name
        from reportlab.lib.fonts import addMapping

        addMapping(names["regular"], 0, 0, names["regular"])
        addMapping(names["regular"], 1, 0, names["bold"])
        addMapping(names["regular"], 0, 1, names["regular"])
        addMapping(names["regular"], 1, 1, names["bold"])
    except Exception:  # no DejaVu: the built-in fonts still work (fewer glyphs)
        names = {"regular": "Helvetica", "bold": "Helvetica-Bold", "mono": "Courier"}
    _FONTS = names
    return names


def png_size(png: bytes) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's IHDR chunk."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    w, h = struct.unpack(">II", png[16:24])
    return int(w), int(h)


def _styles() -> dict[str, Any]:
    from reportlab.lib.colors import HexColor
    from reportlab.lib.styles import ParagraphStyle

    f = fonts()
    ink = HexColor(INK)
    base = ParagraphStyle("base", fontName=f["regular"], fontSize=8.5, leading=11, textColor=ink)
    return {
        "base": base,
        "title": ParagraphStyle("title", parent=base, fontName=f["bold"], fontSize=17, leading=21),
        "subtitle": ParagraphStyle("subtitle", parent=base, fontSize=11, leading=14, textColor=HexColor("#444444")),
        "h1": ParagraphStyle("h1", parent=base, fontName=f["bold"], fontSize=12.5, leading=16, spaceBefore=4,
                             spaceAfter=5),
        "h2": ParagraphStyle("h2", parent=base, fontName=f["bold"], fontSize=10, leading=13, spaceBefore=6,
                             spaceAfter=3),
        "cell": ParagraphStyle("cell", parent=base, fontSize=7.3, leading=9),
        "cellr": ParagraphStyle("cellr", parent=base, fontSize=7.3, leading=9, alignment=2),
        "cellh": ParagraphStyle("cellh", parent=base, fontName=f["bold"], fontSize=7.3, leading=9),
        "cellhr": ParagraphStyle("cellhr", parent=base, fontName=f["bold"], fontSize=7.3, leading=9, alignment=2),
        "mono": ParagraphStyle("mono", parent=base, fontName=f["mono"], fontSize=6.6, leading=8.5),
        "note": ParagraphStyle("note", parent=base, fontSize=7, leading=9, textColor=HexColor("#555555"),
                               spaceBefore=2),
        "caption": ParagraphStyle("caption", parent=base, fontSize=7.3, leading=9.2,
                                  textColor=HexColor("#444444"), spaceBefore=2, spaceAfter=6),
        "verdict": ParagraphStyle("verdict", parent=base, fontName=f["bold"], fontSize=30, leading=34,
                                  alignment=1, textColor=HexColor("#ffffff")),
        "verdict_small": ParagraphStyle("verdict_small", parent=base, fontSize=8, leading=10, alignment=1,
                                        textColor=HexColor("#ffffff")),
        "sentence": ParagraphStyle("sentence", parent=base, fontName=f["bold"], fontSize=10, leading=13,
                                   spaceBefore=4, spaceAfter=4),
        "warn": ParagraphStyle("warn", parent=base, fontSize=7.5, leading=9.5, textColor=HexColor("#7a4b00")),
    }


def _p(text: str, style: Any) -> Any:
    from reportlab.platypus import Paragraph

    return Paragraph(escape(str(text)), style)


def table_flowable(t: Table, width: float, st: dict[str, Any], mono_cols: tuple[int, ...] = ()) -> list[Any]:
    """Heading-less flowables of one report table: the grid and its note."""
    from reportlab.lib.colors import HexColor
    from reportlab.platypus import Table as RLTable
    from reportlab.platypus import TableStyle

    flow: list[Any] = []
    if not t.rows:
        flow.append(_p(t.empty, st["base"]))
        if t.note:
            flow.append(_p(t.note, st["note"]))
        return flow
    total = float(sum(t.widths))
    col_w = [width * w / total for w in t.widths]
    head = [_p(c, st["cellhr"] if a == "r" else st["cellh"]) for c, a in zip(t.columns, t.align)]
    body = []
    for row in t.rows:
        cells = []
        for j, (c, a) in enumerate(zip(row, t.align)):
            if j in mono_cols:
                cells.append(_p(c, st["mono"]))
            elif c in ("PASS", "FAIL"):
                color = PASS_HEX if c == "PASS" else FAIL_HEX
                cells.append(_p_markup(f'<font color="{color}"><b>{c}</b></font>', st["cell"]))
            else:
                cells.append(_p(c, st["cellr"] if a == "r" else st["cell"]))
        body.append(cells)
    grid = RLTable([head] + body, colWidths=col_w, repeatRows=1, hAlign="LEFT")
    style = [
        ("BACKGROUND", (0, 0), (-1, 0), HexColor(HEAD_BG)),
        ("LINEBELOW", (0, 0), (-1, 0), 0.8, HexColor("#7f8894")),
        ("LINEBELOW", (0, 1), (-1, -1), 0.25, HexColor(RULE)),
        ("VALIGN", (0, 0), (-1, -1), "MIDDLE"),
        ("TOPPADDING", (0, 0), (-1, -1), 1.6),
        ("BOTTOMPADDING", (0, 0), (-1, -1), 1.6),
        ("LEFTPADDING", (0, 0), (-1, -1), 3),
        ("RIGHTPADDING", (0, 0), (-1, -1), 3),
    ]
    for i, ok in enumerate(t.status, start=1):
        if ok is False:
            style.append(("BACKGROUND", (0, i), (-1, i), HexColor("#fde8e8")))
    grid.setStyle(TableStyle(style))
    flow.append(grid)
    if t.note:
        flow.append(_p(t.note, st["note"]))
    return flow


def _p_markup(markup: str, style: Any) -> Any:
    from reportlab.platypus import Paragraph

    return Paragraph(markup, style)


def _image(png: bytes, width: float, max_height: float) -> Any:
    from reportlab.platypus import Image

    w, h = png_size(png)
    dw = width
    dh = width * h / w
    if dh > max_height:
        dh = max_height
        dw = max_height * w / h
    img = Image(io.BytesIO(png), width=dw, height=dh)
    img.hAlign = "CENTER"
    return img


def build_pdf(data: ReportData, images: dict[str, bytes]) -> bytes:
    """The report as PDF bytes.

    Parameters
    ----------
    data : ReportData
    images : dict
        PNG bytes per key of :data:`bofr_report.render.IMAGE_KEYS` (missing
        keys are skipped).

    Returns
    -------
    bytes
    """
    from reportlab.lib.colors import HexColor
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.units import mm
    from reportlab.platypus import (BaseDocTemplate, CondPageBreak, Frame, PageBreak, PageTemplate, Paragraph,
                                    Spacer)
    from reportlab.platypus import Table as RLTable
    from reportlab.platypus import TableStyle

    st = _styles()
    f = fonts()
    page_w, page_h = A4
    margin = 14 * mm
    width = page_w - 2 * margin
    footer_text = (f"{data.part_name} · {data.title} · {data.created} · {data.software} · all lengths in mm")

    class Doc(BaseDocTemplate):
        def afterFlowable(self, flowable: Any) -> None:  # noqa: N802 (reportlab API)
            if isinstance(flowable, Paragraph) and getattr(flowable, "_bofr_heading", None):
                key, text, level = flowable._bofr_heading
                self.canv.bookmarkPage(key)
                self.canv.addOutlineEntry(text, key, level=level)

    def on_page(canv: Any, doc: Any) -> None:
        canv.saveState()
        canv.setStrokeColor(HexColor(RULE))
        canv.setLineWidth(0.4)
        canv.line(margin, 11 * mm, page_w - margin, 11 * mm)
        canv.setFont(f["regular"], 6.8)
        canv.setFillColor(HexColor("#555555"))
        canv.drawString(margin, 7.5 * mm, footer_text)
        canv.restoreState()

    from reportlab.pdfgen import canvas as rl_canvas

    class NumberedCanvas(rl_canvas.Canvas):
        """Second pass writes 'page i of n' once the page count is known."""

        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self._saved: list[dict] = []

        def showPage(self) -> None:  # noqa: N802 (reportlab API)
            self._saved.append(dict(self.__dict__))
            self._startPage()

        def save(self) -> None:
            n = len(self._saved)
            for state in self._saved:
                self.__dict__.update(state)
                self.setFont(f["regular"], 6.8)
                self.setFillColor(HexColor("#555555"))
                self.drawRightString(page_w - margin, 7.5 * mm, f"page {self._pageNumber} of {n}")
                super().showPage()
            super().save()

    buf = io.BytesIO()
    doc = Doc(buf, pagesize=A4, leftMargin=margin, rightMargin=margin, topMargin=13 * mm, bottomMargin=15 * mm,
              title=f"{data.title}: {data.part_name}", author=data.operator or "BOFR Inspect",
              subject=f"{data.part_name}: {data.verdict.word}", creator=data.software)
    frame = Frame(margin, 15 * mm, width, page_h - 28 * mm, id="body", leftPadding=0, rightPadding=0,
                  topPadding=0, bottomPadding=0)
    doc.addPageTemplates([PageTemplate(id="page", frames=[frame], onPage=on_page)])

    def heading(text: str, key: str, style: str = "h1", level: int = 0) -> Any:
        para = _p(text, st[style])
        para._bofr_heading = (key, text, level)
        return para

    story: list[Any] = []
    v = data.verdict
    vcolor = HexColor(PASS_HEX if v.passed else FAIL_HEX)

    # ---------------------------------------------------------------- page 1: summary
    title = [heading(data.title, "summary", "title"), _p(f"Part: {data.part_name}", st["subtitle"]),
             _p(f"{data.created} · {data.software}", st["note"])]
    badge = [_p(v.word + (" *" if v.provisional else ""), st["verdict"]),
             _p(f"{v.n_out} of {v.n_inspected} features out of tolerance", st["verdict_small"])]
    top = RLTable([[title, badge]], colWidths=[width - 52 * mm, 52 * mm])
    top.setStyle(TableStyle([
        ("VALIGN", (0, 0), (-1, -1), "MIDDLE"),
        ("BACKGROUND", (1, 0), (1, 0), vcolor),
        ("TOPPADDING", (1, 0), (1, 0), 8), ("BOTTOMPADDING", (1, 0), (1, 0), 8),
        ("LEFTPADDING", (0, 0), (0, 0), 0),
    ]))
    story += [top, Spacer(1, 4), _p(v.sentence, st["sentence"])]
    story += table_flowable(data.summary, width, st)
    if data.warnings:
        story.append(Spacer(1, 4))
        warn = [[_p("Warnings", st["h2"])]] + [[_p("• " + w, st["warn"])] for w in data.warnings]
        wt = RLTable(warn, colWidths=[width])
        wt.setStyle(TableStyle([("BACKGROUND", (0, 0), (-1, -1), HexColor("#fff4df")),
                                ("BOX", (0, 0), (-1, -1), 0.5, HexColor("#e0a030"))]))
        story.append(wt)
    story += [Spacer(1, 4), _p(data.header.title, st["h2"])]
    story += table_flowable(data.header, width, st)
    story += [_p(data.inputs.title, st["h2"])]
    story += table_flowable(data.inputs, width, st, mono_cols=(3,))
    half = (width - 6 * mm) / 2
    left = [_p(data.settings.title, st["h2"])] + table_flowable(data.settings, half, st)
    right = [_p(data.surface.title, st["h2"])] + table_flowable(data.surface, half, st)
    pair = RLTable([[left, right]], colWidths=[half + 3 * mm, half + 3 * mm])
    pair.setStyle(TableStyle([("VALIGN", (0, 0), (-1, -1), "TOP"), ("LEFTPADDING", (0, 0), (-1, -1), 0),
                              ("RIGHTPADDING", (0, 0), (-1, -1), 3 * mm)]))
    story.append(pair)
    sign = RLTable([[_p("Operator: " + (data.operator or ""), st["base"]), _p("Signature:", st["base"]),
                     _p("Date:", st["base"])]], colWidths=[width * 0.4, width * 0.35, width * 0.25],
                   rowHeights=[13 * mm])
    sign.setStyle(TableStyle([("LINEABOVE", (0, 0), (-1, 0), 0.5, HexColor(RULE)), ("VALIGN", (0, 0), (-1, -1), "TOP"),
                              ("LEFTPADDING", (0, 0), (-1, -1), 0)]))
    story += [CondPageBreak(18 * mm), Spacer(1, 6), sign]

    # ---------------------------------------------------------------- deviation maps
    story.append(PageBreak())
    story.append(heading("1  Surface deviation", "deviation"))
    if "deviation_top" in images:
        story += [_image(images["deviation_top"], width, 118 * mm), _p(data.captions["deviation_top"], st["caption"])]
    cells = []
    for key in ("deviation_iso", "histogram"):
        if key in images:
            cells.append([_image(images[key], half, 70 * mm), _p(data.captions[key], st["caption"])])
    if cells:
        row = RLTable([cells], colWidths=[width / len(cells)] * len(cells))
        row.setStyle(TableStyle([("VALIGN", (0, 0), (-1, -1), "TOP"), ("LEFTPADDING", (0, 0), (-1, -1), 2),
                                 ("RIGHTPADDING", (0, 0), (-1, -1), 2)]))
        story.append(row)
    # probes and cross-sections (when asked for), under the deviation maps
    if data.probes is not None:
        story += [CondPageBreak(40 * mm), heading("Probes", "probes", "h2", level=1)]
        story += table_flowable(data.probes, width, st)
    if data.sections is not None:
        story += [CondPageBreak(40 * mm), heading("Cross-sections", "sections", "h2", level=1)]
        story += table_flowable(data.sections, width, st)
    for i, name in enumerate(data.section_names):
        key = f"section_{i}"
        if key in images:
            story += [CondPageBreak(110 * mm), heading(f"Section {name}", key, "h2", level=1),
                      _image(images[key], width, 100 * mm), _p(data.captions.get(key, ""), st["caption"])]

    # ---------------------------------------------------------------- features
    story.append(PageBreak())
    story.append(heading("2  Defect regions", "regions"))
    if "defects" in images:
        story += [_image(images["defects"], width, 100 * mm), _p(data.captions["defects"], st["caption"])]
    story += table_flowable(data.regions, width, st)
    story.append(CondPageBreak(35 * mm))
    story.append(heading("3  Holes", "holes"))
    story += table_flowable(data.holes, width, st)
    story.append(CondPageBreak(30 * mm))
    story.append(heading("4  Contour zones", "contours"))
    story += table_flowable(data.contours, width, st)

    # ---------------------------------------------------------------- registration
    story.append(PageBreak())
    story.append(heading("5  Registration", "registration"))
    cells = []
    for key in ("strain", "pareto"):
        if key in images:
            cells.append([_image(images[key], half, 68 * mm), _p(data.captions[key], st["caption"])])
    if cells:
        row = RLTable([cells], colWidths=[width / len(cells)] * len(cells))
        row.setStyle(TableStyle([("VALIGN", (0, 0), (-1, -1), "TOP"), ("LEFTPADDING", (0, 0), (-1, -1), 2),
                                 ("RIGHTPADDING", (0, 0), (-1, -1), 2)]))
        story.append(row)
    story += table_flowable(data.registration, width, st)
    story.append(CondPageBreak(40 * mm))
    story.append(heading("6  Search evaluations", "evaluations"))
    story += table_flowable(data.evaluations, width, st)

    doc.build(story, canvasmaker=NumberedCanvas)
    return buf.getvalue()
