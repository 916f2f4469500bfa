"""Errors
======

One exception family for the whole core. The CLI and the GUI catch
:class:`BofrError` and show its message; anything else is a bug.
"""
from __future__ import annotations


class BofrError(Exception):
    """Base class of every error the core raises on purpose."""


class InputError(BofrError):
    """A user-supplied file or setting is unusable.

    The message names the file (or setting), says what is wrong and what to do.
    """


class Cancelled(BofrError):
    """The user cancelled a long computation (raised between iterations)."""


class ConvergenceError(BofrError):
    """A numerical method diverged or produced non-finite values."""
