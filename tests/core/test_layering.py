"""The layers app > bofr_report > bofr_core hold: import-linter contracts
(checked on the tree and shown to catch a violation), a clean-interpreter
import check, and a truly lazy ``bofr_core`` facade."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LAYERS = "Layers: the app over the report renderer over the core"
CORE = "The core never imports Qt, pyvistaqt, matplotlib, the report renderer or the app"
REPORT = "The report renderer never imports Qt"


def lint_imports(cwd: Path, pythonpath: str = "") -> subprocess.CompletedProcess:
    """Run import-linter with the project's contracts (pyproject.toml) in ``cwd``."""
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.fail("lint-imports (import-linter) is not installed: pip install -e '.[test]'")
    env = {**os.environ, "PYTHONPATH": pythonpath} if pythonpath else None
    return subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=cwd, capture_output=True, text=True,
                          env=env)


def python(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a clean interpreter at the repository root."""
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)


def test_import_linter_contracts_hold():
    r = lint_imports(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in (LAYERS, CORE, REPORT):
        assert name in r.stdout, f"contract {name!r} is not configured"


VIOLATIONS = {
    "bofr_core/bad.py": "import bofr_report\n",  # the core above the report
    "bofr_report/bad.py": "import app\nimport PySide6.QtWidgets\n",  # the report above the app, and Qt
}


@pytest.mark.parametrize("path", sorted(VIOLATIONS))
def test_the_contracts_catch_a_violation(tmp_path, path):
    """The contracts of pyproject.toml, run on a toy tree of the three packages with one bad module."""
    for pkg in ("app", "bofr_report", "bofr_core"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "app" / "window.py").write_text("import bofr_report\nimport bofr_core\nimport PySide6\n")
    (tmp_path / path).write_text(VIOLATIONS[path])
    r = lint_imports(tmp_path, pythonpath=str(tmp_path))
    assert r.returncode == 1, r.stdout + r.stderr
    broken = {line[:-len("BROKEN")].strip() for line in r.stdout.splitlines() if line.endswith("BROKEN")}
    assert broken == {LAYERS, CORE if path.startswith("bofr_core") else REPORT}, r.stdout


def test_core_import_pulls_in_no_gui_module():
    r = python(
        "import sys, importlib, pkgutil, bofr_core\n"
        "for m in pkgutil.iter_modules(bofr_core.__path__):\n"
        "    if m.name != '__main__': importlib.import_module('bofr_core.' + m.name)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pyvistaqt', 'app', 'matplotlib')"
        " or m.startswith('pyvista.plotting')]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_import_bofr_core_is_lazy():
    """``import bofr_core`` loads no NumPy, SciPy, VTK nor NOMAD (module ``__getattr__``, as pyvista)."""
    r = python(
        "import sys, bofr_core\n"
        "heavy = ('numpy', 'scipy', 'vtk', 'vtkmodules', 'PyNomad', 'pyvista')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy or m.startswith('bofr_core.')))\n"
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_facade_names_resolve_to_their_modules():
    r = python(
        "import bofr_core, bofr_core.pipeline as p, bofr_core.session as s, bofr_core.errors as e, bofr_core.io as io\n"
        "assert bofr_core.run_inspection is p.run_inspection and bofr_core.load_inspection is s.load_inspection\n"
        "assert bofr_core.InputError is e.InputError and bofr_core.read_mesh is io.read_mesh\n"
        "missing = [n for n in bofr_core.__all__ if not hasattr(bofr_core, n)]\n"
        "assert not missing, missing\n"
        "assert set(bofr_core.__all__) <= set(dir(bofr_core))\n"
        "try:\n"
        "    bofr_core.no_such_name\n"
        "except AttributeError as exc:\n"
        "    assert 'no_such_name' in str(exc)\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
    )
    assert r.returncode == 0, r.stdout + r.stderr
