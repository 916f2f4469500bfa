"""Report rendering speed
=====================

Times :func:`bofr_report.write_report` per part (data, 3D images, plots, PDF,
HTML, CSV, writing) on a real inspection of a case-A-sized part (the bundled
demo, case A1: 4,026 scan vertices). The inspection itself is not timed. The
first call is *cold* (it imports pyvista's plotting, matplotlib and reportlab
and creates the GL context); the following calls are *warm*, as in the GUI.
The target is a whole report under 5 s.

Usage::

    python benchmarks/report_speed.py                       # demo, 4 evaluations, 3 warm runs
    python benchmarks/report_speed.py --case A2 --repeat 5  # a synthetic case instead
    env -u DISPLAY python benchmarks/report_speed.py        # headless (EGL / OSMesa)
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bofr_core.data import demo_case  # noqa: E402
from bofr_core.pipeline import InspectionSettings, run_inspection  # noqa: E402

PARTS = ("data_s", "images_3d_s", "images_plots_s", "pdf_s", "html_s", "csv_s", "write_s", "total_s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default=None, help="synthetic case (A1, A2, ...) instead of the demo files")
    ap.add_argument("--method", default="sheet")
    ap.add_argument("--evals", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="warm runs after the cold one")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        if args.case:
            from bofr_core.synthetic import make_case, write_case

            paths = write_case(make_case(args.case, seed=0), Path(tmp) / "case")
            cad, scan = paths["cad"], paths["scan"]
        else:
            cad, scan = demo_case() / "cad.ply", demo_case() / "scan.ply"
        t0 = time.perf_counter()
        insp = run_inspection(cad, scan, InspectionSettings(method=args.method, evals=args.evals, workers=1))
        t_insp = time.perf_counter() - t0
        print(f"inspection of {insp.scan_info.name}: {insp.scan.n_vertices} scan vertices, "
              f"{len(insp.defects.regions)} regions, {len(insp.defects.holes)} holes, "
              f"{len(insp.search.evaluations)} evaluations ({t_insp:.1f} s, not timed below)")
        print(f"display: {os.environ.get('DISPLAY') or '(none: EGL/OSMesa)'}")

        t_import = time.perf_counter()
        from bofr_report import write_report

        t_import = time.perf_counter() - t_import
        runs = []
        for i in range(1 + args.repeat):
            tm: dict[str, float] = {}
            write_report(insp, Path(tmp) / f"out{i}", operator="benchmark", timings=tm)
            runs.append(tm)
        sizes = {p.name: p.stat().st_size for p in (Path(tmp) / "out0").iterdir()}

    print(f"import bofr_report: {t_import * 1000:.0f} ms")
    print(f"{'part':<16}{'cold (s)':>10}{'warm median (s)':>18}{'warm min (s)':>14}")
    for k in PARTS:
        warm = [r[k] for r in runs[1:]] or [float("nan")]
        print(f"{k[:-2]:<16}{runs[0][k]:>10.3f}{statistics.median(warm):>18.3f}{min(warm):>14.3f}")
    print("files: " + ", ".join(f"{n} {s / 1024:.0f} KiB" for n, s in sorted(sizes.items())))
    worst = max(r["total_s"] for r in runs)
    print(f"{'OK' if worst < 5.0 else 'SLOW'}: slowest whole report {worst:.2f} s (target < 5 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
