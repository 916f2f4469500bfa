"""Alignment specifications
========================

What ``--align`` says, parsed and checked before any work: ``best-fit`` (the
default), ``none``, ``holes:H1,H2[,tilt=normal|best-fit]``, or
``rps:FILE.json`` (a 3-2-1 or an RPS datum file, format in docs/align.md).
Every problem is an :class:`~bofr_core.errors.InputError` naming the setting
or the file and the fix.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ..errors import InputError

KINDS = ("surface", "edge", "hole", "region")
"""Datum target kinds: a surface point (locks along the normal), a contour point
(locks in the plane, across the contour), a hole centre, a surface region (a
primary plane)."""

TILTS = ("normal", "best-fit")
"""How ``holes:`` fixes the tilt: the scan's surface normal at the first hole
onto the CAD's, or the best fit's (the best-fit surface as primary datum)."""

_NAMED_DIRECTIONS = ("normal", "contour", "plane")
DEFAULT_DIRECTIONS = {"surface": ("normal",), "region": ("normal",), "edge": ("contour",), "hole": ("plane",)}
LEVEL_NAMES = ("primary", "secondary", "tertiary")
_HOLE_NAME = re.compile(r"^H[1-9][0-9]*$")
_USAGE = "use best-fit, none, holes:H1,H2[,tilt=normal|best-fit] or rps:FILE.json"

Direction = Union[str, tuple[float, float, float]]


@dataclass(frozen=True)
class DatumTarget:
    """One datum feature of a 3-2-1 or RPS alignment, CAD frame, mm.

    Attributes
    ----------
    name : str
    kind : str
        One of :data:`KINDS`; ``None`` until resolved for an RPS point whose
        kind is left to the geometry (on the CAD contour: edge, else surface).
    level : int
        0 primary, 1 secondary, 2 tertiary; every RPS point is level 0. A
        level only moves what the levels before it left free.
    point : tuple of 3 float or None
        Nominal point (a region's centre); None for a hole given by name.
    hole : str or None
        Hole name (``"H1"``, as in the report) for ``kind == "hole"``.
    radius : float
        Radius of a region, mm (0 otherwise).
    directions : tuple
        Locked directions: ``"normal"`` (CAD surface normal), ``"contour"``
        (outward in-plane normal of the CAD contour), ``"plane"`` (both
        in-plane directions), or unit vectors (CAD axes).
    """

    name: str
    kind: Optional[str]
    level: int
    point: Optional[tuple[float, float, float]] = None
    hole: Optional[str] = None
    radius: float = 0.0
    directions: tuple[Direction, ...] = ()


@dataclass(frozen=True)
class AlignmentSpec:
    """A parsed ``--align`` setting.

    Attributes
    ----------
    method : str
        ``"best-fit"``, ``"none"``, ``"holes"``, ``"3-2-1"`` or ``"rps"``.
    text : str
        The setting as given.
    holes : tuple of str
        ``holes``: the two datum holes, the first fixes the position, the
        second the rotation about the normal.
    tilt : str
        ``holes``: one of :data:`TILTS`.
    targets : tuple of DatumTarget
        ``3-2-1`` and ``rps``: the datum features.
    path : str or None
        The datum file, for ``3-2-1`` and ``rps``.
    """

    method: str
    text: str
    holes: tuple[str, ...] = ()
    tilt: str = "normal"
    targets: tuple[DatumTarget, ...] = ()
    path: Optional[str] = None

    @property
    def is_datum(self) -> bool:
        """True for the datum methods (holes, 3-2-1, RPS)."""
        return self.method in ("holes", "3-2-1", "rps")


BEST_FIT = AlignmentSpec("best-fit", "best-fit")


def parse_alignment(text: Union[str, AlignmentSpec, None]) -> AlignmentSpec:
    """Parse an ``--align`` setting.

    Parameters
    ----------
    text : str, AlignmentSpec or None
        ``best-fit`` (also None or ``""``), ``none``,
        ``holes:H1,H2[,tilt=normal|best-fit]``, ``rps:FILE.json`` (the file
        says whether it is a 3-2-1 or an RPS alignment) or ``3-2-1:FILE.json``.

    Returns
    -------
    AlignmentSpec

    Raises
    ------
    InputError
        Unknown method, bad hole list, unreadable or invalid datum file.
    """
    if isinstance(text, AlignmentSpec):
        return text
    t = (text or "best-fit").strip()
    head, sep, rest = t.partition(":")
    head = head.strip().lower()
    if not sep and head in ("best-fit", "none"):
        return BEST_FIT if head == "best-fit" else AlignmentSpec("none", "none")
    if head == "holes" and sep:
        return _parse_holes(t, rest)
    if head in ("rps", "3-2-1") and sep:
        if not rest.strip():
            raise InputError(f"--align {t!r}: no datum file given; {_USAGE}")
        return read_datum_file(rest.strip(), text=t)
    raise InputError(f"--align {t!r}: unknown alignment; {_USAGE}")


def _parse_holes(text: str, rest: str) -> AlignmentSpec:
    names, tilt = [], "normal"
    for tok in (x.strip() for x in rest.split(",")):
        if tok.lower().startswith("tilt="):
            tilt = tok.split("=", 1)[1].strip().lower()
            if tilt not in TILTS:
                raise InputError(f"--align {text!r}: tilt must be one of {', '.join(TILTS)}, got {tilt!r}")
        elif _HOLE_NAME.match(tok.upper()):
            names.append(tok.upper())
        else:
            raise InputError(f"--align {text!r}: {tok!r} is not a hole name; holes are named H1, H2, ... "
                             "as in the report's hole table")
    if len(names) != 2 or names[0] == names[1]:
        raise InputError(f"--align {text!r}: give two different holes, e.g. holes:H1,H2 (the first fixes the "
                         "position, the second the rotation)")
    return AlignmentSpec("holes", text, holes=tuple(names), tilt=tilt)


# ---------------------------------------------------------------------------- datum files
def read_datum_file(path: Union[str, Path], text: Optional[str] = None) -> AlignmentSpec:
    """Read a 3-2-1 or RPS datum file (JSON, CAD frame, mm; format in docs/align.md).

    Parameters
    ----------
    path : str or Path
    text : str, optional
        The ``--align`` setting it came from (for the messages and the spec).

    Returns
    -------
    AlignmentSpec
        ``method`` ``"3-2-1"`` (sections ``primary``, ``secondary``,
        ``tertiary``) or ``"rps"`` (``points``).
    """
    p = Path(path)
    where = f"alignment file {p}"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"{where}: cannot read it ({e.strerror or e}); check the path given to --align") from e
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{where}: not valid JSON ({e}); see docs/align.md for the format") from e
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a JSON object with 'primary'/'secondary'/'tertiary' or 'points'")
    units = d.get("units", "mm")
    if units != "mm":
        raise InputError(f"{where}: units must be \"mm\", got {units!r}; convert the points to millimetres")
    kind = str(d.get("type", "3-2-1" if "primary" in d else "rps")).lower()
    if kind == "3-2-1":
        targets = _three_two_one(d, where)
    elif kind == "rps":
        if not isinstance(d.get("points"), list) or not d["points"]:
            raise InputError(f"{where}: an RPS file needs a non-empty 'points' list")
        targets = [_entry(e, 0, f"RPS{i + 1}", None, where) for i, e in enumerate(d["points"])]
    else:
        raise InputError(f"{where}: type must be \"3-2-1\" or \"rps\", got {kind!r}")
    names = [t.name for t in targets]
    if len(set(names)) != len(names):
        raise InputError(f"{where}: datum names repeat ({', '.join(names)}); give each a unique name")
    return AlignmentSpec(kind, text or f"rps:{p}", targets=tuple(targets), path=str(p))


def _three_two_one(d: dict, where: str) -> list[DatumTarget]:
    """Targets of the primary, secondary and tertiary sections (each required)."""
    out: list[DatumTarget] = []
    for level, sec in enumerate(LEVEL_NAMES):
        if sec not in d:
            raise InputError(f"{where}: a 3-2-1 alignment needs a '{sec}' section (docs/align.md)")
        out += _section(d[sec], level, sec, where)
    return out


def _section(s: Any, level: int, sec: str, where: str) -> list[DatumTarget]:
    """One 3-2-1 section: a list of datum entries or the short forms of docs/align.md."""
    default_kind = "surface" if level == 0 else "edge"
    label = f"{where}, {sec}"
    if isinstance(s, list):
        return [_entry(e, level, f"{sec}{i + 1}", default_kind, label) for i, e in enumerate(s)]
    if not isinstance(s, dict):
        raise InputError(f"{label}: expected an object or a list of datum entries")
    common = {k: s[k] for k in ("kind", "direction", "directions") if k in s}
    if "region" in s:
        r = s["region"]
        if not isinstance(r, dict) or "center" not in r or "radius" not in r:
            raise InputError(f"{label}: a region is {{\"center\": [x, y, z], \"radius\": r}} (mm)")
        return [_entry({"name": s.get("name", sec), "point": r["center"], "radius": r["radius"], "kind": "region",
                        **common}, level, sec, default_kind, label)]
    if "points" in s:
        pts = s["points"]
        if not isinstance(pts, list) or not pts:
            raise InputError(f"{label}: 'points' must be a non-empty list of [x, y, z]")
        return [_entry({"point": q, **common}, level, f"{sec}{i + 1}", default_kind, label)
                for i, q in enumerate(pts)]
    return [_entry(s, level, sec, default_kind, label)]


def _entry(e: Any, level: int, name: str, default_kind: Optional[str], where: str) -> DatumTarget:
    """One datum entry: ``point`` or ``hole``, optional ``name``, ``kind``, ``direction(s)``, ``radius``."""
    if not isinstance(e, dict):
        raise InputError(f"{where}: datum {name}: expected an object with 'point' or 'hole'")
    name = str(e.get("name", name))
    label = f"{where}: datum {name}"
    hole = e.get("hole")
    kind = e.get("kind", "hole" if hole is not None else default_kind)
    if kind is not None and kind not in KINDS:
        raise InputError(f"{label}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    point = None
    if kind == "hole":
        if hole is None or not _HOLE_NAME.match(str(hole).upper()):
            raise InputError(f"{label}: a hole datum names its hole, e.g. \"hole\": \"H1\" (as in the report)")
        hole = str(hole).upper()
    else:
        point = _vector(e.get("point"), f"{label}: 'point'")
    radius = 0.0
    if kind == "region":
        radius = _number(e.get("radius"), f"{label}: 'radius'")
        if radius <= 0:
            raise InputError(f"{label}: the region radius must be > 0 mm, got {radius:g}")
    raw = e.get("directions", e.get("direction"))
    dirs = DEFAULT_DIRECTIONS.get(kind or "", ()) if raw is None else _directions(raw, label)
    return DatumTarget(name, kind, level, point, hole, radius, dirs)


def _number(x: Any, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number (mm), got {x!r}") from None
    if not np.isfinite(v):
        raise InputError(f"{what} must be finite, got {x!r}")
    return v


def _vector(x: Any, what: str) -> tuple[float, float, float]:
    if not isinstance(x, (list, tuple)) or len(x) != 3:
        raise InputError(f"{what} must be [x, y, z] (mm, CAD frame), got {x!r}")
    return tuple(_number(c, what) for c in x)  # type: ignore[return-value]


def _directions(raw: Any, what: str) -> tuple[Direction, ...]:
    """``"normal"``, ``"contour"``, ``"plane"``, axis letters (``"x"``, ``"yz"``), a vector or a list of those."""
    items = raw if isinstance(raw, list) and raw and not isinstance(raw[0], (int, float)) else [raw]
    out: list[Direction] = []
    for it in items:
        if isinstance(it, str):
            s = it.strip().lower()
            if s in _NAMED_DIRECTIONS:
                out.append(s)
            elif s and set(s) <= set("xyz"):
                out += [tuple(float(c == a) for c in "xyz") for a in s]  # type: ignore[misc]
            else:
                raise InputError(f"{what}: direction {it!r} is not one of normal, contour, plane, x, y, z "
                                 "or a vector [dx, dy, dz]")
        else:
            v = np.asarray(_vector(it, f"{what}: direction"))
            n = float(np.linalg.norm(v))
            if n == 0:
                raise InputError(f"{what}: direction {it!r} has zero length")
            out.append(tuple(float(c) for c in v / n))  # type: ignore[arg-type]
    return tuple(out)
