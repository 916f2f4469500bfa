"""Report images
=============

The report's pictures as PNG bytes: the signed deviation map (top and
isometric views, tolerance-banded diverging scale), the strain map and the
defect regions with callouts are rendered offscreen with pyvista (one reused
``Plotter(off_screen=True)``; with no X display VTK renders through EGL, or
OSMesa); the Pareto front and the deviation histogram are drawn with
matplotlib (:mod:`bofr_report.plots`, re-exported here).

The deviation scale
-------------------
The one :class:`~bofr_core.measure.colour_scale.ColourScale` the GUI draws
with too (``fill_lookup_table``): by default the tolerance preset, eight
bands of ``tol / 4`` over ``[-tol, +tol]``, green inside the zone
``+-tol / 2``; or the scale the inspection's settings ask for (``--scale``,
``--scale-range``, ``--scale-step``). The scan's outer edge is drawn as a
thick line coloured by the in-plane contour deviation on the same scale
(grey where it is an occlusion's or exclusion's rim: not measured), the CAD
contour as a thin black line; probes are numbered callouts, section planes
dark lines named at their start. The scan vertices the inspection left out
(clutter, and those excluded by hand) are drawn in the scale's *excluded*
grey on every map, where the GUI shows them (placed by the rigid alignment),
with a legend entry ``excluded (N vertices)``.
"""
from __future__ import annotations

import ctypes.util
import io
import os
from contextlib import contextmanager
from typing import Any, Iterator, Optional

import numpy as np

from bofr_core.measure.annotations import Annotations, resolve
from bofr_core.measure.colour_scale import ColourScale, fill_lookup_table

from .plots import ZONE_GREEN, _fig_png, _figure, histogram_png, pareto_png  # noqa: F401 (re-exported)

IMAGE_KEYS = ("deviation_top", "deviation_iso", "histogram", "strain", "defects", "pareto")
"""The images :func:`render_images` always returns, in report order (then
``section_0``, ``section_1``... for the requested cross-sections)."""
PROBE_COLOR = "#202020"
SECTION_COLOR = "#3d2b1f"

REGION_IN_COLOR = "#ffa726"
REGION_OUT_COLOR = "#d62728"
SURFACE_GREY = "#d9d9d9"
PASS_COLOR = "#1b6e2c"
FAIL_COLOR = "#d62728"

WINDOW_3D = (1500, 1000)
"""Pixel size of the 3D images (about 210 dpi across an A4 text width)."""


# =========================================================================== colours
def deviation_lut(scale: ColourScale) -> Any:
    """The pyvista lookup table of a colour scale (the GUI builds the same)."""
    import pyvista as pv

    return fill_lookup_table(pv.LookupTable(), scale)


def crop_white(rgb: np.ndarray, pad: int = 12) -> np.ndarray:
    """The image cropped to its non-white content plus ``pad`` pixels."""
    a = np.asarray(rgb)
    ink = np.any(a < 245, axis=2)
    rows, cols = np.nonzero(ink.any(axis=1))[0], np.nonzero(ink.any(axis=0))[0]
    if rows.size == 0:
        return a
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, a.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, a.shape[1])
    return a[r0:r1, c0:c1]


def _png(rgb: np.ndarray, crop: bool = True) -> bytes:
    """PNG bytes of an (h, w, 3) uint8 image (cropped to its content)."""
    from PIL import Image

    img = crop_white(rgb) if crop else rgb
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


# =========================================================================== offscreen pyvista
def _no_display() -> bool:
    return not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")


@contextmanager
def _headless_gl() -> Iterator[None]:
    """Prefer EGL (else OSMesa) while the render window is created when there is
    no display: VTK would otherwise try X first and log a warning."""
    key = "VTK_DEFAULT_OPENGL_WINDOW"
    if not _no_display() or os.environ.get(key):
        yield
        return
    choice = ("vtkEGLRenderWindow" if ctypes.util.find_library("EGL")
              else "vtkOSOpenGLRenderWindow" if ctypes.util.find_library("OSMesa") else None)
    if choice is None:
        yield
        return
    os.environ[key] = choice
    try:
        yield
    finally:
        os.environ.pop(key, None)


def _polydata(vertices: np.ndarray, faces: np.ndarray) -> Any:
    import pyvista as pv

    return pv.PolyData.from_regular_faces(np.asarray(vertices, dtype=np.float64), np.asarray(faces, np.int64))


def _top_axis(cad_vertices: np.ndarray) -> int:
    """The coordinate axis of the CAD's smallest extent: the 'top' view looks along it."""
    ext = np.ptp(cad_vertices, axis=0)
    return int(np.argmin(ext))


def _set_top_view(pl: Any, axis: int, bounds_points: np.ndarray, bar_fraction: float = 0.2) -> None:
    """Parallel top view along ``axis`` fitting ``bounds_points`` in the part of
    the window left of the scalar bar (``bar_fraction`` of the width)."""
    # Look down the thin axis from its positive side, with a conventional "up".
    if axis == 2:
        pl.view_xy()
    elif axis == 1:
        pl.view_xz(negative=True)
    else:
        pl.view_yz()
    pl.enable_parallel_projection()
    pl.reset_camera()
    cam = pl.camera
    d = np.asarray(cam.direction, dtype=np.float64)
    up = np.asarray(cam.up, dtype=np.float64)
    right = np.cross(d, up)
    p = np.asarray(bounds_points, dtype=np.float64)
    pu, pr = p @ up, p @ right
    w, h = float(np.ptp(pr)), float(np.ptp(pu))
    win_w, win_h = pl.window_size
    aspect = win_w / win_h
    usable = 1.0 - bar_fraction
    scale = 1.06 * max(0.5 * h, 0.5 * w / (aspect * usable), 1e-9)
    center = p.mean(axis=0) - (p @ right).mean() * right - (p @ up).mean() * up  # the along-view part
    c = center + 0.5 * (pr.min() + pr.max()) * right + 0.5 * (pu.min() + pu.max()) * up
    # Shift the part left so the scalar bar has the right-hand strip.
    c = c + right * (scale * aspect * bar_fraction)
    dist = float(np.linalg.norm(np.asarray(cam.position) - np.asarray(cam.focal_point)))
    cam.focal_point = tuple(c)
    cam.position = tuple(c - d * dist)
    cam.parallel_scale = scale


def _set_iso_view(pl: Any, axis: int) -> None:
    pl.disable_parallel_projection()
    up = np.zeros(3)
    up[axis] = 1.0
    d = np.ones(3)
    pl.view_vector(d, viewup=up)
    pl.reset_camera()
    pl.camera.zoom(1.25)


def _scalar_bar(title: str, fmt: str, n_labels: int, scale: float = 1.0) -> dict[str, Any]:
    """Vertical scalar bar on the right; ``scale`` enlarges the text for
    images printed at half width."""
    return dict(
        title=title, vertical=True, n_labels=n_labels, fmt=fmt, position_x=0.85 - 0.05 * (scale - 1.0),
        position_y=0.08, height=0.84, width=0.05, color="black", title_font_size=int(34 * scale),
        label_font_size=int(28 * scale), font_family="arial", bold=False,
    )


def _label(pl: Any, pts: np.ndarray, texts: list[str], color: str, font: int = 30) -> None:
    """Callouts: ``color`` text on a white box (readable on every band colour)."""
    if len(texts) == 0:
        return
    pl.add_point_labels(
        np.asarray(pts, dtype=np.float64).reshape(-1, 3), texts, font_size=font, text_color=color,
        shape_color="white", shape="rounded_rect", shape_opacity=0.88, point_color="black", point_size=8,
        render_points_as_spheres=True, always_visible=True, margin=4, bold=True,
    )


def _segments_poly(segments: np.ndarray) -> Any:
    """Line segments, shape (k, 2, 3), as one pyvista PolyData."""
    import pyvista as pv

    k = len(segments)
    lines = np.c_[np.full(k, 2), 2 * np.arange(k), 2 * np.arange(k) + 1].ravel()
    return pv.PolyData(np.asarray(segments, dtype=np.float64).reshape(-1, 3), lines=lines)


def excluded_mesh(insp: Any) -> tuple[Optional[Any], int]:
    """The scan vertices the inspection left out, as the GUI draws them: the
    faces they touch (a surface) and those on no face (points), at the input
    scan's positions after the rigid alignment; and how many (None, 0 without)."""
    import pyvista as pv

    from bofr_core.scan_part import registered_output

    iso = getattr(insp, "isolation", None)
    if iso is None or not iso.n_excluded or getattr(insp, "input_scan", None) is None:
        return None, 0
    mesh, _ = registered_output(insp, {})
    out = np.asarray(iso.excluded, dtype=bool)
    f = np.asarray(mesh.faces, dtype=np.int64)
    touched = out[f].any(axis=1) if len(f) else np.zeros(0, dtype=bool)
    on_face = np.zeros(len(out), dtype=bool)
    on_face[f[touched].ravel()] = True
    loose = np.flatnonzero(out & ~on_face)
    cells = {}
    if touched.any():
        cells["faces"] = np.c_[np.full(int(touched.sum()), 3), f[touched]].ravel()
    if loose.size:
        cells["verts"] = np.c_[np.ones(len(loose), dtype=np.int64), loose].ravel()
    return pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), **cells), int(out.sum())


def probe_labels(probes: list[dict[str, Any]]) -> tuple[np.ndarray, list[str]]:
    """Callout anchors (the snapped points) and texts ``1 +0.012`` of the probes, numbered from 1."""
    pts = np.array([p["snapped"] for p in probes], dtype=np.float64).reshape(-1, 3)
    return pts, [f"{i} {float(p['deviation']):+.3f}" for i, p in enumerate(probes, start=1)]


def render_3d(insp: Any, *, n_region_labels: int = 15, window_size: tuple[int, int] = WINDOW_3D,
              annotations: Optional[Annotations] = None) -> dict[str, bytes]:
    """The four 3D images of an inspection (PNG bytes), through one offscreen Plotter.

    Parameters
    ----------
    insp : bofr_core.pipeline.Inspection
    n_region_labels : int
        Callouts for at most this many defect regions (the largest |peak|).
    window_size : (int, int)
        Pixels (width, height).
    annotations : Annotations, optional
        Colour scale, probes and sections (default: the inspection's requests resolved).

    Returns
    -------
    dict
        ``deviation_top``, ``deviation_iso``, ``strain``, ``defects`` -> PNG bytes.
    """
    import pyvista as pv

    ann = annotations if annotations is not None else resolve(insp)
    df = insp.defects
    tol = float(insp.settings.tolerance)
    reg = insp.registered
    cad = insp.cad
    dev = np.asarray(df.deviation, dtype=np.float64)
    surf = _polydata(reg.vertices, reg.faces)
    surf.point_data["deviation"] = dev
    surf.point_data["strain"] = np.asarray(insp.criteria.vertex_strain, dtype=np.float64)
    cad_poly = _polydata(cad.vertices, cad.faces)
    outline = cad_poly.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False,
                                             non_manifold_edges=False)
    edge = None
    cv = np.asarray(df.contour_vertices, dtype=np.int64)
    if cv.size >= 2:
        pts = reg.vertices[cv]
        lines = np.r_[len(cv) + 1, np.arange(len(cv)), 0]
        edge = pv.PolyData(pts, lines=lines)
        cdev = np.asarray(df.contour_deviation, dtype=np.float64).copy()
        measured = getattr(df, "contour_measured", None)
        if measured is not None:
            cdev[~np.asarray(measured, dtype=bool)] = np.nan  # an occlusion's rim: the excluded grey
        edge.point_data["contour_deviation"] = cdev
    excluded, n_excluded = excluded_mesh(insp)
    axis = _top_axis(cad.vertices)
    fit_pts = np.vstack([reg.vertices, cad.vertices])
    # Lift the edge lines a hair towards the viewer (both views look from the
    # positive side of the thin axis) so the surface does not hide them.
    lift = np.zeros(3)
    lift[axis] = 1e-3 * float(np.linalg.norm(np.ptp(fit_pts, axis=0)))
    if outline.n_points:
        outline.points = outline.points + lift
    if edge is not None:
        edge.points = edge.points + lift
    # named a little inside the part, clear of the edge zones' labels
    traces = [(sec.name, _segments_poly(sec.cad_segments + 2.0 * lift),
               sec.cad_points[sec.s.size // 20] + 2.0 * lift) for sec in ann.sections if sec.s.size]
    scale = ann.scale
    grey = tuple(c / 255.0 for c in scale.excluded)
    common = dict(cmap=deviation_lut(scale), clim=(scale.low, scale.high), lighting=False, nan_color=grey)
    bar = _scalar_bar("Deviation (mm)", scale.label_format(), scale.label_count())
    out: dict[str, bytes] = {}
    with _headless_gl():
        # An explicit theme: the GUI may have changed pyvista's global one.
        pl = pv.Plotter(off_screen=True, window_size=list(window_size), theme=pv.themes.DocumentTheme())
    try:
        pl.set_background("white")
        # Anti-aliasing is left off: offscreen EGL/OSMesa builds replace FXAA by
        # SSAA, which multiplies the render time several times.
        pl.suppress_rendering = True  # render once per image, not after every add

        def shot() -> bytes:
            pl.suppress_rendering = False
            try:
                pl.render()
                return _png(pl.screenshot(return_img=True))
            finally:
                pl.suppress_rendering = True

        def add_excluded() -> None:
            if excluded is not None:
                pl.add_mesh(excluded, color=grey, point_size=4, lighting=False, name="excluded")
                pl.add_legend([[f"excluded ({n_excluded} vertices)", grey]], bcolor="white", border=True,
                              size=(0.24, 0.05), loc="lower left", face="rectangle")

        def base_deviation() -> None:
            pl.add_mesh(surf, scalars="deviation", scalar_bar_args=bar, **common)
            add_excluded()
            if edge is not None:
                pl.add_mesh(edge, scalars="contour_deviation", line_width=7, show_scalar_bar=False, **common)
            if outline.n_points:
                pl.add_mesh(outline, color="black", line_width=1.5, lighting=False)
            for name, poly, start in traces:
                pl.add_mesh(poly, color=SECTION_COLOR, line_width=4, lighting=False)
                _label(pl, start[None], [name], SECTION_COLOR, font=26)
            if ann.probes:
                _label(pl, *probe_labels(ann.probes), PROBE_COLOR, font=26)

        # deviation, top view, with hole and zone callouts
        base_deviation()
        holes = [h for h in df.holes]
        for ok, color in ((True, PASS_COLOR), (False, FAIL_COLOR)):
            sel = [h for h in holes if bool(h.passed) == ok]
            _label(pl, np.array([h.nominal_center for h in sel]).reshape(-1, 3), [h.name for h in sel], color)
        if len(df.contours) > 1:
            for ok, color in ((True, PASS_COLOR), (False, FAIL_COLOR)):
                sel = [z for z in df.contours if bool(z.passed) == ok and len(z.scan_vertices)
                       and getattr(z, "status", "") != "not measured"]
                pts = np.array([reg.vertices[z.scan_vertices[len(z.scan_vertices) // 2]] for z in sel]).reshape(-1, 3)
                _label(pl, pts, [z.name for z in sel], color, font=26)
        _set_top_view(pl, axis, fit_pts, bar_fraction=0.24)
        out["deviation_top"] = shot()

        # deviation, iso view
        pl.clear()
        base_deviation()
        _set_iso_view(pl, axis)
        out["deviation_iso"] = shot()

        # strain
        pl.clear()
        strain = surf.point_data["strain"]
        finite = strain[np.isfinite(strain)]
        hi = float(np.percentile(finite, 99.5)) if finite.size else 1.0
        if not hi > 0:
            hi = float(finite.max()) if finite.size and finite.max() > 0 else 1e-6
        pl.add_mesh(surf, scalars="strain", cmap="viridis", clim=(0.0, hi), above_color="#ff00ff", lighting=False,
                    scalar_bar_args=_scalar_bar("Strain (-)", "%.1e", 6, scale=1.5))
        add_excluded()
        if outline.n_points:
            pl.add_mesh(outline, color="black", line_width=1.5, lighting=False)
        _set_top_view(pl, axis, fit_pts, bar_fraction=0.27)
        out["strain"] = shot()

        # defect regions with callouts
        pl.clear()
        cls_v = np.zeros(reg.n_vertices, dtype=np.int64)
        for r in df.regions:
            out_tol = abs(float(r.peak_deviation)) > 0.5 * tol
            cls_v[np.asarray(r.vertices, dtype=np.int64)] = 2 if out_tol else 1
        # Cell classes (a face takes its highest vertex class): per-vertex
        # categories would be interpolated into a wrong middle colour.
        defects_mesh = surf.copy(deep=False)
        defects_mesh.cell_data["region_class"] = cls_v[reg.faces].max(axis=1).astype(np.float64)
        from matplotlib.colors import ListedColormap

        pl.add_mesh(defects_mesh, scalars="region_class", cmap=ListedColormap([SURFACE_GREY, REGION_IN_COLOR,
                    REGION_OUT_COLOR]), clim=(-0.5, 2.5), show_scalar_bar=False, lighting=False)
        add_excluded()
        if outline.n_points:
            pl.add_mesh(outline, color="black", line_width=1.5, lighting=False)
        shown = sorted(df.regions, key=lambda r: -abs(float(r.peak_deviation)))[:n_region_labels]
        for out_tol, color in ((True, REGION_OUT_COLOR), (False, "#c46a00")):
            sel = [r for r in shown if (abs(float(r.peak_deviation)) > 0.5 * tol) == out_tol]
            _label(pl, np.array([r.location for r in sel]).reshape(-1, 3),
                   [f"R{r.id} {float(r.peak_deviation):+.3f} mm" for r in sel], color, font=28)
        _set_top_view(pl, axis, fit_pts, bar_fraction=0.02)
        out["defects"] = shot()
    finally:
        pl.close()
    return out


def render_images(insp: Any, *, n_region_labels: int = 15, window_size: tuple[int, int] = WINDOW_3D,
                  timings: Optional[dict[str, float]] = None,
                  annotations: Optional[Annotations] = None) -> dict[str, bytes]:
    """Every report image (keys :data:`IMAGE_KEYS`, then ``section_<i>``) as PNG bytes.

    Parameters
    ----------
    insp : bofr_core.pipeline.Inspection
    n_region_labels : int
        Defect regions with a callout.
    window_size : (int, int)
        Pixels of the 3D images.
    timings : dict, optional
        Receives ``images_3d_s`` and ``images_plots_s``.
    annotations : Annotations, optional
        Colour scale, probes, sections (default: the inspection's requests resolved).
    """
    import time

    from .section_figure import section_png

    ann = annotations if annotations is not None else resolve(insp)
    t0 = time.perf_counter()
    imgs = render_3d(insp, n_region_labels=n_region_labels, window_size=window_size, annotations=ann)
    t1 = time.perf_counter()
    imgs["histogram"] = histogram_png(insp, ann.scale)
    imgs["pareto"] = pareto_png(insp)
    for i, sec in enumerate(ann.sections):
        imgs[f"section_{i}"] = section_png(sec, ann.scale)
    t2 = time.perf_counter()
    if timings is not None:
        timings["images_3d_s"] = t1 - t0
        timings["images_plots_s"] = t2 - t1
    return {k: imgs[k] for k in IMAGE_KEYS + tuple(f"section_{i}" for i in range(len(ann.sections)))}
