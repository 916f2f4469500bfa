"""Probes
======

What an inspector reads at one point of the part (a click in the GUI, a
``--probe X,Y,Z`` on the CLI, a numbered callout in the report): the point
snapped to the registered scan, its signed deviation from the CAD (exactly as
:func:`~bofr_core.measure.deviation.surface_deviation` measures a vertex), the
registration strain there, and the nearest defect region, hole and contour
zone of the :class:`~bofr_core.measure.report.DefectReport`. Points are in the
CAD frame, mm. Plain dicts, JSON-ready (``result.json`` ``probes``).
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ..proximity import SurfaceQuery
from .deviation import surface_deviation

FAR_FRACTION = 0.01
"""A probe farther than this fraction of the CAD's size from the scan gets a warning."""


def _vec(x: Any) -> list[float]:
    return [float(c) for c in np.asarray(x, dtype=np.float64).ravel()]


def barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric weights of points ``p`` in triangles ``(a, b, c)``, shape (k, 3).

    ``p`` lies on the triangles (closest points); degenerate triangles give
    the weight 1 to their first corner.
    """
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(ok, (d11 * d20 - d01 * d21) / den, 0.0)
        w = np.where(ok, (d00 * d21 - d01 * d20) / den, 0.0)
    return np.stack([1.0 - v - w, v, w], axis=1)


# =========================================================================== specs
def parse_point(text: str, what: str = "--probe") -> list[float]:
    """``"240,160,0"`` -> ``[240.0, 160.0, 0.0]`` (mm); InputError otherwise."""
    try:
        xyz = [float(t) for t in str(text).replace(" ", "").split(",")]
    except ValueError:
        xyz = []
    if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
        raise InputError(f"{what} {text!r}: write a point as X,Y,Z in mm (CAD frame), e.g. 240,160,0")
    return xyz


def parse_probe(text: str) -> dict[str, Any]:
    """A CLI probe ``"X,Y,Z"`` or ``"NAME=X,Y,Z"`` -> ``{"name", "point"}`` (name '' when not given)."""
    name, _, rest = str(text).rpartition("=")
    return {"name": name.strip(), "point": parse_point(rest)}


def normalise_probes(specs: Optional[Iterable[Any]]) -> list[dict[str, Any]]:
    """Checked probe requests ``[{"name", "point"}]``: names default to
    ``P1``, ``P2``... by position; a spec is a dict, a point or a CLI string.

    Raises InputError naming the bad probe.
    """
    out = []
    for i, s in enumerate(specs or [], start=1):
        if isinstance(s, str):
            d = parse_probe(s)
        elif isinstance(s, Mapping):
            if "point" not in s:
                raise InputError(f"probe {dict(s)!r}: it needs a point [x, y, z] in mm")
            d = {"name": str(s.get("name") or ""), "point": parse_point(",".join(map(str, s["point"])), "probe")}
        else:
            d = {"name": "", "point": parse_point(",".join(map(str, s)), "probe")}
        d["name"] = d["name"] or f"P{i}"
        out.append(d)
    return out


# =========================================================================== features near a point
def nearest_region(defects: Any, point: np.ndarray, vertex: int, vertices: np.ndarray) -> Optional[dict[str, Any]]:
    """The defect region holding ``vertex``, else the nearest one (by its
    closest vertex); None without regions."""
    regions = list(getattr(defects, "regions", []) or [])
    if not regions:
        return None
    rid = int(np.asarray(defects.region_id)[vertex])
    best, best_d = None, np.inf
    for r in regions:
        if int(r.id) == rid:
            best, best_d = r, 0.0
            break
        d = float(np.min(np.linalg.norm(vertices[np.asarray(r.vertices, dtype=np.int64)] - point, axis=1)))
        if d < best_d:
            best, best_d = r, d
    return {"id": int(best.id), "name": f"R{int(best.id)}", "inside": best_d == 0.0, "distance": best_d,
            "peak_deviation": float(best.peak_deviation)}


def nearest_hole(defects: Any, point: np.ndarray) -> Optional[dict[str, Any]]:
    """The hole whose nominal edge is nearest (``distance`` to its nominal
    centre, mm); None without holes."""
    holes = list(getattr(defects, "holes", []) or [])
    if not holes:
        return None
    d_edge = [abs(float(np.linalg.norm(np.asarray(h.nominal_center) - point)) - float(h.nominal_radius))
              for h in holes]
    h = holes[int(np.argmin(d_edge))]
    dev = float(h.deviation)
    return {"name": h.name, "distance": float(np.linalg.norm(np.asarray(h.nominal_center) - point)),
            "deviation": dev if math.isfinite(dev) else None, "pass": bool(h.passed), "missing": bool(h.missing)}


def nearest_zone(defects: Any, cad: Mesh, point: np.ndarray) -> Optional[dict[str, Any]]:
    """The contour zone of the nearest CAD contour segment (a user zone
    holding it before the automatic one); ``distance`` to the contour, mm."""
    loop = np.asarray(getattr(defects, "cad_contour", []), dtype=np.int64)
    zones = list(getattr(defects, "contours", []) or [])
    if loop.size < 2 or not zones:
        return None
    from ..geometry import nearest_segment

    a = cad.vertices[loop]
    b = cad.vertices[np.roll(loop, -1)]
    seg, t = nearest_segment(point[None], a, b)
    j = int(seg[0])
    dist = float(np.linalg.norm(a[j] + t[0] * (b[j] - a[j]) - point))
    holding = [z for z in zones if j in set(np.asarray(z.segments, dtype=np.int64).tolist())]
    if not holding:
        return None
    z = sorted(holding, key=lambda z: z.kind != "user")[0]
    med = float(z.median)
    return {"name": z.name, "kind": z.kind, "distance": dist, "median": med if math.isfinite(med) else None,
            "pass": bool(z.passed)}


def nearest_text(p: Mapping[str, Any]) -> str:
    """A probe's nearest region, hole and contour zone in words (GUI and report):
    ``in R0; hole H2 at 44.7 mm; edge E2 at 160.0 mm`` ('' when none)."""
    out = []
    r, h, z = p.get("region"), p.get("hole"), p.get("zone")
    if r:
        out.append(f"in {r['name']}" if r["inside"] else f"{r['name']} at {r['distance']:.1f} mm")
    if h:
        out.append(f"hole {h['name']} at {h['distance']:.1f} mm")
    if z:
        out.append(f"edge {z['name']} at {z['distance']:.1f} mm")
    return "; ".join(out)


# =========================================================================== probes
def probe_points(
    points: Any,
    *,
    registered: Mesh,
    cad: Mesh,
    strain: Optional[np.ndarray] = None,
    defects: Any = None,
    tolerance: Optional[float] = None,
    names: Optional[Sequence[str]] = None,
    scan_query: Optional[SurfaceQuery] = None,
    cad_query: Optional[SurfaceQuery] = None,
) -> list[dict[str, Any]]:
    """Probe points on the registered scan.

    Parameters
    ----------
    points : array_like, shape (k, 3)
        Points in the CAD frame, mm; each is snapped to the closest point of
        the registered scan's surface.
    registered : Mesh
        The registered scan (CAD frame).
    cad : Mesh
        The nominal CAD.
    strain : ndarray, shape (n,), optional
        Registration strain per registered vertex (interpolated).
    defects : DefectReport, optional
        For the nearest region, hole and contour zone (and ``region_id``).
    tolerance : float, optional
        Profile tolerance range, mm: ``in_tolerance`` is ``|deviation| <= tolerance / 2``.
    names : sequence of str, optional
        Default ``P1``, ``P2``...
    scan_query, cad_query : SurfaceQuery, optional
        Prebuilt queries of ``registered`` and ``cad``.

    Returns
    -------
    list of dict
        Per point: ``name``, ``point``, ``snapped``, ``distance_to_scan``,
        ``vertex`` (nearest scan vertex), ``deviation`` (mm, signed along the
        CAD normal), ``cad_point``, ``normal``, ``off_edge``, ``strain``,
        ``in_tolerance``, ``region``, ``hole``, ``zone`` (dicts or None) and
        ``warning`` ('' or why the values may mislead).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(p)):
        raise InputError("probe points must be finite X,Y,Z in mm")
    if len(p) == 0:
        return []
    sq = scan_query if scan_query is not None else SurfaceQuery(registered)
    cp = sq.closest(p)
    tri = registered.faces[cp.faces]
    rv = registered.vertices
    w = barycentric(cp.points, rv[tri[:, 0]], rv[tri[:, 1]], rv[tri[:, 2]])
    vert = tri[np.arange(len(p)), np.argmax(w, axis=1)]
    sd = surface_deviation(cp.points, cad, cad_query=cad_query)
    st = None if strain is None else np.einsum("ij,ij->i", w, np.asarray(strain, dtype=np.float64)[tri])
    far = FAR_FRACTION * max(cad.size, 1.0)
    out = []
    for i in range(len(p)):
        dev = float(sd.deviation[i])
        d = float(cp.distance[i])
        out.append({
            "name": names[i] if names is not None and i < len(names) and names[i] else f"P{i + 1}",
            "point": _vec(p[i]),
            "snapped": _vec(cp.points[i]),
            "distance_to_scan": d,
            "vertex": int(vert[i]),
            "deviation": dev,
            "cad_point": _vec(sd.closest[i]),
            "normal": _vec(sd.normals[i]),
            "off_edge": bool(sd.off_edge[i]),
            "strain": None if st is None else float(st[i]),
            "in_tolerance": None if tolerance is None else bool(abs(dev) <= 0.5 * float(tolerance)),
            "region": None if defects is None else nearest_region(defects, cp.points[i], int(vert[i]), rv),
            "hole": None if defects is None else nearest_hole(defects, cp.points[i]),
            "zone": None if defects is None else nearest_zone(defects, cad, cp.points[i]),
            "warning": (f"the point is {d:.2f} mm from the registered scan: the values are those of the "
                        "nearest scan point" if d > far else ""),
        })
    return out


def probe(inspection: Any, point: Any, *, name: str = "", scan_query: Optional[SurfaceQuery] = None,
          cad_query: Optional[SurfaceQuery] = None) -> dict[str, Any]:
    """Probe one point (CAD frame, mm) of an inspection's shown member.

    ``inspection`` is a :class:`~bofr_core.pipeline.Inspection` (or anything
    with ``registered``, ``cad``, ``defects``, ``criteria.vertex_strain`` and
    ``settings.tolerance``). See :func:`probe_points` for the keys.
    """
    return probe_inspection(inspection, [{"name": name, "point": list(np.ravel(point))}],
                            scan_query=scan_query, cad_query=cad_query)[0]


def probe_inspection(inspection: Any, specs: Optional[Iterable[Any]], *, scan_query: Optional[SurfaceQuery] = None,
                     cad_query: Optional[SurfaceQuery] = None) -> list[dict[str, Any]]:
    """Every probe request of :func:`normalise_probes` on an inspection."""
    req = normalise_probes(specs)
    if not req:
        return []
    crit = getattr(inspection, "criteria", None)
    return probe_points(
        [r["point"] for r in req], registered=inspection.registered, cad=inspection.cad,
        strain=None if crit is None else crit.vertex_strain, defects=inspection.defects,
        tolerance=float(inspection.settings.tolerance), names=[r["name"] for r in req],
        scan_query=scan_query, cad_query=cad_query,
    )


__all__ = ["probe", "probe_points", "probe_inspection", "normalise_probes", "parse_probe", "parse_point",
           "barycentric", "nearest_region", "nearest_hole", "nearest_zone", "nearest_text"]
