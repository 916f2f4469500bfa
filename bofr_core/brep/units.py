"""STEP and IGES length units
===========================

:func:`declared_unit` reads the length unit a file declares (a STEP
``LENGTH_UNIT``, an IGES global section's unit flag and name), so that a
conversion to mm is said, and a file that names no unit is refused.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Optional, Union

from ..errors import InputError

PathLike = Union[str, os.PathLike]

_STEP_PREFIX = {"EXA": 1e18, "PETA": 1e15, "TERA": 1e12, "GIGA": 1e9, "MEGA": 1e6, "KILO": 1e3, "HECTO": 1e2,
                "DECA": 1e1, "DECI": 1e-1, "CENTI": 1e-2, "MILLI": 1e-3, "MICRO": 1e-6, "NANO": 1e-9}

_NAMED_MM = {"MM": 1.0, "MILLIMETRE": 1.0, "MILLIMETER": 1.0, "IN": 25.4, "INCH": 25.4, "FT": 304.8,
             "FOOT": 304.8, "M": 1000.0, "METRE": 1000.0, "METER": 1000.0, "CM": 10.0, "KM": 1e6, "MI": 1609344.0,
             "MIL": 0.0254, "THOU": 0.0254, "UM": 1e-3, "MICRON": 1e-3, "UIN": 2.54e-5}
# IGES global parameter 14 (unit flag) -> name, mm per unit; 3 means "see parameter 15".
_IGES_FLAG = {1: ("IN", 25.4), 2: ("MM", 1.0), 4: ("FT", 304.8), 5: ("MI", 1609344.0), 6: ("M", 1000.0),
              7: ("KM", 1e6), 8: ("MIL", 0.0254), 9: ("UM", 1e-3), 10: ("CM", 10.0), 11: ("UIN", 2.54e-5)}


def declared_unit(path: PathLike) -> tuple[str, Optional[float]]:
    """The length unit a STEP or IGES file declares.

    Returns
    -------
    name : str
        ``"MM"``, ``"M"``, ``"IN"``, ... (a STEP conversion-based unit keeps its name).
    to_mm : float or None
        Millimetres per unit; None for a named unit not in the table (the
        kernel still converts it with the file's own factor).

    Raises
    ------
    InputError
        The file names no length unit.
    """
    p = Path(path)
    text = p.read_bytes().decode("latin-1")
    if p.suffix.lower() in (".step", ".stp"):
        return _step_unit(p, text)
    return _iges_unit(p, text)


def _step_unit(p: Path, text: str) -> tuple[str, Optional[float]]:
    found: list[tuple[str, Optional[float]]] = []
    for ent in text.split(";"):
        if "LENGTH_UNIT" not in ent.upper():
            continue
        e = re.sub(r"\s+", "", ent.upper())
        m = re.search(r"SI_UNIT\((?:\.(\w+)\.|\$),\.METRE\.\)", e)
        if m:
            prefix = m.group(1)
            f = 1000.0 * (_STEP_PREFIX.get(prefix, float("nan")) if prefix else 1.0)
            found.append(({"MILLI": "MM", "CENTI": "CM", "KILO": "KM", "MICRO": "UM", None: "M"}.get(prefix,
                                                                                                        f"{prefix}METRE"),
                          f if math.isfinite(f) else None))
            continue
        m = re.search(r"CONVERSION_BASED_UNIT\('([^']*)'", e)
        if m:
            name = m.group(1)
            found.append((name, _NAMED_MM.get(name)))
    if not found:
        raise InputError(f"{p}: the STEP file declares no length unit (no LENGTH_UNIT entity); it is incomplete: "
                         "export it again, in millimetres")
    return found[0]


def _iges_fields(text: str) -> list[str]:
    """Parameters of an IGES global section (Hollerith strings decoded)."""
    lines = [ln for ln in text.splitlines() if len(ln) >= 73 and ln[72] == "G"]
    g = "".join(ln[:72] for ln in lines)
    delim, end = ",", ";"
    out: list[str] = []
    i, cur = 0, ""
    while i < len(g):
        m = re.match(r"\s*(\d+)H", g[i:])
        if m and not cur.strip():
            n = int(m.group(1))
            j = i + m.end()
            cur = g[j:j + n]
            i = j + n
            if len(out) == 0 and cur:
                delim = cur
            elif len(out) == 1 and cur:
                end = cur
            continue
        ch = g[i]
        if ch == delim or ch == end:
            out.append(cur.strip())
            cur = ""
            if ch == end:
                break
        else:
            cur += ch
        i += 1
    return out


def _iges_unit(p: Path, text: str) -> tuple[str, Optional[float]]:
    g = _iges_fields(text)
    flag_txt = g[13].strip() if len(g) > 13 else ""
    name = g[14].strip().upper() if len(g) > 14 else ""
    try:
        flag = int(float(flag_txt)) if flag_txt else None
    except ValueError:
        flag = None
    if flag in _IGES_FLAG:
        return _IGES_FLAG[flag]
    if flag == 3 and name in _NAMED_MM:
        return name, _NAMED_MM[name]
    raise InputError(f"{p}: the IGES file does not say its length unit (global parameters 14-15: "
                     f"{flag_txt or 'empty'!s}, {name or 'empty'}); export it again with the unit set, "
                     "in millimetres")
