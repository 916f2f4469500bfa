"""Frozen entry point of ``bofr-gui`` (PyInstaller; the wheel uses app.main:main)."""
import multiprocessing
import sys

if __name__ == "__main__":
    # The GUI runs each inspection in a spawned child: in a frozen app that child
    # is this executable again, and freeze_support() turns it into the worker.
    multiprocessing.freeze_support()
    from app.main import main

    sys.exit(main())
