"""Per-vertex deviations CSV
=========================

``deviations.csv``: one row per registered scan vertex, in the input scan's
vertex order (the registered mesh keeps it), so row ``i`` is vertex ``i`` of
the scan file and of ``registered.ply``::

    # units: mm; BOFR Inspect 0.1.0
    index,x_mm,y_mm,z_mm,deviation_mm,strain,region_id
    0,1.25,0.0,-0.0031,0.0012,3.1e-06,
    ...

``x, y, z`` are the registered coordinates (CAD frame), ``deviation_mm`` the
signed surface deviation (the ``deviation`` property of ``registered.ply``),
``strain`` the registration strain (dimensionless), ``region_id`` the defect
region (``R<id>`` in the report) or empty. Floats are written with Python's
shortest round-trip repr, so they read back bit-identical.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from bofr_core import __version__

COLUMNS = ("index", "x_mm", "y_mm", "z_mm", "deviation_mm", "strain", "region_id")


def deviations_csv(insp: Any) -> str:
    """The CSV text of an inspection (see the module docstring).

    Parameters
    ----------
    insp : bofr_core.pipeline.Inspection

    Returns
    -------
    str
        Lines end with ``\\n``.
    """
    v = np.asarray(insp.registered.vertices, dtype=np.float64)
    dev = np.asarray(insp.defects.deviation, dtype=np.float64)
    strain = np.asarray(insp.criteria.vertex_strain, dtype=np.float64)
    rid = np.asarray(insp.defects.region_id, dtype=np.int64)
    n = len(v)
    if not (dev.shape == strain.shape == rid.shape == (n,)):
        raise ValueError(f"per-vertex arrays do not match the {n} registered vertices")
    # repr() of a Python float is the shortest string that round-trips exactly.
    x, y, z = (v[:, k].tolist() for k in range(3))
    d, s = dev.tolist(), strain.tolist()
    r = ["" if i < 0 else str(i) for i in rid.tolist()]
    iso = getattr(insp, "isolation", None)  # vertices left out as not the part have no row; index = input's
    idx = list(range(n)) if iso is None or not iso.n_excluded else iso.part_index.tolist()
    lines = [f"# units: mm; BOFR Inspect {__version__}", ",".join(COLUMNS)]
    lines += [f"{idx[i]},{x[i]!r},{y[i]!r},{z[i]!r},{d[i]!r},{s[i]!r},{r[i]}" for i in range(n)]
    return "\n".join(lines) + "\n"
