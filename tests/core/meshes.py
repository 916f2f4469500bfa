"""Small test meshes shared by the core tests."""
import numpy as np

from bofr_core.mesh import Mesh


def grid(nx=6, ny=5, sx=10.0, sy=8.0, z=None):
    """A triangulated nx x ny grid over [0, sx] x [0, sy], height z(x, y) (default flat)."""
    x, y = np.meshgrid(np.linspace(0, sx, nx), np.linspace(0, sy, ny), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), np.zeros(x.size) if z is None else z(x.ravel(), y.ravel())]
    f = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            f += [[a, b, c], [a, c, d]]
    return Mesh(v, np.array(f))
