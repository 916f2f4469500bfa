"""The CAD kernel session
======================

gmsh (with OpenCASCADE) is one global state per process: :func:`session`
initialises it (or reuses a caller's, restoring its options and model after),
one reader at a time under a lock, quiet (:func:`quiet` also silences
OpenCASCADE's own prints); reading a file, its topology (one surface body or
one solid, else an error) and the exact-geometry queries the reader shares.
"""
from __future__ import annotations

import contextlib
import os
import re
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence, Union

import numpy as np

from ..errors import InputError
from ..geometry import unit

_LOCK = threading.RLock()  # gmsh is one global state per process: one reader at a time


@contextlib.contextmanager
def quiet() -> Iterator[list[str]]:
    """Route the kernel's own prints (OpenCASCADE writes to fd 1 and 2) to a
    temporary file; its text is appended to the yielded list.

    File descriptors are process-wide: another thread's prints during the
    call land here too (calls are short and under the module lock)."""
    import sys

    text: list[str] = []
    for s in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            s.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield text
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            raw = tmp.read().decode("utf-8", "replace")
            text.append(re.sub(r"\x1b\[[0-9;]*m", "", raw))


_OPTIONS: dict[str, Union[float, str]] = {
    "General.Terminal": 0, "General.Verbosity": 2, "General.NumThreads": 1, "Mesh.MaxNumThreads2D": 1,
    "Geometry.OCCTargetUnit": "MM", "Geometry.OCCSewFaces": 0, "Geometry.OCCImportLabels": 0,
    "Mesh.MeshSizeFromPoints": 0, "Mesh.MeshSizeFromCurvature": 0, "Mesh.MeshSizeExtendFromBoundary": 0,
    "Mesh.MeshSizeMin": 0, "Mesh.MeshSizeMax": 1e22, "Mesh.Algorithm": 6,
}


@contextlib.contextmanager
def session() -> Iterator[Any]:
    """gmsh, initialised (or reused), quiet, with a fresh model; everything restored after.

    One reader at a time per process (the module lock); separate processes
    (Dask workers) each have their own gmsh. Initialised without gmsh's SIGINT
    handler, so it works outside the main thread and Ctrl-C stays Python's.
    """
    try:
        import gmsh
    except ImportError as exc:
        raise InputError(f"reading STEP or IGES needs gmsh ({exc}): install the cad extra: "
                         "pip install -e '.[cad]'") from None

    with _LOCK:
        owner = not gmsh.isInitialized()
        if owner:
            gmsh.initialize(readConfigFiles=False, interruptible=False)
            prev_model = None
            saved: dict[str, Union[float, str]] = {}
        else:
            prev_model = gmsh.model.getCurrent()
            saved = {k: (gmsh.option.getString(k) if isinstance(v, str) else gmsh.option.getNumber(k))
                     for k, v in _OPTIONS.items()}
        try:
            for k, v in _OPTIONS.items():
                (gmsh.option.setString if isinstance(v, str) else gmsh.option.setNumber)(k, v)
            name = f"bofr-brep-{os.getpid()}-{threading.get_ident()}-{time.monotonic_ns()}"
            gmsh.model.add(name)
            gmsh.logger.start()
            try:
                yield gmsh
            finally:
                gmsh.logger.stop()
                with contextlib.suppress(Exception):
                    gmsh.model.mesh.removeSizeCallback()
                with contextlib.suppress(Exception):
                    gmsh.model.remove()
        finally:
            if owner:
                gmsh.finalize()
            else:
                for k, v in saved.items():
                    (gmsh.option.setString if isinstance(v, str) else gmsh.option.setNumber)(k, v)
                if prev_model:
                    with contextlib.suppress(Exception):
                        gmsh.model.setCurrent(prev_model)


def _kernel_error(p: Path, exc: Exception, printed: list[str]) -> InputError:
    said = " ".join(s.strip() for s in printed if s.strip())
    said = re.sub(r"\*+", "", said).strip()
    detail = said or str(exc)
    return InputError(f"{p}: the CAD kernel (OpenCASCADE) cannot read the file ({detail[:300]}); it is corrupt, "
                      "truncated or not STEP/IGES: export it again")


def load(gmsh: Any, p: Path, sew: bool = False) -> None:
    """Load the file into the (empty) current model; ``sew`` joins faces that
    share edges but not topology (usual in IGES; it would unmake a solid)."""
    printed: list[str] = []
    gmsh.option.setNumber("Geometry.OCCSewFaces", int(sew))
    try:
        with quiet() as printed:
            gmsh.model.occ.importShapes(str(p), highestDimOnly=False)
            gmsh.model.occ.synchronize()
    except Exception as exc:  # gmsh raises a bare Exception with its last error
        raise _kernel_error(p, exc, printed) from None


def groups(items: Sequence[int], links: Iterable[tuple[int, int]]) -> list[list[int]]:
    """Connected groups of ``items`` joined by ``links`` (pairs of items), each
    ascending, ordered by their first item."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    items = sorted(items)
    at = {t: i for i, t in enumerate(items)}
    ij = np.array([(at[a], at[b]) for a, b in links], dtype=np.int64).reshape(-1, 2)
    n = len(items)
    _, label = connected_components(coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(n, n)),
                                    directed=False)
    out: dict[int, list[int]] = {}
    for t, k in zip(items, label.tolist()):
        out.setdefault(k, []).append(t)
    return sorted(out.values())


def _connected(gmsh: Any, faces: Sequence[int]) -> list[list[int]]:
    """Groups of faces connected through shared edges."""
    fs = set(faces)
    links = []
    for _, c in gmsh.model.getEntities(1):
        up = sorted(int(f) for f in gmsh.model.getAdjacencies(1, c)[0] if int(f) in fs)
        links += [(up[0], f) for f in up[1:]]
    return groups(faces, links)


def body_faces(gmsh: Any, p: Path) -> tuple[str, list[int]]:
    """``("surface" | "thin solid", faces)``; InputError for an empty file or several parts."""
    if not gmsh.model.getEntities(3) and len(_connected(gmsh, [t for _, t in gmsh.model.getEntities(2)])) > 1:
        gmsh.model.occ.remove(gmsh.model.occ.getEntities(), recursive=True)
        gmsh.model.occ.synchronize()
        load(gmsh, p, sew=True)  # separate faces: sewn, they may make one surface body
    vols = [t for _, t in gmsh.model.getEntities(3)]
    faces = [t for _, t in gmsh.model.getEntities(2)]
    if not faces:
        raise InputError(f"{p}: the file holds no surface or solid (only {len(gmsh.model.getEntities(1))} curves "
                         f"and {len(gmsh.model.getEntities(0))} points): export the part's surfaces or solid")
    if len(vols) > 1:
        raise InputError(f"{p}: the file is an assembly of {len(vols)} solids; BOFR inspects one part: export "
                         "that part alone")
    if vols:
        own = sorted({t for _, t in gmsh.model.getBoundary([(3, vols[0])], oriented=False)})
        free = sorted(set(faces) - set(own))
        if free:
            raise InputError(f"{p}: the file holds a solid and {len(free)} separate surfaces (several parts); "
                             "export the one part alone")
        return "thin solid", own
    groups = _connected(gmsh, faces)
    if len(groups) > 1:
        raise InputError(f"{p}: the file holds {len(groups)} separate surface bodies (an assembly of several "
                         "parts, or faces that are not sewn together); export the one part alone, as a sewn "
                         "surface or a solid")
    return "surface", faces


def loose_entities(gmsh: Any) -> list[str]:
    """Points and curves on no face (construction geometry), e.g. ``["1 points"]``."""
    out = []
    for dim, what in ((0, "points"), (1, "curves")):
        n = sum(1 for _, t in gmsh.model.getEntities(dim) if not len(gmsh.model.getAdjacencies(dim, t)[0]))
        if n:
            out.append(f"{n} {what}")
    return out


def curve_samples(gmsh: Any, c: int, n: int) -> np.ndarray:
    """``n`` points on curve ``c`` equally spaced in arc length (ends included), shape (n, 3)."""
    lo, hi = gmsh.model.getParametrizationBounds(1, c)
    t = np.linspace(lo[0], hi[0], 1025)
    x = np.asarray(gmsh.model.getValue(1, c, t.tolist())).reshape(-1, 3)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))]
    tt = np.interp(np.linspace(0.0, s[-1], n), s, t)
    return np.asarray(gmsh.model.getValue(1, c, tt.tolist())).reshape(-1, 3)


def max_curvature(gmsh: Any, dim: int, tag: int) -> float:
    """Largest absolute curvature sampled on a curve (33 points) or a face (9 x 9), 1/mm."""
    if dim == 1:
        lo, hi = gmsh.model.getParametrizationBounds(1, tag)
        k = np.abs(gmsh.model.getCurvature(1, tag, np.linspace(lo[0], hi[0], 33).tolist()))
        return float(k.max()) if k.size else 0.0
    if gmsh.model.getType(2, tag) == "Plane":
        return 0.0
    lo, hi = gmsh.model.getParametrizationBounds(2, tag)
    u, v = np.meshgrid(np.linspace(lo[0], hi[0], 9), np.linspace(lo[1], hi[1], 9))
    k1, k2, *_ = gmsh.model.getPrincipalCurvatures(tag, np.c_[u.ravel(), v.ravel()].ravel().tolist())
    k = np.abs(np.r_[np.asarray(k1), np.asarray(k2)])
    k = k[np.isfinite(k)]
    return float(k.max()) if k.size else 0.0


def normal_at(gmsh: Any, f: int, pts: np.ndarray) -> np.ndarray:
    uv = gmsh.model.getParametrization(2, f, np.asarray(pts, dtype=np.float64).ravel().tolist())
    return unit(np.asarray(gmsh.model.getNormal(f, list(uv))).reshape(-1, 3))
