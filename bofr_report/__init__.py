"""BOFR Inspect report renderer
=============================

The inspection report, kept out of :mod:`bofr_core` (which never imports
matplotlib or pyvista's plotting): ``report.pdf`` (reportlab),
``report.html`` (self-contained) and ``deviations.csv`` from a finished
:class:`bofr_core.pipeline.Inspection`. Needs the ``report`` extra
(``pip install -e '.[report]'``: reportlab, matplotlib) and pyvista, which
renders offscreen (EGL/OSMesa without a display).

Modules
-------
:mod:`bofr_report.tables`
    What the report says: verdict, tables, captions (pure data).
:mod:`bofr_report.render`
    The images (pyvista offscreen, matplotlib Agg).
:mod:`bofr_report.pdf`, :mod:`bofr_report.html`, :mod:`bofr_report.deviations`
    The three files.

Example
-------
>>> from bofr_core.pipeline import run_inspection
>>> from bofr_report import write_report
>>> insp = run_inspection("cad.ply", "scan.ply")          # doctest: +SKIP
>>> write_report(insp, "out", operator="J. Doe")          # doctest: +SKIP
{'report_pdf': PosixPath('out/report.pdf'), 'report_html': ..., 'deviations_csv': ...}
"""
from __future__ import annotations

import importlib.util
import time
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from bofr_core.errors import InputError

if TYPE_CHECKING:
    from bofr_core.measure.annotations import Annotations
    from bofr_core.pipeline import Inspection

REQUIRES = {"reportlab": "reportlab", "matplotlib": "matplotlib", "PIL": "pillow", "pyvista": "pyvista"}
"""Import name -> distribution of every package the renderer needs."""

# Fail at import, with the fix, rather than half-way through a report (the
# heavy modules themselves are imported lazily, when a report is written).
_missing = [dist for mod, dist in REQUIRES.items() if importlib.util.find_spec(mod) is None]
if _missing:
    raise ImportError(
        f"the report renderer needs {', '.join(_missing)}: install the report extra: pip install -e '.[report]'",
        name=next(mod for mod, dist in REQUIRES.items() if dist == _missing[0]),
    )

REPORT_FILES = {"report_pdf": "report.pdf", "report_html": "report.html", "deviations_csv": "deviations.csv"}
"""Key returned by :func:`write_report` -> file name in the output directory."""


def write_report(
    inspection: Inspection,
    outdir: Path | str,
    *,
    operator: str = "",
    part_name: Optional[str] = None,
    timings: Optional[dict[str, float]] = None,
    annotations: Optional[Annotations] = None,
) -> dict[str, Path]:
    """Write ``report.pdf``, ``report.html`` and ``deviations.csv`` as one unit
    (:func:`bofr_core.staging.staged_folder`; the folder's other files are kept).

    Parameters
    ----------
    inspection : bofr_core.pipeline.Inspection
        A finished inspection: its shown member is reported.
    outdir : path
        Output directory (created if missing).
    operator : str
        Operator name for the header; the sign-off line stays blank when empty.
    part_name : str, optional
        Part name for the header; default the CAD file's stem.
    timings : dict, optional
        Receives the seconds spent per part: ``data_s``, ``images_3d_s``,
        ``images_plots_s``, ``pdf_s``, ``html_s``, ``csv_s``, ``write_s``,
        ``total_s``.
    annotations : bofr_core.measure.annotations.Annotations, optional
        The colour scale, probes and sections to show; default the
        inspection's requests (``settings.colour_scale``, ``probes``,
        ``sections``) resolved on its shown member.

    Returns
    -------
    dict
        ``report_pdf``, ``report_html``, ``deviations_csv`` -> path written.

    Raises
    ------
    InputError
        The output directory is a file, or a report file would overwrite an
        input mesh, or a file cannot be written.
    """
    from bofr_core.files import atomic_write_bytes, atomic_write_text
    from bofr_core.measure.annotations import resolve
    from bofr_core.staging import check_output_dir, staged_folder

    from .deviations import deviations_csv
    from .html import build_html
    from .pdf import build_pdf
    from .render import render_images
    from .tables import report_data

    t_all = time.perf_counter()
    tm: dict[str, float] = {}
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output directory {out} exists and is not a directory: choose another")
    paths = {k: out / name for k, name in REPORT_FILES.items()}
    protected = {Path(i.path).resolve() for i in (inspection.cad_info, inspection.scan_info) if i.path}
    for p in paths.values():
        if p.resolve() in protected:
            raise InputError(f"refusing to overwrite the input file {p}: choose another output directory")
    check_output_dir(out)  # before the rendering: a folder that cannot be written fails now

    t0 = time.perf_counter()
    ann = annotations if annotations is not None else resolve(inspection)
    data = report_data(inspection, operator=operator, part_name=part_name, annotations=ann)
    tm["data_s"] = time.perf_counter() - t0
    images = render_images(inspection, n_region_labels=data.n_region_labels, timings=tm, annotations=ann)
    t0 = time.perf_counter()
    pdf = build_pdf(data, images)
    tm["pdf_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    html = build_html(data, images)
    tm["html_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    csv = deviations_csv(inspection)
    tm["csv_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # The three files are one unit, with the results when called inside their write (``bofr inspect
    # --report``: bofr_core.session.write_outputs), otherwise swapped in beside the folder's other files.
    with staged_folder(out, owns=REPORT_FILES.values(), inputs=protected) as d:
        atomic_write_text(d / REPORT_FILES["deviations_csv"], csv)
        atomic_write_text(d / REPORT_FILES["report_html"], html)
        atomic_write_bytes(d / REPORT_FILES["report_pdf"], pdf)
    tm["write_s"] = time.perf_counter() - t0
    tm["total_s"] = time.perf_counter() - t_all
    if timings is not None:
        timings.update(tm)
    return paths


__all__ = ["write_report", "REPORT_FILES"]
