"""Settings schema
===============

One schema for every setting a user gives -- the ``bofr`` flags, the
``--zones`` file, the GUI's fields and the settings a saved session holds --
and the JSON reader of every user file: types, ranges, sizes and nesting depth
are checked before anything uses a value. A violation is an
:class:`~bofr_core.errors.InputError` of one line that names the setting (its
CLI flag, or the file and key), says what is wrong and what is expected.
:class:`~bofr_core.pipeline.InspectionSettings` checks itself with
:func:`check_settings`; a session's ``result.json`` is checked by
:mod:`bofr_core.result_schema` (its settings by this schema), its
``members.npz`` by :func:`bofr_core.session.read_members`.
"""
from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from .errors import InputError

MAX_DEPTH = 32
"""Deepest nesting of lists and objects accepted in a user's JSON file (ours need 8)."""

MAX_JSON_BYTES = 256 << 20
"""Largest JSON file read (a session's ``result.json`` of a million-vertex scan is a few MB)."""

MAX_ITEMS = 100_000
"""Most zones, probes, sections, evaluations ... in one list."""

MAX_POINTS = 1_000_000
"""Most points of one zone polyline, or vertex ids of one zone."""

UNITS = ("mm", "m", "in")
"""Units a mesh file may be given in (``--cad-units``/``--scan-units``; :mod:`bofr_core.units`)."""


@dataclass(frozen=True)
class Spec:
    """What one scalar setting may be.

    ``kind`` is ``"int"``, ``"real"`` (finite), ``"bool"``, ``"str"`` or
    ``"choice"``; ``lo``/``hi`` bound it (excluded when ``open_lo``/``open_hi``);
    ``none`` accepts None; ``flag`` is the CLI flag that sets it, ``unit`` its unit.
    """

    kind: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    open_lo: bool = False
    open_hi: bool = False
    none: bool = False
    choices: Optional[Callable[[], Sequence[str]]] = None
    flag: str = ""
    unit: str = ""

    def expected(self) -> str:
        """What the setting must be, in words."""
        if self.kind == "bool":
            return "true or false"
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices() if self.choices else ())
        if self.kind == "str":
            return "a text"
        what = "an integer" if self.kind == "int" else "a number"
        unit = f" {self.unit}" if self.unit else ""
        lo, hi = (None if x is None else f"{int(x)}" if self.kind == "int" else f"{x:g}" for x in (self.lo, self.hi))
        if lo is not None and hi is not None:
            return f"{what} in {'(' if self.open_lo else '['}{lo}, {hi}{')' if self.open_hi else ']'}{unit}"
        if lo is not None:
            return f"{what} {'>' if self.open_lo else '>='} {lo}{unit}"
        return f"{what} in{unit}" if unit else what


def _methods() -> Sequence[str]:
    from .registration.methods import METHODS

    return list(METHODS)


def _sides() -> Sequence[str]:
    from .brep import SIDES

    return list(SIDES)


def _presets() -> Sequence[str]:
    return ("tolerance", "surface")


SETTINGS: dict[str, Spec] = {
    "method": Spec("choice", choices=_methods, flag="--method"),
    "evals": Spec("int", 1, 10_000, none=True, flag="--evals"),
    "tolerance": Spec("real", 0, 1e4, open_lo=True, flag="--tolerance", unit="mm"),
    "noise": Spec("real", 0, 1e3, open_lo=True, flag="--noise", unit="mm"),
    "w": Spec("real", 0, 1, open_hi=True, flag="--w"),
    "seed": Spec("int", 0, 2**31 - 1, flag="--seed"),
    "align": Spec("bool", flag="--no-align"),
    "alignment": Spec("str", flag="--align"),
    "select": Spec("int", 0, 9_999, none=True, flag="--select"),
    "max_scan_triangles": Spec("int", 100, 2**31 - 1, flag="--max-scan-triangles"),
    "workers": Spec("int", 1, 64, flag="--workers"),
    "elastic_limit": Spec("bool", flag="--elastic-limit"),
    "yield_strength_mpa": Spec("real", 0, 1e6, open_lo=True, unit="MPa"),
    "youngs_modulus_mpa": Spec("real", 0, 1e8, open_lo=True, unit="MPa"),
    "alpha": Spec("real", 0, 0.5, open_lo=True, open_hi=True),
    "time_limit": Spec("real", 0, 1e7, open_lo=True, none=True, flag="--time-limit", unit="s"),
    "cad_chord_tol": Spec("real", 0, 100, open_lo=True, flag="--cad-chord-tol", unit="mm"),
    "cad_side": Spec("choice", none=True, choices=_sides, flag="--cad-side"),
    "cad_units": Spec("choice", choices=lambda: UNITS, flag="--cad-units"),
    "scan_units": Spec("choice", choices=lambda: UNITS, flag="--scan-units"),
}
"""The scalar inspection settings (:class:`~bofr_core.pipeline.InspectionSettings`);
``bounds``, ``zones``, ``colour_scale``, ``probes`` and ``sections`` have their own checks."""

REGISTER: dict[str, Spec] = {
    "lam": Spec("real", 0, 1e9, open_lo=True, flag="--lam"),
    "beta": Spec("real", 0, 1e6, open_lo=True, flag="--beta"),
    "w": Spec("real", 0, 1, open_hi=True, flag="--w"),
    "max_iter": Spec("int", 1, 100_000, flag="--max-iter"),
    "tol": Spec("real", 0, 1, flag="--tol"),
    "noise": Spec("real", 0, 1e3, open_lo=True, flag="--noise", unit="mm"),
    "cad_units": SETTINGS["cad_units"],
    "scan_units": SETTINGS["scan_units"],
}
"""The settings of ``bofr register``."""

SEED = Spec("int", 0, 2**31 - 1, flag="--seed")
"""A seed (``bofr synth --seed``)."""


# ---------------------------------------------------------------------- values
def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def is_int(v: Any) -> bool:
    """An integer (Python or NumPy), not a bool."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_real(v: Any) -> bool:
    """A finite number (int or float, Python or NumPy), not a bool."""
    if not isinstance(v, (int, float, np.integer, np.floating)) or isinstance(v, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer beyond any float
        return False


def check_value(spec: Spec, value: Any, label: str) -> Any:
    """``value`` checked against ``spec`` and normalised (int, float, bool, str or None)."""
    if value is None and spec.none:
        return None
    bad = InputError(f"{label} must be {spec.expected()}, got {_show(value)}")
    if spec.kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise bad
        return bool(value)
    if spec.kind in ("str", "choice"):
        if not isinstance(value, str) or len(value) > int(spec.hi or 4096):
            raise bad
        if spec.kind == "choice" and spec.choices is not None and value not in spec.choices():
            raise bad
        return value
    if not (is_int(value) if spec.kind == "int" else is_real(value)):
        raise bad
    x = int(value) if spec.kind == "int" else float(value)
    if spec.lo is not None and (x < spec.lo or (spec.open_lo and x == spec.lo)):
        raise bad
    if spec.hi is not None and (x > spec.hi or (spec.open_hi and x == spec.hi)):
        raise bad
    return x


def check_values(specs: Mapping[str, Spec], values: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """Every key of ``specs`` present in ``values``, checked; see :func:`check_settings` for ``where``."""
    return {k: check_value(spec, values[k], _label(k, spec, where)) for k, spec in specs.items() if k in values}


def _label(key: str, spec: Optional[Spec], where: str) -> str:
    if where:
        return f"{where}.{key}"
    return spec.flag if spec is not None and spec.flag else key


def _real_list(v: Any, n: Optional[int], label: str, what: str) -> list[float]:
    """A list of finite numbers, of length ``n`` when given."""
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n) or not all(is_real(x) for x in v):
        raise InputError(f"{label} must be {what}, got {_show(v)}")
    return [float(x) for x in v]


def _list(v: Any, label: str, what: str, most: int = MAX_ITEMS) -> list:
    if not isinstance(v, (list, tuple)):
        raise InputError(f"{label} must be a list of {what}, got {_show(v)}")
    if len(v) > most:
        raise InputError(f"{label} holds {len(v)} {what}; at most {most} are accepted")
    return list(v)


def _object(v: Any, label: str, what: str = "") -> dict:
    if not isinstance(v, Mapping):
        raise InputError(f"{label} must be a JSON object ({{...}}){what}, got {_show(v)}")
    return dict(v)


# ---------------------------------------------------------------------- inspection settings
def check_settings(values: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """The inspection settings in ``values``, checked and normalised.

    Parameters
    ----------
    values : mapping
        Setting name -> value (:meth:`InspectionSettings.to_dict` keys;
        unknown keys are left out of the result).
    where : str
        Empty for settings given on the command line or in the GUI (messages
        name the CLI flag, ``--tolerance``); otherwise where they were read,
        ``"result.json: settings"`` (messages say ``result.json: settings.tolerance``).

    Returns
    -------
    dict
        The known settings, ints as int, numbers as float, ``bounds`` as
        ``{name: (low, high)}``, zones, scale, probes and sections as plain JSON.

    Raises
    ------
    InputError
        The first setting of the wrong type, out of range, too large or nested too deeply.
    """
    d = _object(values, where or "the settings")
    out = check_values(SETTINGS, d, where)
    if "bounds" in d:
        out["bounds"] = check_bounds(d["bounds"], _label("bounds", None, where) if where else "--bounds")
    if "zones" in d:
        out["zones"] = check_zones(d["zones"], _label("zones", None, where) if where else "--zones")
    if "colour_scale" in d:
        out["colour_scale"] = check_colour_scale(d["colour_scale"], _label("colour_scale", None, where))
    if "probes" in d:
        out["probes"] = check_probes(d["probes"], _label("probes", None, where) if where else "--probe")
    if "sections" in d:
        out["sections"] = check_sections(d["sections"], _label("sections", None, where) if where else "--section")
    if "exclude_vertices" in d:
        ids = d["exclude_vertices"]
        ids = ids.tolist() if isinstance(ids, np.ndarray) else ids
        if not isinstance(ids, (list, tuple)) or len(ids) > 2**31 or not all(is_int(i) and i >= 0 for i in ids):
            raise InputError(f"{_label('exclude_vertices', None, where)} must be vertex indices of the scan "
                             f"(integers >= 0), got {_show(ids)}: clear the exclusion and select again")
        out["exclude_vertices"] = [int(i) for i in ids]
    return out


def check_bounds(v: Any, label: str = "--bounds") -> dict[str, tuple[float, float]]:
    """Search bounds ``{name: [low, high]}``, low < high, finite."""
    d = _object(v, label)
    if len(d) > 50:
        raise InputError(f"{label} names {len(d)} parameters; a method has at most a few")
    out = {}
    for k, rng in d.items():
        lo, hi = _real_list(rng, 2, f"{label} {k!s}", "two numbers [LOW, HIGH]")
        if not lo < hi:
            raise InputError(f"{label} {k}: LOW must be below HIGH, got {lo:g}:{hi:g}")
        out[str(k)] = (lo, hi)
    return out


ZONE_KEYS = ("name", "polyline", "arc_interval", "arc", "vertex_ids", "width")
"""Keys of a user contour zone (:class:`bofr_core.measure.contours.Zone`)."""


def check_zones(v: Any, label: str = "--zones") -> list[dict[str, Any]]:
    """User contour zones: ``[{"name", one of "polyline" | "arc_interval" | "vertex_ids", "width"?}]``.

    A polyline is 1 to :data:`MAX_POINTS` points of the same 2 or 3 finite
    coordinates (mm); an arc interval two finite numbers (mm); vertex ids 1 to
    :data:`MAX_POINTS` integers >= 0; the width a number > 0 mm.
    """
    zones = _list(v, label, "zones")
    out = []
    for i, z in enumerate(zones):
        zl = f"{label}: zone {i}"
        z = _object(z, zl, ' with a "name" and one of "polyline", "arc_interval" or "vertex_ids"')
        name = z.get("name")
        if not isinstance(name, str) or not name.strip() or len(name) > 200:
            raise InputError(f"{zl}: \"name\" must be a text of 1 to 200 characters, got {_show(name)}")
        zl = f"{label}: zone {i} ({name!r})"
        unknown = sorted(set(map(str, z)) - set(ZONE_KEYS))
        if unknown:
            raise InputError(f"{zl}: unknown keys {unknown}; a zone has {', '.join(ZONE_KEYS)}")
        given = [k for k in ("polyline", "arc_interval", "arc", "vertex_ids") if z.get(k) is not None]
        if len(given) != 1:
            raise InputError(f"{zl}: give exactly one of polyline, arc_interval or vertex_ids (got {given or 'none'})")
        zo: dict[str, Any] = {"name": name}
        key = given[0]
        if key == "polyline":
            zo["polyline"] = _polyline(z[key], f"{zl}: polyline")
        elif key in ("arc_interval", "arc"):
            zo["arc_interval"] = _real_list(z[key], 2, f"{zl}: {key}", "two numbers [s0, s1] (mm along the contour)")
        else:
            ids = _list(z[key], f"{zl}: vertex_ids", "CAD vertex numbers", MAX_POINTS)
            if not ids or not all(is_int(x) and x >= 0 for x in ids):
                raise InputError(f"{zl}: vertex_ids must be a non-empty list of CAD vertex numbers (integers >= 0), "
                                 f"got {_show(z[key])}")
            zo["vertex_ids"] = [int(x) for x in ids]
        if z.get("width") is not None:
            zo["width"] = check_value(Spec("real", 0, 1e4, open_lo=True, unit="mm"), z["width"], f"{zl}: width")
        out.append(zo)
    return out


def _polyline(v: Any, label: str) -> list[list[float]]:
    pts = _list(v, label, "points", MAX_POINTS)
    if not pts:
        raise InputError(f"{label} must hold at least one point [x, y, z] (mm)")
    n = len(pts[0]) if isinstance(pts[0], (list, tuple)) else 0
    if n not in (2, 3):
        raise InputError(f"{label}: point 0 must be [x, y, z] or [x, y] (mm), got {_show(pts[0])}")
    out = []
    for k, p in enumerate(pts):
        if not isinstance(p, (list, tuple)) or len(p) != n or not all(is_real(c) for c in p):
            raise InputError(f"{label}: point {k} must be {n} finite numbers like point 0, got {_show(p)}")
        out.append([float(c) for c in p])
    return out


def check_colour_scale(v: Any, label: str = "colour_scale") -> dict[str, Any]:
    """A colour scale request ``{"preset", "low", "high", "step"}`` (types only:
    :func:`bofr_core.measure.colour_scale.normalise_spec` checks the rest)."""
    d = _object({} if v is None else v, label)
    unknown = sorted(set(map(str, d)) - {"preset", "low", "high", "step"})
    if unknown:
        raise InputError(f"{label}: unknown keys {unknown}; a colour scale has preset, low, high, step")
    out: dict[str, Any] = {}
    if d.get("preset") is not None:
        out["preset"] = check_value(Spec("choice", choices=_presets), d["preset"], f"{label}.preset")
    for k in ("low", "high", "step"):
        if d.get(k) is not None:
            out[k] = check_value(Spec("real", unit="mm"), d[k], f"{label}.{k}")
    return out


def check_probes(v: Any, label: str = "--probe") -> list[Any]:
    """Probe requests: ``{"name"?, "point": [x, y, z]}``, a point, or a CLI ``"[NAME=]X,Y,Z"``."""
    out: list[Any] = []
    for i, p in enumerate(_list(v, label, "probes", 10_000)):
        if isinstance(p, str):
            out.append(_text(p, f"{label} {i}"))
        elif isinstance(p, Mapping):
            name = p.get("name")
            if name is not None and not isinstance(name, str):
                raise InputError(f"{label} {i}: name must be a text, got {_show(name)}")
            out.append({"name": name or "", "point": _real_list(p.get("point"), 3, f"{label} {i}: point",
                                                               "[x, y, z] in mm")})
        else:
            out.append(_real_list(p, 3, f"{label} {i}", "a point [x, y, z] in mm"))
    return out


def check_sections(v: Any, label: str = "--section") -> list[Any]:
    """Section requests: ``{"name"?, "axis", "value"}``, ``{"name"?, "p1", "p2"}`` or a CLI text."""
    out: list[Any] = []
    for i, s in enumerate(_list(v, label, "sections", 10_000)):
        sl = f"{label} {i}"
        if isinstance(s, str):
            out.append(_text(s, sl))
            continue
        d = _object(s, sl)
        o: dict[str, Any] = {}
        if d.get("name") is not None:
            o["name"] = check_value(Spec("str"), d["name"], f"{sl}: name")
        if d.get("axis") is not None:
            ax = d["axis"]
            if not (ax in ("x", "y", "z", "X", "Y", "Z") or (is_int(ax) and 0 <= ax <= 2)):
                raise InputError(f"{sl}: axis must be x, y or z, got {_show(ax)}")
            o["axis"] = ax if isinstance(ax, str) else int(ax)
            o["value"] = check_value(Spec("real", unit="mm"), d.get("value"), f"{sl}: value")
        else:
            o["p1"] = _real_list(d.get("p1"), 3, f"{sl}: p1", "[x, y, z] in mm")
            o["p2"] = _real_list(d.get("p2"), 3, f"{sl}: p2", "[x, y, z] in mm")
        out.append(o)
    return out


def _text(s: str, label: str) -> str:
    if len(s) > 1000:
        raise InputError(f"{label}: {len(s)} characters is too long")
    return s


# ---------------------------------------------------------------------- JSON files
class _NotJson(ValueError):
    pass


def _finite(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise _NotJson(f"the number {text[:40]} is out of range")
    return x


def _constant(text: str) -> Any:
    raise _NotJson(f"{text} is not a JSON number")


def parse_json(text: str, where: str, max_depth: int = MAX_DEPTH) -> Any:
    """Strict JSON of ``text``: no NaN, no infinities, no number beyond a float,
    at most ``max_depth`` levels of nesting; InputError naming ``where`` otherwise."""
    try:
        doc = json.loads(text, parse_float=_finite, parse_constant=_constant)
    except RecursionError:
        raise InputError(f"{where}: nested too deeply (more than {max_depth} levels of lists and objects); "
                         "this is not a file BOFR wrote or documents") from None
    except _NotJson as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    except ValueError as exc:  # JSONDecodeError, and integers of more than 4300 digits
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    check_depth(doc, where, max_depth)
    return doc


def check_depth(doc: Any, where: str, max_depth: int = MAX_DEPTH) -> None:
    """Refuse lists and objects nested deeper than ``max_depth`` (iteratively: no recursion)."""
    stack = [(doc, 1)]
    while stack:
        x, depth = stack.pop()
        items = x.values() if isinstance(x, dict) else x if isinstance(x, list) else None
        if items is None:
            continue
        if depth > max_depth:
            raise InputError(f"{where}: nested too deeply (more than {max_depth} levels of lists and objects); "
                             "this is not a file BOFR wrote or documents")
        stack.extend((c, depth + 1) for c in items if isinstance(c, (dict, list)))


def read_json(path: Path | str, where: str, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """A user's JSON file, read with bounded memory and parsed strictly (:func:`parse_json`).

    Parameters
    ----------
    path : path
    where : str
        How messages name the file, e.g. ``"--zones zones.json"``.
    max_bytes : int
        Larger files are refused before they are read.

    Raises
    ------
    InputError
        Missing, not a regular file (folder, FIFO, device), too large, not
        UTF-8, not valid JSON, or nested too deeply.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except OSError as exc:
        raise InputError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{where}: not a regular file (a folder, a pipe or a device); give a JSON file")
    if st.st_size > max_bytes:
        raise InputError(f"{where}: {st.st_size / 2**20:.0f} MB is too large for this file "
                         f"(at most {max_bytes / 2**20:.0f} MB)")
    try:
        with open(p, "rb") as fh:
            data = fh.read(max_bytes + 1)
        text = data.decode("utf-8-sig")
    except OSError as exc:
        raise InputError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{where}: not UTF-8 text (byte {exc.start}); this is not a JSON file") from None
    return parse_json(text, where)


def read_zones(path: Path | str, where: Optional[str] = None) -> list[dict[str, Any]]:
    """User contour zones from a JSON file: a list of zones, or ``{"units": "mm", "zones": [...]}``
    (what ``bofr synth`` writes); checked by :func:`check_zones`."""
    where = where or f"--zones {path}"
    doc = read_json(path, where, max_bytes=64 << 20)
    if isinstance(doc, dict):
        units = doc.get("units", "mm")
        if units != "mm":
            raise InputError(f"{where}: units must be \"mm\", got {_show(units)}; convert the zones to millimetres")
        if "zones" not in doc:
            raise InputError(f"{where}: expected a list of zones, or an object with \"zones\": [...]")
        doc = doc["zones"]
    return check_zones(doc, where)
