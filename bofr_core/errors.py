"""Errors
======

One exception family for the whole core. The CLI and the GUI catch
:class:`BofrError` and show its message; anything else is a bug. As in
pyvista's ``core/errors.py``, the specific classes also subclass the builtin
they refine, so callers may catch either.
"""
from __future__ import annotations


class BofrError(Exception):
    """Base class of every error the core raises on purpose."""


class InputError(BofrError, ValueError):
    """A user-supplied file or setting is unusable.

    The message names the file (or setting), says what is wrong and what to do.
    """


class NotPreparedError(BofrError, RuntimeError):
    """An object was used before the call that sets it up (e.g. a registrar's
    ``register`` before ``prepare``)."""


class Cancelled(BofrError):
    """The user cancelled a long computation (raised between iterations)."""


class ConvergenceError(BofrError, ArithmeticError):
    """A numerical method diverged or produced non-finite values."""
