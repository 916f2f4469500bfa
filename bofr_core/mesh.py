"""Triangle meshes
===============

:class:`Mesh` is the one geometric type of the core: vertices in millimetres
and triangles indexing them. It is a light immutable-by-convention container;
derived quantities (edges, half-edges, normals, boundary tables and loops) are
computed on demand and cached.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple, Optional

import numpy as np
import scipy.sparse as sp

from .errors import InputError


class BoundaryHalfEdges(NamedTuple):
    """Each boundary edge of a mesh once, as its one face runs it (the face is on
    the left for counter-clockwise faces), in :attr:`Mesh.half_edges` order.

    Row ``r`` is edge ``s = slots[r]`` of face ``f = faces[r]``:
    ``edges[r] = (mesh.faces[f, s], mesh.faces[f, (s + 1) % 3])``.
    """

    edges: np.ndarray  # (k, 2) int64: oriented vertex pairs
    faces: np.ndarray  # (k,) int64: the face of each
    slots: np.ndarray  # (k,) int64: the edge's place 0..2 in its face


@dataclass(eq=False)
class Mesh:
    """A triangle surface mesh in millimetres.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3), float64
        Vertex coordinates in mm.
    faces : ndarray, shape (m, 3), int64
        Triangles as indices into ``vertices``.
    name : str
        Display name (usually the file name).
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = ""
    point_data: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)

    # ------------------------------------------------------------------ basics
    @property
    def n_vertices(self) -> int:
        """Number of vertices."""
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of triangles."""
        return int(self.faces.shape[0])

    def copy(self, vertices: Optional[np.ndarray] = None, name: Optional[str] = None) -> "Mesh":
        """A new mesh with the same faces and (optionally) new vertices, shape (n, 3)."""
        v = self.vertices.copy() if vertices is None else np.asarray(vertices, dtype=np.float64)
        if v.shape != self.vertices.shape:
            raise InputError(f"mesh {self.name!r}: new vertices have shape {v.shape}, expected "
                             f"{self.vertices.shape} (one row per vertex of the mesh)")
        return Mesh(v, self.faces.copy(), self.name if name is None else name)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds, shape (2, 3): min row then max row."""
        return np.vstack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def size(self) -> float:
        """Diagonal of the bounding box, mm."""
        b = self.bounds
        return float(np.linalg.norm(b[1] - b[0]))

    # ------------------------------------------------------------------ topology
    @cached_property
    def half_edges(self) -> np.ndarray:
        """Oriented half-edges, shape (3m, 2), read-only.

        Row ``s * m + i`` is edge ``s`` of face ``i``:
        ``(faces[i, s], faces[i, (s + 1) % 3])``.
        """
        f = self.faces
        he = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        he.flags.writeable = False
        return he

    @cached_property
    def _edge_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unique edges, the edge of every half-edge, and faces per edge.

        Edges are encoded as one int64 key ``i * n + j`` (i < j) so that
        uniqueness is a 1-D sort, not a row-wise ``np.unique(axis=0)``.
        """
        e = np.sort(self.half_edges, axis=1)
        n = max(self.n_vertices, 1)
        key = e[:, 0] * n + e[:, 1]
        uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
        edges = np.c_[uniq // n, uniq % n].astype(np.int64)
        return edges, inv.ravel(), counts

    @property
    def edges(self) -> np.ndarray:
        """Unique undirected edges, shape (e, 2), each row sorted (i < j), in lexicographic order."""
        return self._edge_table[0]

    @property
    def edge_face_count(self) -> np.ndarray:
        """Number of faces adjacent to each edge of :attr:`edges`, shape (e,)."""
        return self._edge_table[2]

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """Symmetric vertex adjacency, sparse (n, n) with ones on mesh edges."""
        e = self.edges
        n = self.n_vertices
        data = np.ones(2 * len(e))
        a = sp.coo_matrix((data, (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
        return a.tocsr()

    @cached_property
    def boundary_edges(self) -> np.ndarray:
        """Edges used by exactly one face, shape (b, 2), each row sorted, in :attr:`edges` order."""
        return self.edges[self.edge_face_count == 1]

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Vertices on a boundary edge, ascending, int64, shape (k,), read-only."""
        bv = np.unique(self.boundary_edges.ravel())
        bv.flags.writeable = False
        return bv

    @cached_property
    def boundary_half_edges(self) -> "BoundaryHalfEdges":
        """Oriented boundary half-edges with their faces (:class:`BoundaryHalfEdges`), read-only."""
        _, inv, counts = self._edge_table
        rows = np.flatnonzero(counts[inv] == 1)
        m = max(self.n_faces, 1)
        out = BoundaryHalfEdges(self.half_edges[rows], rows % m, rows // m)
        for a in out:
            a.flags.writeable = False
        return out

    @cached_property
    def boundary_loops(self) -> list[np.ndarray]:
        """Closed boundary loops as ordered vertex-index arrays, longest first.

        Uses the oriented boundary half-edges so that loops come out consistently
        ordered; vertices where several loops touch are handled by walking each
        half-edge once.
        """
        bnd = self.boundary_half_edges.edges
        nxt: dict[int, list[int]] = {}
        for a, b in bnd:
            nxt.setdefault(int(a), []).append(int(b))
        used: set[tuple[int, int]] = set()
        loops: list[np.ndarray] = []
        for a0, b0 in bnd:
            a0, b0 = int(a0), int(b0)
            if (a0, b0) in used:
                continue
            loop = [a0]
            a, b = a0, b0
            while True:
                used.add((a, b))
                if b == a0:
                    break
                loop.append(b)
                cands = [c for c in nxt.get(b, []) if (b, c) not in used]
                if not cands:
                    break
                a, b = b, cands[0]
            loops.append(np.asarray(loop, dtype=np.int64))
        loops.sort(key=len, reverse=True)
        return loops

    # ------------------------------------------------------------------ geometry
    def face_normals(self, vertices: Optional[np.ndarray] = None) -> np.ndarray:
        """Unit face normals, shape (m, 3); zero for degenerate faces."""
        v = self.vertices if vertices is None else vertices
        f = self.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)

    def face_areas(self, vertices: Optional[np.ndarray] = None) -> np.ndarray:
        """Triangle areas in mm^2, shape (m,)."""
        v = self.vertices if vertices is None else vertices
        f = self.faces
        return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)

    def vertex_normals(self, vertices: Optional[np.ndarray] = None) -> np.ndarray:
        """Area-weighted unit vertex normals, shape (n, 3)."""
        v = self.vertices if vertices is None else vertices
        f = self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # |fn| = 2 * area
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, f[:, k], fn)
        ln = np.linalg.norm(vn, axis=1, keepdims=True)
        return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)

    def vertex_areas(self, vertices: Optional[np.ndarray] = None) -> np.ndarray:
        """One third of the adjacent triangle areas per vertex, mm^2, shape (n,)."""
        a = self.face_areas(vertices) / 3.0
        out = np.zeros(self.n_vertices)
        for k in range(3):
            np.add.at(out, self.faces[:, k], a)
        return out

    @property
    def area(self) -> float:
        """Total surface area, mm^2."""
        return float(self.face_areas().sum())

    def edge_lengths(self, vertices: Optional[np.ndarray] = None) -> np.ndarray:
        """Length of each edge of :attr:`edges` for the given vertices, shape (e,)."""
        v = self.vertices if vertices is None else vertices
        e = self.edges
        return np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)

    def __repr__(self) -> str:
        return f"Mesh(name={self.name!r}, n_vertices={self.n_vertices}, n_faces={self.n_faces})"
