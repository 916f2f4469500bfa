"""HTML report
===========

:func:`build_html` writes the same report as the PDF as one self-contained
HTML page: inline CSS, every image embedded as a ``data:image/png;base64`` URI,
no script and no external file, so it can be mailed or archived alone and
prints on A4 (``@media print`` page breaks per section).
"""
from __future__ import annotations

import base64
from html import escape
from .tables import ReportData, Table

CSS = """
:root { --pass: #2b9e3e; --fail: #d62728; --ink: #1a1a1a; --rule: #c8c8c8; --head: #e6e9ee; }
* { box-sizing: border-box; }
body { font-family: "DejaVu Sans", "Segoe UI", Helvetica, Arial, sans-serif; color: var(--ink);
       margin: 0 auto; max-width: 1120px; padding: 20px 28px 40px; font-size: 14px; line-height: 1.4; }
header.top { display: flex; justify-content: space-between; align-items: stretch; gap: 24px; }
header.top h1 { margin: 0 0 2px; font-size: 28px; }
header.top .part { font-size: 18px; color: #444; }
header.top .meta { font-size: 12px; color: #666; }
.badge { min-width: 220px; text-align: center; color: #fff; padding: 10px 18px; border-radius: 4px; }
.badge.pass { background: var(--pass); } .badge.fail { background: var(--fail); }
.badge .word { font-size: 44px; font-weight: bold; line-height: 1.1; }
.badge .count { font-size: 13px; }
.sentence { font-weight: bold; font-size: 16px; margin: 14px 0 8px; }
h2 { font-size: 20px; margin: 28px 0 8px; border-bottom: 2px solid #7f8894; padding-bottom: 3px; }
h3 { font-size: 15px; margin: 18px 0 6px; }
table { border-collapse: collapse; width: 100%; font-size: 12.5px; }
th { background: var(--head); text-align: left; border-bottom: 1.5px solid #7f8894; padding: 4px 6px; }
td { border-bottom: 1px solid var(--rule); padding: 3px 6px; vertical-align: middle; }
th.r, td.r { text-align: right; } td.mono { font-family: "DejaVu Sans Mono", Consolas, monospace;
  font-size: 11px; word-break: break-all; }
tr.out td { background: #fde8e8; }
td.PASS { color: var(--pass); font-weight: bold; } td.FAIL { color: var(--fail); font-weight: bold; }
p.note { font-size: 12px; color: #555; margin: 4px 0 10px; }
figure { margin: 8px 0 14px; } figure img { max-width: 100%; height: auto; display: block; margin: 0 auto; }
figcaption { font-size: 12px; color: #444; margin-top: 3px; }
.two { display: grid; grid-template-columns: 1fr 1fr; gap: 18px; align-items: start; }
.warn { background: #fff4df; border: 1px solid #e0a030; padding: 6px 12px; color: #7a4b00; margin: 10px 0; }
.sign { display: grid; grid-template-columns: 2fr 1.6fr 1fr; border-top: 1px solid var(--rule);
        margin-top: 24px; padding-top: 6px; min-height: 48px; }
footer { margin-top: 30px; font-size: 11px; color: #666; border-top: 1px solid var(--rule); padding-top: 6px; }
@media print { body { max-width: none; padding: 0; font-size: 11px; } section.page { break-before: page; }
               .two { gap: 8px; } }
"""


def data_uri(png: bytes) -> str:
    """``data:image/png;base64,...`` of PNG bytes."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def table_html(t: Table, mono_cols: tuple[int, ...] = ()) -> str:
    """One report table as HTML (plus its note)."""
    if not t.rows:
        out = f"<p>{escape(t.empty)}</p>"
        return out + (f'<p class="note">{escape(t.note)}</p>' if t.note else "")
    head = "".join(f'<th class="{a}">{escape(c)}</th>' for c, a in zip(t.columns, t.align))
    body = []
    for row, ok in zip(t.rows, t.status):
        cells = []
        for j, (c, a) in enumerate(zip(row, t.align)):
            cls = [a]
            if j in mono_cols:
                cls.append("mono")
            if c in ("PASS", "FAIL"):
                cls.append(c)
            cells.append(f'<td class="{" ".join(cls)}">{escape(c)}</td>')
        body.append(f'<tr class="{"out" if ok is False else ""}">' + "".join(cells) + "</tr>")
    html = f'<table id="table-{escape(t.key)}"><thead><tr>{head}</tr></thead><tbody>' + "".join(body) + \
        "</tbody></table>"
    if t.note:
        html += f'<p class="note">{escape(t.note)}</p>'
    return html


def _figure(images: dict[str, bytes], key: str, caption: str, alt: str) -> str:
    if key not in images:
        return ""
    return (f'<figure id="fig-{key}"><img src="{data_uri(images[key])}" alt="{escape(alt)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def annotation_html(data: ReportData, images: dict[str, bytes]) -> list[str]:
    """The probe table, the cross-section table and one figure per section (when asked for)."""
    parts = []
    for t in (data.probes, data.sections):
        if t is not None:
            parts += [f'<h3 id="{escape(t.key)}">{escape(t.title)}</h3>', table_html(t)]
    for i, name in enumerate(data.section_names):
        key = f"section_{i}"
        parts += [f"<h3>Section {escape(name)}</h3>",
                  _figure(images, key, data.captions.get(key, ""), f"cross-section {name}")]
    return parts


def build_html(data: ReportData, images: dict[str, bytes]) -> str:
    """The report as one self-contained HTML document (str); the same
    ``data`` and ``images`` as :func:`bofr_report.pdf.build_pdf`."""
    v = data.verdict
    c = data.captions
    e = escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f'<meta name="generator" content="{e(data.software)}">',
        f"<title>{e(data.title)}: {e(data.part_name)} ({v.word})</title>",
        f"<style>{CSS}</style></head><body>",
        '<header class="top"><div>',
        f"<h1>{e(data.title)}</h1>",
        f'<div class="part">Part: {e(data.part_name)}</div>',
        f'<div class="meta">{e(data.created)} · {e(data.software)} · all lengths in mm</div>',
        "</div>",
        f'<div class="badge {"pass" if v.passed else "fail"}" id="verdict">'
        f'<div class="word">{v.word}{" *" if v.provisional else ""}</div>'
        f'<div class="count">{v.n_out} of {v.n_inspected} features out of tolerance</div></div>',
        "</header>",
        f'<p class="sentence">{e(v.sentence)}</p>',
        table_html(data.summary),
    ]
    if data.warnings:
        parts.append('<div class="warn"><b>Warnings</b><ul>' +
                     "".join(f"<li>{e(w)}</li>" for w in data.warnings) + "</ul></div>")
    parts += [
        f"<h3>{e(data.header.title)}</h3>", table_html(data.header),
        f"<h3>{e(data.inputs.title)}</h3>", table_html(data.inputs, mono_cols=(3,)),
        '<div class="two"><div>', f"<h3>{e(data.settings.title)}</h3>", table_html(data.settings),
        "</div><div>", f"<h3>{e(data.surface.title)}</h3>", table_html(data.surface), "</div></div>",
        f'<div class="sign"><div>Operator: {e(data.operator)}</div><div>Signature:</div><div>Date:</div></div>',
        '<section class="page" id="deviation"><h2>1 Surface deviation</h2>',
        _figure(images, "deviation_top", c["deviation_top"], "deviation map, top view"),
        '<div class="two">',
        _figure(images, "deviation_iso", c["deviation_iso"], "deviation map, isometric view"),
        _figure(images, "histogram", c["histogram"], "deviation histogram"),
        "</div>",
        *annotation_html(data, images),
        "</section>",
        '<section class="page" id="features"><h2>2 Defect regions</h2>',
        _figure(images, "defects", c["defects"], "defect regions"),
        table_html(data.regions),
        f"<h2>3 {e(data.holes.title)}</h2>", table_html(data.holes),
        f"<h2>4 {e(data.contours.title)}</h2>", table_html(data.contours),
        "</section>",
        '<section class="page" id="registration"><h2>5 Registration</h2><div class="two">',
        _figure(images, "strain", c["strain"], "registration strain map"),
        _figure(images, "pareto", c["pareto"], "Pareto front"),
        "</div>", table_html(data.registration),
        f"<h3>6 {e(data.evaluations.title)}</h3>", table_html(data.evaluations),
        "</section>",
        f"<footer>{e(data.part_name)} · {e(data.title)} · {e(data.created)} · {e(data.software)} · "
        "all lengths in mm</footer>",
        "</body></html>",
    ]
    return "\n".join(p for p in parts if p) + "\n"
