"""The report renders with no display, and ``bofr inspect --report`` wires it."""
from __future__ import annotations

import json
import pickle
import subprocess
import sys

import pypdf

from reporttools import DEMO, ROOT, picklable, subprocess_env

CHILD = """
import os, pickle, sys, json
assert not os.environ.get("DISPLAY")
from bofr_report import write_report
insp = pickle.load(open(sys.argv[1], "rb"))
paths = write_report(insp, sys.argv[2], operator="headless")
import vtk
print(json.dumps({k: str(v) for k, v in paths.items()}))
"""


def test_report_without_display(report_case, tmp_path):
    blob = tmp_path / "insp.pkl"
    blob.write_bytes(pickle.dumps(picklable(report_case.insp)))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", CHILD, str(blob), str(out)], cwd=ROOT, env=subprocess_env(),
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    paths = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(paths) == {"report_pdf", "report_html", "deviations_csv"}
    reader = pypdf.PdfReader(paths["report_pdf"])
    assert sum(len(p.images) for p in reader.pages) == 6
    # Same inspection, same numbers: the CSV does not depend on the renderer.
    assert (out / "deviations.csv").read_bytes() == report_case.paths["deviations_csv"].read_bytes()
    # No X server warning leaks to the user's terminal.
    assert "X server" not in r.stderr and "DISPLAY" not in r.stderr


def test_cli_inspect_report(tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run(
        [sys.executable, "-m", "bofr_core", "inspect", str(DEMO / "cad.ply"), str(DEMO / "scan.ply"), "-o", str(out),
         "--evals", "2", "--workers", "1", "--report", "--quiet"],
        cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=280,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("registered.ply", "result.json", "members.npz", "report.pdf", "report.html", "deviations.csv"):
        assert (out / name).stat().st_size > 0, name
    doc = json.loads((out / "result.json").read_text())
    lines = (out / "deviations.csv").read_text().splitlines()
    assert len(lines) == 2 + doc["surface"]["n_vertices"]


BLOCK_REPORTLAB = """
import sys
sys.modules["reportlab"] = None  # as if the report extra were not installed
from bofr_core.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_cli_report_without_extras_says_how_to_install(tmp_path):
    out = tmp_path / "noextra"
    r = subprocess.run(
        [sys.executable, "-c", BLOCK_REPORTLAB, "inspect", str(DEMO / "cad.ply"), str(DEMO / "scan.ply"), "-o",
         str(out), "--evals", "1", "--workers", "1", "--report", "--quiet"],
        cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=280,
    )
    assert r.returncode == 2, r.stdout + r.stderr  # EXIT_INPUT, not an internal error
    assert "pip install -e '.[report]'" in r.stderr
    assert "reportlab" in r.stderr
    assert "internal error" not in r.stderr
