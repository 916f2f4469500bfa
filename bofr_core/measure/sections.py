"""Cross-sections
==============

A section plane through the part: axis-aligned (``x=240``: the plane x = 240
mm) or through two points and the CAD normal between them (the profile then
runs from the first point to the second). :func:`section_profile` cuts the
CAD and the registered scan with the plane, samples the CAD profile at a
regular arc-length spacing, and measures at each sample the scan's profile
along the CAD normal (its in-plane part): the deviation whiskers of a CAI
section view. The result is a :class:`Section` (``result.json`` ``sections``;
the report and the GUI draw it). CAD frame, mm; deterministic.
"""
from __future__ import annotations

import math
import string
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Optional

import numpy as np

from ..errors import InputError
from ..geometry import unit
from ..mesh import Mesh
from ..proximity import SurfaceQuery
from .plane_cut import chain_segments, clip_segments, plane_cut, polylines
from .probes import parse_point

AXES = "xyz"
DEFAULT_SAMPLES = 200
"""Samples along a section's CAD profile when no spacing is given."""
MAX_SAMPLES = 5000


# =========================================================================== planes
def section_name(i: int) -> str:
    """Drawing-style names: ``A-A``, ``B-B``, ... ``Z-Z``, ``A1-A1``..."""
    letter = string.ascii_uppercase[i % 26]
    tag = letter if i < 26 else f"{letter}{i // 26}"
    return f"{tag}-{tag}"


@dataclass(frozen=True)
class SectionPlane:
    """A requested section plane (before it meets the CAD).

    Attributes
    ----------
    name : str
    axis : int or None
        0, 1, 2 for an axis-aligned plane ``axis = value``.
    value : float or None
        Its coordinate, mm.
    p1, p2 : tuple of float or None
        The two points of a plane through them and the CAD normal, mm.
    """

    name: str
    axis: Optional[int] = None
    value: Optional[float] = None
    p1: Optional[tuple[float, float, float]] = None
    p2: Optional[tuple[float, float, float]] = None

    @property
    def kind(self) -> str:
        """``"axis"`` or ``"points"``."""
        return "axis" if self.axis is not None else "points"

    @property
    def label(self) -> str:
        """``x = 240`` or ``(x1, y1, z1) -> (x2, y2, z2)``."""
        if self.axis is not None:
            return f"{AXES[self.axis]} = {self.value:g}"
        a, b = (", ".join(f"{c:g}" for c in p) for p in (self.p1, self.p2))
        return f"({a}) -> ({b})"

    def to_dict(self) -> dict[str, Any]:
        if self.axis is not None:
            return {"name": self.name, "axis": AXES[self.axis], "value": self.value}
        return {"name": self.name, "p1": list(self.p1), "p2": list(self.p2)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], name: str = "") -> "SectionPlane":
        """From :meth:`to_dict` (``axis`` as ``"x"`` or 0..2); InputError if unusable."""
        nm = str(d.get("name") or name)
        if d.get("axis") is not None:
            ax = d["axis"]
            axis = AXES.index(ax.lower()) if isinstance(ax, str) and ax.lower() in AXES else ax
            if axis not in (0, 1, 2):
                raise InputError(f"section {dict(d)!r}: axis must be x, y or z")
            try:
                v = float(d["value"])
            except (KeyError, TypeError, ValueError):
                v = float("nan")
            if not math.isfinite(v):
                raise InputError(f"section {dict(d)!r}: give the plane's coordinate in mm, e.g. x=240")
            return cls(nm, axis=int(axis), value=v)
        if d.get("p1") is None or d.get("p2") is None:
            raise InputError(f"section {dict(d)!r}: give axis and value (x=240) or two points p1, p2 (mm)")
        p1 = tuple(parse_point(",".join(map(str, d["p1"])), "section"))
        p2 = tuple(parse_point(",".join(map(str, d["p2"])), "section"))
        if np.allclose(p1, p2):
            raise InputError(f"section {nm}: its two points are the same; pick two points apart")
        return cls(nm, p1=p1, p2=p2)  # type: ignore[arg-type]


def parse_section(text: str, name: str = "") -> SectionPlane:
    """A CLI section: ``x=240``, ``y=160``, ``z=0`` or ``X1,Y1,Z1:X2,Y2,Z2`` (mm)."""
    t = str(text).replace(" ", "")
    if "=" in t and t.split("=", 1)[0].lower() in AXES:
        ax, val = t.split("=", 1)
        try:
            v = float(val)
        except ValueError:
            v = float("nan")
        return SectionPlane.from_dict({"axis": ax, "value": v}, name)
    if ":" in t:
        a, b = t.split(":", 1)
        return SectionPlane.from_dict({"p1": parse_point(a, "--section"), "p2": parse_point(b, "--section")}, name)
    raise InputError(f"--section {text!r}: write x=240 (or y=, z=) for an axis plane, or X1,Y1,Z1:X2,Y2,Z2 for "
                     "the plane through two points and the CAD normal (mm)")


def normalise_sections(specs: Optional[Iterable[Any]]) -> list[SectionPlane]:
    """Checked section requests (dicts, CLI strings or planes); names default
    to ``A-A``, ``B-B``... by position."""
    out = []
    for i, s in enumerate(specs or []):
        if isinstance(s, SectionPlane):
            p = s
        elif isinstance(s, str):
            p = parse_section(s)
        elif isinstance(s, Mapping):
            p = SectionPlane.from_dict(s)
        else:
            raise InputError(f"section {s!r}: give x=240 or two points")
        if not p.name:
            p = SectionPlane(section_name(i), p.axis, p.value, p.p1, p.p2)
        out.append(p)
    return out


# =========================================================================== the section
@dataclass(frozen=True)
class Section:
    """A measured cross-section.

    Attributes
    ----------
    plane : SectionPlane
    origin, normal : ndarray, shape (3,)
        A point of the plane and its unit normal.
    u_axis, w_axis : ndarray, shape (3,)
        In-plane unit axes of the 2D view: ``u`` along the profile, ``w``
        along the mean CAD normal.
    cad_segments, scan_segments : ndarray, shape (k, 2, 3)
        The CAD's and the registered scan's cuts.
    s : ndarray, shape (n,)
        Arc length of each sample along the CAD profile, mm.
    cad_points : ndarray, shape (n, 3)
        The samples on the CAD profile.
    normals : ndarray, shape (n, 3)
        In-plane unit CAD normal at each sample.
    scan_points : ndarray, shape (n, 3)
        Where the scan's profile crosses the normal line (NaN: no scan there).
    deviation : ndarray, shape (n,)
        Signed distance from the CAD sample to the scan along the normal, mm
        (NaN where unmeasured).
    tolerance : float or None
        Profile tolerance range, mm (for the drawings' zone).
    """

    plane: SectionPlane
    origin: np.ndarray
    normal: np.ndarray
    u_axis: np.ndarray
    w_axis: np.ndarray
    cad_segments: np.ndarray
    scan_segments: np.ndarray
    s: np.ndarray
    cad_points: np.ndarray
    normals: np.ndarray
    scan_points: np.ndarray
    deviation: np.ndarray
    tolerance: Optional[float] = None

    @property
    def name(self) -> str:
        return self.plane.name

    @property
    def measured(self) -> np.ndarray:
        """Samples with a scan measurement, bool (n,)."""
        return np.isfinite(self.deviation)

    def uv(self, points: np.ndarray) -> np.ndarray:
        """Points projected to the section's 2D view, shape (..., 2), mm."""
        p = np.asarray(points, dtype=np.float64) - self.origin
        return np.stack([p @ self.u_axis, p @ self.w_axis], axis=-1)

    def extremes(self) -> dict[str, Optional[dict[str, Any]]]:
        """``{"min": {...}, "max": {...}}``: the sample of the most negative
        and most positive deviation (index, s, deviation, cad point), None
        when nothing was measured."""
        ok = np.flatnonzero(self.measured)
        if ok.size == 0:
            return {"min": None, "max": None}
        out = {}
        for key, j in (("min", ok[np.argmin(self.deviation[ok])]), ("max", ok[np.argmax(self.deviation[ok])])):
            out[key] = {"index": int(j), "s": float(self.s[j]), "deviation": float(self.deviation[j]),
                        "cad_point": [float(c) for c in self.cad_points[j]]}
        return out

    def amplification(self, fraction: float = 0.08) -> float:
        """A 1-2-5 whisker magnification that draws the largest |deviation|
        as about ``fraction`` of the profile's length (1 when nothing is measured)."""
        dev = np.abs(self.deviation[self.measured])
        if dev.size == 0 or dev.max() <= 0 or self.s.size < 2:
            return 1.0
        raw = fraction * max(float(self.s[-1] - self.s[0]), 1e-9) / float(dev.max())
        e = math.floor(math.log10(raw))
        best = 10.0 ** e
        for m in (1.0, 2.0, 5.0):
            if m * 10.0**e <= raw:
                best = m * 10.0**e
        return max(best, 1.0)

    def view(self, amplification: Optional[float] = None) -> dict[str, Any]:
        """What a 2D section drawing needs, in the view's (u, w) mm.

        Returns
        -------
        dict
            ``amplification``; ``cad`` (k, 2, 2) CAD segments; ``u`` (n,) and
            ``deviation`` (n,) per sample; ``whiskers`` (n, 2, 2) from each
            CAD sample along its normal by ``amplification * deviation``
            (NaN rows unmeasured); ``tips`` (p, 2) the magnified scan profile,
            NaN rows where it breaks (gaps, holes, other polylines).
        """
        amp = float(amplification) if amplification else self.amplification()
        base = self.uv(self.cad_points)
        n2 = self.uv(self.origin + self.normals) if len(self.normals) else np.zeros((0, 2))
        tip = base + amp * self.deviation[:, None] * n2
        ds = np.diff(self.s)
        gap = np.r_[False, (ds > 1.5 * np.median(ds)) | ~self.measured[1:] | ~self.measured[:-1]] if ds.size else \
            np.zeros(len(tip), dtype=bool)
        rows = []
        for i, t in enumerate(tip):
            if gap[i]:
                rows.append([np.nan, np.nan])
            rows.append(t)
        return {"amplification": amp, "cad": self.uv(self.cad_segments).reshape(-1, 2, 2), "u": base[:, 0],
                "deviation": self.deviation, "whiskers": np.stack([base, tip], axis=1),
                "tips": np.array(rows, dtype=np.float64).reshape(-1, 2)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the plane, axes, statistics and every sample (mm; NaN -> null)."""
        ok = self.measured
        dev = self.deviation[ok]

        def rows(a: np.ndarray) -> list[Optional[list[float]]]:
            return [None if not np.all(np.isfinite(r)) else [float(x) for x in r] for r in a]

        ext = self.extremes()
        return {
            "name": self.name, "plane": self.plane.to_dict(), "label": self.plane.label,
            "origin": [float(x) for x in self.origin], "normal": [float(x) for x in self.normal],
            "u_axis": [float(x) for x in self.u_axis], "w_axis": [float(x) for x in self.w_axis],
            "n_samples": int(self.s.size), "n_measured": int(ok.sum()),
            "min": ext["min"], "max": ext["max"],
            "mean": float(dev.mean()) if dev.size else None,
            "samples": {
                "s": [float(x) for x in self.s], "cad": rows(self.cad_points), "normal": rows(self.normals),
                "scan": rows(self.scan_points),
                "deviation": [float(x) if math.isfinite(x) else None for x in self.deviation.tolist()],
            },
        }


def _resolve(plane: SectionPlane, cad: Mesh, cq: SurfaceQuery) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Origin, unit normal and (two-point planes) the in-plane CAD normal."""
    if plane.axis is not None:
        m = np.zeros(3)
        m[plane.axis] = 1.0
        return m * float(plane.value), m, None
    p = np.array([plane.p1, plane.p2], dtype=np.float64)
    cp = cq.closest(p)
    n = cq.face_normals[cp.faces]
    if float(n[0] @ n[1]) < 0:
        n[1] = -n[1]
    nn = unit(n.sum(axis=0))
    m = np.cross(p[1] - p[0], nn)
    if np.linalg.norm(m) < 1e-9 * max(float(np.linalg.norm(p[1] - p[0])), 1e-12):
        raise InputError(f"section {plane.name}: the two points lie along the CAD normal; pick two points "
                         "apart on the surface")
    return p[0], unit(m), nn


def _axes(m: np.ndarray, cad_faces_cut: np.ndarray, cad: Mesh, up: Optional[np.ndarray],
          direction: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (u, w): w the (area-weighted) mean CAD normal of the cut
    faces in the plane, u = w x m oriented along ``direction`` or the
    world axes."""
    if up is None:
        fn = cad.face_normals()[cad_faces_cut] * cad.face_areas()[cad_faces_cut][:, None]
        up = fn.sum(axis=0) if len(fn) else np.zeros(3)
    w = up - (up @ m) * m
    if np.linalg.norm(w) < 1e-9:  # a plane along the surface normal everywhere: any in-plane axis
        e = np.eye(3)[int(np.argmin(np.abs(m)))]
        w = e - (e @ m) * m
    w = unit(w)
    u = np.cross(w, m)
    ref = direction if direction is not None else np.sign(u[np.argmax(np.abs(u))]) * u
    return (u if float(u @ ref) >= 0 else -u), w


def _sample(polys: list[tuple[np.ndarray, np.ndarray]], spacing: float) -> tuple[np.ndarray, ...]:
    """Samples every ``spacing`` mm along each polyline (ends included):
    arc length (running over the polylines), point, face of the piece."""
    s_all, p_all, f_all = [], [], []
    s0 = 0.0
    for pts, fcs in polys:
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.r_[0.0, np.cumsum(seg)]
        length = float(cum[-1])
        if length <= 0:
            continue
        n = int(min(MAX_SAMPLES, max(2, math.ceil(length / spacing) + 1)))
        t = np.linspace(0.0, length, n)
        j = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(seg) - 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(seg[j] > 0, (t - cum[j]) / seg[j], 0.0)
        s_all.append(s0 + t)
        p_all.append(pts[j] + (pts[j + 1] - pts[j]) * a[:, None])
        f_all.append(fcs[j])
        s0 += length
    if not s_all:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(s_all), np.vstack(p_all), np.concatenate(f_all)


def _along_normals(c2: np.ndarray, n2: np.ndarray, a2: np.ndarray, b2: np.ndarray, max_distance: float) -> np.ndarray:
    """Per 2D sample ``c2`` with direction ``n2``: the signed parameter ``t``
    of the nearest crossing of the line ``c + t n`` with segments ``[a, b]``
    (``|t| <= max_distance``, NaN when none)."""
    t_best = np.full(len(c2), np.nan)
    if len(a2) == 0 or len(c2) == 0:
        return t_best
    e = b2 - a2
    chunk = max(1, 2_000_000 // len(a2))
    for s in range(0, len(c2), chunk):
        c, n = c2[s:s + chunk, None, :], n2[s:s + chunk, None, :]
        ac = a2[None] - c
        det = e[None, :, 0] * n[..., 1] - n[..., 0] * e[None, :, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (e[None, :, 0] * ac[..., 1] - ac[..., 0] * e[None, :, 1]) / det
            q = (n[..., 0] * ac[..., 1] - n[..., 1] * ac[..., 0]) / det
        ok = (np.abs(det) > 1e-12) & (q >= -1e-9) & (q <= 1 + 1e-9) & (np.abs(t) <= max_distance)
        t = np.where(ok, t, np.inf)
        j = np.argmin(np.abs(t), axis=1)
        tj = t[np.arange(len(j)), j]
        t_best[s:s + chunk] = np.where(np.isfinite(tj), tj, np.nan)
    return t_best


def section_profile(
    plane: SectionPlane,
    *,
    registered: Mesh,
    cad: Mesh,
    spacing: Optional[float] = None,
    max_distance: Optional[float] = None,
    tolerance: Optional[float] = None,
    cad_query: Optional[SurfaceQuery] = None,
) -> Section:
    """Cut the CAD and the registered scan and measure the scan's profile.

    Parameters
    ----------
    plane : SectionPlane
    registered : Mesh
        The registered scan (CAD frame).
    cad : Mesh
    spacing : float, optional
        Sample spacing along the CAD profile, mm (default: its length / 200).
    max_distance : float, optional
        Farthest scan crossing taken along a normal, mm (default 5 % of the CAD's size).
    tolerance : float, optional
        Kept for the drawings (the zone +-tolerance/2).
    cad_query : SurfaceQuery, optional
        For the CAD normals of a two-point plane.

    Returns
    -------
    Section
        Empty (no samples) when the plane misses the CAD.
    """
    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    origin, m, up = _resolve(plane, cad, cq)
    c_seg, c_face, c_edge = plane_cut(cad.vertices, cad.faces, origin, m)
    direction = None if plane.p1 is None else np.asarray(plane.p2, dtype=np.float64) - np.asarray(plane.p1)
    u, w = _axes(m, c_face, cad, up, direction)
    if plane.p1 is not None and len(c_seg):
        u_end = float((np.asarray(plane.p2) - origin) @ u)
        c_seg, c_face, c_edge = clip_segments(c_seg, c_face, c_edge, u, origin, min(0.0, u_end), max(0.0, u_end))
    r_seg, _, _ = plane_cut(registered.vertices, registered.faces, origin, m)
    polys = polylines(c_seg, c_edge, c_face)
    # Each polyline runs with u increasing; polylines ordered by where they start.
    polys = [(p[::-1], f[::-1]) if (p[-1] - p[0]) @ u < 0 else (p, f) for p, f in polys]
    polys.sort(key=lambda pf: (round(float((pf[0][0] - origin) @ u), 9), round(float((pf[0][0] - origin) @ w), 9)))
    total = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p, _ in polys)
    h = float(spacing) if spacing else max(total / DEFAULT_SAMPLES, 1e-6)
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"section spacing {spacing}: give a positive number of mm")
    s, pts, fcs = _sample(polys, h)
    nrm = cad.face_normals()[fcs] if len(fcs) else np.zeros((0, 3))
    nrm = unit(nrm - (nrm @ m)[:, None] * m)
    to2 = np.stack([u, w], axis=1)
    maxd = float(max_distance) if max_distance else 0.05 * max(cad.size, 1.0)
    t = _along_normals((pts - origin) @ to2, nrm @ to2, (r_seg[:, 0] - origin) @ to2 if len(r_seg) else np.zeros((0, 2)),
                       (r_seg[:, 1] - origin) @ to2 if len(r_seg) else np.zeros((0, 2)), maxd)
    scan_pts = pts + nrm * t[:, None]
    return Section(plane=plane, origin=origin, normal=m, u_axis=u, w_axis=w, cad_segments=c_seg,
                   scan_segments=r_seg, s=s, cad_points=pts, normals=nrm, scan_points=scan_pts, deviation=t,
                   tolerance=None if tolerance is None else float(tolerance))


def section(inspection: Any, plane: Any, **kwargs: Any) -> Section:
    """:func:`section_profile` of an inspection's shown member; ``plane`` is a
    :class:`SectionPlane`, a CLI string (``"x=240"``) or a dict."""
    p = normalise_sections([plane])[0]
    return section_profile(p, registered=inspection.registered, cad=inspection.cad,
                           tolerance=float(inspection.settings.tolerance), **kwargs)


def sections_of(inspection: Any, specs: Optional[Iterable[Any]], **kwargs: Any) -> list[Section]:
    """Every requested section of an inspection (one CAD query shared)."""
    planes = normalise_sections(specs)
    if not planes:
        return []
    cq = kwargs.pop("cad_query", None) or SurfaceQuery(inspection.cad)
    return [section_profile(p, registered=inspection.registered, cad=inspection.cad, cad_query=cq,
                            tolerance=float(inspection.settings.tolerance), **kwargs) for p in planes]


__all__ = ["SectionPlane", "Section", "section", "section_profile", "sections_of", "parse_section",
           "normalise_sections", "plane_cut", "chain_segments", "section_name"]
