"""Frozen entry point of ``bofr`` (PyInstaller; the wheel uses bofr_core.cli:main)."""
import multiprocessing
import sys

if __name__ == "__main__":
    multiprocessing.freeze_support()  # harmless where the core forks; needed wherever it spawns
    from bofr_core.cli import main

    sys.exit(main())
