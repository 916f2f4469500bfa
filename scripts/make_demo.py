"""Generate the bundled demo case: virtual case study A1 of bofr_core.synthetic.

A bent 480 x 350 mm aluminium panel with three holes: the nominal CAD mesh
(about 1,100 vertices), the free-state SCAN (about 4,000 vertices: exact
isometric gravity sag, known hole shifts, contour offsets and a dent, 25 um
scanner noise at 95 %), and the ground truth. Units are millimetres.

Writes into the package data folder bofr_core/data/demo (shipped in the wheel
and the desktop bundle, found with bofr_core.data.demo_case()).
Run from the repository root:  python scripts/make_demo.py
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "bofr_core" / "data" / "demo"
sys.path.insert(0, str(ROOT))

from bofr_core.synthetic import make_case, write_case  # noqa: E402


def main() -> None:
    case = make_case("A1", seed=0)
    paths = write_case(case, HERE / "_tmp")
    keep = {"cad": "cad.ply", "scan": "scan.ply", "truth": "truth.json", "zones": "zones.json"}
    for key, name in keep.items():
        src = paths.get(key)
        if src is None:
            src = next(p for k, p in paths.items() if k.startswith(key))
        shutil.move(str(src), HERE / name)
    shutil.rmtree(HERE / "_tmp")
    print(f"demo case: CAD {case.cad.n_vertices} vertices, SCAN {case.scan.n_vertices} vertices -> {HERE}")


if __name__ == "__main__":
    main()
