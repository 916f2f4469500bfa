"""Contour zones
=============

The zones of the contour profile (:mod:`bofr_core.measure.contours`): the
user's :class:`Zone` specs, the :class:`ZoneResult` of each zone, its
statistics over the measured samples and how much of its length the scan's
edge was seen along (:func:`measured_lengths`). See docs/measure.md,
"Contour profile".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

from ..errors import InputError

MIN_MEASURED_FRACTION = 0.5
"""A zone seen along less than this share of its length is ``"not measured"``."""
FULL_FRACTION = 0.99
"""... and ``"measured"`` from this share on (below: ``"partly measured"``)."""


@dataclass
class Zone:
    """A user-defined zone of the CAD outer contour.

    Give exactly one of ``vertex_ids``, ``arc_interval`` or ``polyline``.

    Attributes
    ----------
    name : str
    vertex_ids : sequence of int, optional
        CAD vertex indices on the outer contour; the zone is the contour
        segments whose two ends are both listed.
    arc_interval : (float, float), optional
        Arc length interval ``(s0, s1)`` in mm along the CAD outer contour,
        measured from :attr:`DefectReport.cad_contour` ``[0]`` (the contour
        vertex with the smallest x, then y, then z) in the contour's direction;
        ``s0 > s1`` wraps past the start. The zone is that stretch exactly
        (the samples whose closest contour point is in it), on any
        tessellation.
    polyline : array_like, shape (k, 3) or (k, 2), optional
        Points along the wanted stretch of contour (e.g. picked in the GUI):
        the contour segments whose midpoints are within ``width`` of the
        polyline, and of those the stretch from the contour point nearest its
        first point to that nearest its last (whole segments for one point).
    width : float
        Capture distance for ``polyline``, mm.
    shape, center, radius, axis, source
        Set on the *nominal* edge zones given to :func:`measure_contour`
        (``nominal_zones``, e.g. one per B-rep edge): ``"line"``, ``"arc"`` or
        ``"curve"``; an arc's exact centre (3,), radius (mm) and unit plane
        normal (3,); where the zone came from (``"brep"``).
    """

    name: str
    vertex_ids: Optional[Sequence[int]] = None
    arc_interval: Optional[tuple[float, float]] = None
    polyline: Optional[np.ndarray] = None
    width: float = 1.0
    shape: str = ""
    center: Optional[np.ndarray] = None
    radius: Optional[float] = None
    axis: Optional[np.ndarray] = None
    source: str = ""


ZoneSpec = Union[Zone, tuple, dict]


def coerce_zone(z: ZoneSpec) -> Zone:
    """A :class:`Zone` from a Zone, a ``(name, spec)`` tuple or a dict.

    In a tuple, an integer array is ``vertex_ids``, two floats are an
    ``arc_interval`` and a 2-D float array is a ``polyline``. A dict uses the
    :class:`Zone` field names (``"arc"`` is accepted for ``arc_interval``).
    """
    if isinstance(z, Zone):
        return z
    if isinstance(z, dict):
        d = dict(z)
        if "arc" in d:
            d["arc_interval"] = d.pop("arc")
        try:
            return Zone(**d)
        except TypeError as exc:
            raise InputError(f"contour zone {z!r}: {exc}") from exc
    if isinstance(z, (tuple, list)) and len(z) == 2 and isinstance(z[0], str):
        name, spec = z
        a = np.asarray(spec)
        if np.issubdtype(a.dtype, np.integer) and a.ndim == 1:
            return Zone(name, vertex_ids=a.tolist())
        if a.ndim == 1 and a.size == 2:
            return Zone(name, arc_interval=(float(a[0]), float(a[1])))
        if a.ndim == 2 and a.shape[1] in (2, 3):
            return Zone(name, polyline=a.astype(np.float64))
    raise InputError(
        f"contour zone {z!r} is not understood: give Zone(name, vertex_ids=...|arc_interval=(s0, s1)|"
        "polyline=points) or (name, spec)"
    )


@dataclass
class ZoneResult:
    """Contour profile statistics of one zone.

    Attributes
    ----------
    name : str
        ``"E1"``, ``"E2"``, ... for automatic zones (edges between corners,
        numbered along the contour from its start), the user's name otherwise.
    kind : str
        ``"auto"`` or ``"user"``.
    n_points : int
        Measured REG outer-boundary vertices whose closest CAD contour point
        is in the zone (samples on an occlusion's or exclusion's rim are not
        measured: :mod:`bofr_core.measure.coverage`).
    mean, median, min, max : float
        Signed in-plane deviations of those points, mm (NaN when empty). The
        median is the zone's estimated defect amplitude.
    passed : bool
        Every ``|dev| <= tolerance / 2``; False for a zone ``"not measured"``
        (nothing verifies it).
    scan_vertices : ndarray of int64
        Those REG vertices (measured samples only).
    segments : ndarray of int64
        CAD contour segments of the zone (segment i joins ``cad_contour[i]``
        and ``cad_contour[i + 1]``); for a user zone of an arc interval or
        a polyline, those its stretch overlaps (the first and last in part).
    length : float
        CAD contour length of the zone, mm.
    start, end : ndarray, shape (3,)
        First and last point of the zone along the contour.
    shape : str
        ``"line"`` or ``"arc"`` for automatic zones (see :func:`contour_breaks`;
        ``"curve"`` too for nominal edge zones), ``""`` for user zones.
    source : str
        Where the nominal contour came from: ``"mesh"`` (the CAD mesh's
        corners and arcs) or that of the nominal zones (``"brep"``).
    status : str
        ``"measured"`` (the scan's edge seen along the whole zone),
        ``"partly measured"`` (at least :data:`MIN_MEASURED_FRACTION` of its
        length: statistics of the measured part) or ``"not measured"``
        (occluded or excluded: no pass, and no defect either).
    measured_length : float
        CAD contour length of the zone with a measured sample near it, mm.
    """

    name: str
    kind: str
    n_points: int
    mean: float
    median: float
    min: float
    max: float
    passed: bool
    scan_vertices: np.ndarray
    segments: np.ndarray
    length: float
    start: np.ndarray
    end: np.ndarray
    shape: str = ""
    source: str = "mesh"
    status: str = "measured"
    measured_length: float = float("nan")


def _measured_intervals(per: float, position: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint stretches ``[lo, hi]`` (k,) of a closed contour of perimeter ``per`` within
    ``reach`` (q,) of a measured sample at arc length ``position`` (q,), ascending."""
    lo, hi = position - reach, position + reach
    whole = (hi - lo) >= per
    lo, hi = np.where(whole, 0.0, lo), np.where(whole, per, hi)
    # An interval past either end of the closed contour wraps round it.
    lo_all = np.r_[np.clip(lo, 0.0, per), np.where(lo < 0, lo + per, per), np.zeros(len(lo))]
    hi_all = np.r_[np.clip(hi, 0.0, per), np.full(len(lo), per), np.where(hi > per, hi - per, 0.0)]
    keep = hi_all > lo_all
    lo_all, hi_all = lo_all[keep], hi_all[keep]
    order = np.argsort(lo_all, kind="stable")
    lo_all, hi_all = lo_all[order], hi_all[order]
    run = np.maximum.accumulate(hi_all)
    start = np.r_[True, lo_all[1:] > run[:-1]]
    first = np.flatnonzero(start)
    return lo_all[first], np.maximum.reduceat(hi_all, first)


def _covered(x: np.ndarray, m_lo: np.ndarray, m_hi: np.ndarray) -> np.ndarray:
    """Measured length (k,) within ``[0, x]`` for arc lengths ``x`` (k,), of stretches ``[m_lo, m_hi]``."""
    return np.clip(x[:, None] - m_lo[None, :], 0.0, (m_hi - m_lo)[None, :]).sum(axis=1)


def measured_lengths(arc: np.ndarray, position: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Length of each CAD contour segment within ``reach`` of a measured sample, mm.

    Parameters
    ----------
    arc : ndarray, shape (s + 1,)
        Arc length of the closed contour's vertices from its start (``arc[-1]``: the perimeter).
    position : ndarray, shape (q,)
        Arc length of each measured sample's closest contour point.
    reach : ndarray, shape (q,)
        How far along the contour each sample speaks for (its longer REG edge).

    Returns
    -------
    ndarray, shape (s,)
        Measured length of segment ``i`` (``arc[i]`` to ``arc[i + 1]``).
    """
    per = float(arc[-1])
    if not len(position) or per <= 0:
        return np.zeros(len(arc) - 1)
    return np.diff(_covered(arc, *_measured_intervals(per, position, reach)))


def measured_length(per: float, position: np.ndarray, reach: np.ndarray, lo: float, hi: float) -> float:
    """Length of the contour stretch from arc length ``lo`` to ``hi`` within ``reach`` of a measured sample, mm.

    ``0 <= lo <= hi <= lo + per`` (``hi > per``: the stretch wraps past the
    start); ``per``, ``position`` (q,) and ``reach`` (q,) as in
    :func:`measured_lengths`.
    """
    if not len(position) or per <= 0:
        return 0.0
    m_lo, m_hi = _measured_intervals(per, position, reach)
    if hi <= per:
        c = _covered(np.array([lo, hi]), m_lo, m_hi)
        return float(c[1] - c[0])
    c = _covered(np.array([lo, per, hi - per]), m_lo, m_hi)
    return float(c[1] - c[0] + c[2])


def zone_stats(name: str, kind: str, segs: np.ndarray, in_zone: np.ndarray, dev: np.ndarray,
               scan_ids: np.ndarray, length: float, seen: float, ends: tuple[np.ndarray, np.ndarray],
               tolerance: float, shape: str = "", source: str = "mesh") -> ZoneResult:
    """Statistics of the REG contour samples in a zone.

    ``in_zone`` (q,) marks the measured samples whose closest CAD contour
    point is in the zone, ``dev`` and ``scan_ids`` (q,) are per sample;
    ``segs`` are the zone's CAD segments, ``length`` its CAD contour length,
    ``seen`` the part of it near a measured sample (:func:`measured_lengths`,
    :func:`measured_length`), ``ends`` its first and last point, each (3,).
    """
    d = dev[in_zone]
    seen = float(min(seen, length))
    frac = seen / length if length > 0 else (1.0 if d.size else 0.0)
    status = ("not measured" if frac < MIN_MEASURED_FRACTION or not d.size
              else "measured" if frac >= FULL_FRACTION else "partly measured")
    if d.size:
        mean, med, lo, hi = float(d.mean()), float(np.median(d)), float(d.min()), float(d.max())
        ok = bool(np.all(np.abs(d) <= 0.5 * tolerance)) and status != "not measured"
    else:
        mean = med = lo = hi = float("nan")
        ok = False
    return ZoneResult(name, kind, int(d.size), mean, med, lo, hi, ok, scan_ids[in_zone], segs, float(length),
                      np.array(ends[0], dtype=np.float64), np.array(ends[1], dtype=np.float64), shape, source,
                      status, seen)
