"""BOFR Inspect desktop application (PySide6 + pyvistaqt).

A view of :mod:`bofr_core.pipeline`: no algorithm lives here. Start it with
``bofr-gui`` or ``python -m app``.
"""
