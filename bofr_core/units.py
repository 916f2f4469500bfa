"""Units of the two inputs
======================

BOFR works in millimetres. A CAD exported in metres or inches, or a scan in
another unit than its CAD, is recognised from the ratio of the two parts'
sizes as soon as both are read (in milliseconds, instead of a search that
never converges), and refused with the likely unit and the fix;
:func:`convert` applies the user's ``--cad-units``/``--scan-units`` choice.
A CAD and a scan whose sizes or proportions differ by anything else are not
the same part and are refused too.

The size of a part is measured on its surface, weighted by area, so that it
does not depend on the orientation of either file nor on how finely each is
triangulated: the RMS distance to the centroid, and the spreads along the two
main axes (the third, the thickness direction, changes with the sag of a
free-state scan and is not compared).
"""
from __future__ import annotations

import itertools
import math
from typing import Optional

import numpy as np

from .errors import InputError
from .io import MAX_SIZE_MM
from .mesh import Mesh

#: Millimetres per unit of the units :func:`convert` accepts.
UNITS = {"mm": 1.0, "m": 1000.0, "in": 25.4}
#: Size ratio (scan over CAD, after conversion) within which two meshes may be the same part.
SAME_PART = (0.5, 2.0)
_NAMES = {"mm": "millimetres", "m": "metres", "in": "inches"}


class UnitsMismatch(InputError):
    """The CAD and the scan are in different units (or are not the same part).

    Attributes
    ----------
    cad_unit, scan_unit : str or None
        The units the CAD and the scan most likely are in (keys of
        :data:`UNITS`), which :func:`convert` turns into millimetres; both None
        when no unit explains the difference (not the same part).
    ratio : float
        Size of the scan over size of the CAD, as read.
    """

    def __init__(self, message: str, cad_unit: Optional[str], scan_unit: Optional[str], ratio: float) -> None:
        super().__init__(message)
        self.cad_unit, self.scan_unit, self.ratio = cad_unit, scan_unit, ratio

    def __reduce__(self) -> tuple:  # picklable with its units: the GUI runs inspections in a child process
        return (type(self), (str(self), self.cad_unit, self.scan_unit, self.ratio))


def convert(mesh: Mesh, unit: str) -> Mesh:
    """``mesh`` with coordinates given in ``unit``, converted to millimetres.

    Parameters
    ----------
    mesh : Mesh
        Vertices (n, 3) in ``unit``.
    unit : {"mm", "m", "in"}

    Returns
    -------
    Mesh
        ``mesh`` itself for ``"mm"``; otherwise a new mesh with the same faces,
        name and point data and vertices (n, 3) multiplied by :data:`UNITS`.
    """
    if unit not in UNITS:
        raise InputError(f"unknown unit '{unit}'; choose one of {', '.join(UNITS)} (the unit the file is in)")
    if unit == "mm":
        return mesh
    return Mesh(mesh.vertices * UNITS[unit], mesh.faces.copy(), mesh.name, dict(mesh.point_data))


def part_size(mesh: Mesh) -> tuple[float, np.ndarray]:
    """Area-weighted size of a surface.

    Returns
    -------
    rms : float
        RMS distance of the surface to its centroid, in the mesh's unit.
    spread : ndarray, shape (3,)
        Standard deviations along the principal axes, largest first.
    """
    v, f = mesh.vertices, mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    w = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not np.isfinite(w).all() or w.sum() <= 0:
        return 0.0, np.zeros(3)
    w = w / w.sum()
    mid = (a + b + c) / 3.0
    centre = w @ mid
    # Second moments of each triangle about the centroid (exact for a uniform triangle).
    d = [x - centre for x in (a, b, c)]
    cov = sum(np.einsum("t,ti,tj->ij", w, d[i], d[j]) for i in range(3) for j in range(3)) / 12.0
    cov += sum(np.einsum("t,ti,tj->ij", w, d[i], d[i]) for i in range(3)) / 12.0
    spread = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[::-1], 0.0, None))
    return float(math.sqrt(np.trace(cov))), spread


def check_units(cad: Mesh, scan: Mesh, cad_name: str = "the CAD", scan_name: str = "the scan") -> None:
    """Refuse a CAD and a scan that are in different units or are not the same part.

    Parameters
    ----------
    cad, scan : Mesh
        The nominal surface and the scan, as read (units as in their files).
    cad_name, scan_name : str
        How the message names them (usually the file names).

    Raises
    ------
    UnitsMismatch
        The size ratio is that of two units (1000, 25.4 or 1000/25.4, either
        way): the message names the likely unit and the option that converts
        it (``--cad-units m`` ...), and the error carries them for the GUI.
        Or no unit explains it (sizes or proportions differ by more than a
        factor 2): not the same part.
    """
    rms_cad, spread_cad = part_size(cad)
    rms_scan, spread_scan = part_size(scan)
    if rms_cad <= 0 or rms_scan <= 0:
        return  # a surface without area was refused when it was read
    ratio = rms_scan / rms_cad
    lo, hi = SAME_PART
    shape = spread_scan[:2] / np.maximum(spread_cad[:2], 1e-300)
    if lo <= ratio <= hi:
        if np.all((lo <= shape) & (shape <= hi)):
            return
        raise UnitsMismatch(
            f"{cad_name} is about {_dims(spread_cad)} and {scan_name} about {_dims(spread_scan)}: their "
            "proportions differ too much for them to be the same part; check that you chose the right files",
            None, None, ratio)
    best = _likely_units(ratio)
    if best is None:
        raise UnitsMismatch(
            f"{cad_name} is about {_dims(spread_cad)} and {scan_name} about {_dims(spread_scan)} (a size ratio "
            f"of {ratio:.3g}, which no unit explains): they are not the same part; check that you chose the "
            "right files", None, None, ratio)
    cu, su = best
    flags = " ".join(f"--{who}-units {u}" for who, u in (("cad", cu), ("scan", su)) if u != "mm")
    said = " and ".join(f"{name} is in {_NAMES[u]}" for name, u in ((cad_name, cu), (scan_name, su)) if u != "mm")
    alt = _micrometres(cad, scan, cad_name, scan_name, cu, su)
    them = "them" if "mm" not in (cu, su) else "it"
    raise UnitsMismatch(
        f"{cad_name} measures about {_dims(spread_cad)} and {scan_name} about {_dims(spread_scan)} when read "
        f"as millimetres, a size ratio of {ratio:.4g}: most likely {said}; convert with {flags}, or export "
        f"{them} in millimetres{alt}", cu, su, ratio)


def _likely_units(ratio: float) -> Optional[tuple[str, str]]:
    """The (CAD unit, scan unit) that bring the size ratio closest to 1, within :data:`SAME_PART`."""
    lo, hi = SAME_PART
    best, err = None, math.inf
    for cu, su in itertools.product(UNITS, UNITS):
        if cu == su:
            continue  # the same unit on both sides does not change the ratio
        r = ratio * UNITS[su] / UNITS[cu]
        if lo <= r <= hi and abs(math.log(r)) < err:
            best, err = (cu, su), abs(math.log(r))
    return best


def _micrometres(cad: Mesh, scan: Mesh, cad_name: str, scan_name: str, cu: str, su: str) -> str:
    """The other reading of a factor 1000, if plausible: the larger file in micrometres."""
    if {cu, su} != {"m", "mm"}:
        return ""
    big, name = (scan, scan_name) if cu == "m" else (cad, cad_name)
    if big.size <= MAX_SIZE_MM:
        return ""
    return f"; or {name} is in micrometres: export it in millimetres"


def _dims(spread: np.ndarray) -> str:
    """Approximate length x width of a surface from its spreads (exact for a uniform rectangle)."""
    return " x ".join(f"{math.sqrt(12.0) * s:.3g}" for s in spread[:2]) + " mm"
