"""Bundled data: the demo case
============================

The demo case (virtual case study A1 of :mod:`bofr_core.synthetic`, written by
``scripts/make_demo.py``) ships inside the package and is found with
:mod:`importlib.resources`, so it works from a source checkout, an installed
wheel and a frozen desktop bundle alike; no path is ever taken relative to the
source tree.
"""
from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from importlib.resources import files
from pathlib import Path

__all__ = ["DEMO_FILES", "demo_case"]

#: Files of the demo case: nominal CAD, free-state scan, ground truth, named contour zones.
DEMO_FILES = ("cad.ply", "scan.ply", "truth.json", "zones.json")


@functools.lru_cache(maxsize=None)
def demo_case() -> Path:
    """Folder holding the demo case's files (:data:`DEMO_FILES`).

    Returns
    -------
    pathlib.Path
        A real directory. For an ordinary install (and a PyInstaller bundle)
        this is the package's own ``demo`` folder; if the package is imported
        from a zip, the files are copied once into a temporary folder that is
        removed when the interpreter exits.

    Raises
    ------
    bofr_core.errors.InputError
        If the installation lacks a demo file (a broken or partial install).
    """
    root = files(__name__) / "demo"
    missing = [n for n in DEMO_FILES if not root.joinpath(n).is_file()]
    if missing:
        from ..errors import InputError

        raise InputError(f"the demo case is incomplete: {', '.join(missing)} missing from the installed package "
                         f"bofr_core.data ({root}); reinstall BOFR Inspect, or from a source checkout run "
                         "scripts/make_demo.py")
    if isinstance(root, Path):
        return root
    # Not on the file system (zip import): as_file() only handles single files
    # before Python 3.12, so copy the few small files into one folder.
    tmp = Path(tempfile.mkdtemp(prefix="bofr-demo-"))
    atexit.register(shutil.rmtree, tmp, True)
    for name in DEMO_FILES:
        (tmp / name).write_bytes(root.joinpath(name).read_bytes())
    return tmp
