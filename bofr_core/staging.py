"""Output folders as one unit
==========================

Every set of outputs (``registered.ply``, ``result.json``, ``members.npz``
and the report) is written into a staging folder beside its target and
swapped in by one atomic rename: Linux's ``renameat2(RENAME_EXCHANGE)``
exchanges the two folders, so a reader -- or a process killed at any moment
-- sees either the complete old set or the complete new one. The target's
files that are not outputs of the set (the user's own) are carried over as
hard links; outputs of the previous run that this run does not write (an old
``report.pdf``) are not. Staging folders are removed on every exit path, and
those a killed process left are removed by the next write beside them.

:func:`check_output_dir` validates an output folder (``-o``) before any work:
empty, a file, a parent that is a file, a name too long, a folder that cannot
be written or created are refused with one line naming it.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from typing import Iterable, Iterator, Optional, Union

from .errors import InputError
from .progress import CancelToken, check

OUTPUT_FILES = {"registered": "registered.ply", "result": "result.json", "members": "members.npz"}
"""Key -> name of the files :func:`bofr_core.session.write_outputs` writes."""

REPORT_NAMES = ("report.pdf", "report.html", "deviations.csv")
"""The files of the report (``bofr_report.REPORT_FILES``)."""

SET_NAMES = tuple(OUTPUT_FILES.values()) + REPORT_NAMES
"""Every file an output folder of BOFR Inspect may hold."""

STAGE_PREFIX = ".bofr-stage-"
"""Staging folders are ``<parent>/.bofr-stage-<host>-<pid>-<random>`` (``host``: 8 hex digits of the host name)."""

_PROBE_PREFIX = ".bofr-probe-"
_ACTIVE: set[Path] = set()  # this process's staging folders (the CLI removes them on a second Ctrl-C too)
_NAME_MAX = 255
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100

PathLike = Union[str, Path]


def active_stages() -> list[Path]:
    """The staging folders this process is writing (for an emergency exit to remove)."""
    return sorted(_ACTIVE)


def check_output_dir(path: PathLike, flag: str = "-o", *, whole: bool = True) -> Path:
    """Refuse an output folder that cannot receive an output set, before any work.

    Parameters
    ----------
    path : path
        The folder asked for; it may exist (a folder: its files that are not
        BOFR outputs are kept) or not (it is created, with its parents).
    flag : str
        How the messages name it.
    whole : bool
        The folder is replaced as a whole (:func:`staged_folder`): it may not
        be the working folder nor hold subfolders. False for folders written
        file by file (``bofr synth``, ``bofr batch``).

    Returns
    -------
    Path

    Raises
    ------
    InputError
        Empty; a name longer than the file system allows; an existing file;
        a parent that is a file; nowhere writable to create it; with
        ``whole``, the working folder itself (it would be replaced under the
        shell) or a folder holding subfolders.
    """
    p = _named(path, flag)
    try:
        if p.exists() and not p.is_dir():
            raise InputError(f"{flag} {p}: exists and is a file, not a folder; choose another {flag}")
        if p.is_dir() and whole:
            real = p.resolve()
            cwd = Path.cwd().resolve()
            if real == cwd or real in cwd.parents:
                raise InputError(f"{flag} {p} is the working folder (or holds it): the outputs replace their folder "
                                 f"as a whole; give a folder of their own, e.g. {flag} out")
            subdirs = sorted(e.name for e in os.scandir(real) if e.is_dir(follow_symlinks=False))
            if subdirs:
                raise InputError(f"{flag} {p} holds folders ({', '.join(subdirs[:3])}{', ...' if len(subdirs) > 3 else ''}):"
                                 f" the outputs replace their folder as a whole; give a new folder, or one without "
                                 "subfolders")
        _probe(p.resolve().parent if p.is_dir() and whole else p, flag)
    except OSError as exc:
        raise InputError(f"{flag} {_short(p)}: cannot write there ({exc.strerror or exc}); choose a folder you "
                         "can write to") from None
    return p


def check_output_file(path: PathLike, flag: str = "-o") -> Path:
    """Refuse an output file that cannot be written (empty, a folder, a parent that is a file,
    a name too long, nowhere writable), before any work; see :func:`check_output_dir`."""
    p = _named(path, flag)
    try:
        if p.is_dir():
            raise InputError(f"{flag} {p}: is a folder; give the name of the file to write")
        _probe(p.parent if p.parent != p else p, flag)
    except OSError as exc:
        raise InputError(f"{flag} {_short(p)}: cannot write there ({exc.strerror or exc}); choose a folder you "
                         "can write to") from None
    return p


def _named(path: PathLike, flag: str) -> Path:
    """``path`` as a Path, refused if empty or longer than the file system allows."""
    text = os.fspath(path)
    if not str(text).strip():
        raise InputError(f"{flag} is empty: give where to write the outputs, e.g. {flag} out")
    p = Path(text)
    for part in p.parts:
        n = len(os.fsencode(part))
        if n > _NAME_MAX:
            raise InputError(f"{flag} {_short(p)}: the name {part[:24]}... is {n} bytes long, and a file or folder "
                             f"name has at most {_NAME_MAX}: choose a shorter name")
    if len(os.fsencode(os.path.abspath(p))) >= 4000:
        raise InputError(f"{flag} {_short(p)}: the path is too long; choose a shorter one")
    return p


def _probe(p: Path, flag: str) -> None:
    """``p`` (an existing folder, or one to create) can be written in: a folder made and removed there."""
    full = Path(os.path.abspath(p))
    where = next(a for a in (full, *full.parents) if os.path.lexists(a))  # the nearest that exists
    if not where.is_dir():
        raise InputError(f"{flag} {p}: {where} is a file, so nothing can be made inside it; choose another {flag}")
    os.rmdir(tempfile.mkdtemp(prefix=_owner(_PROBE_PREFIX), dir=where))


def _short(p: Path) -> str:
    s = str(p)
    return s if len(s) <= 80 else s[:40] + "..." + s[-20:]


@contextlib.contextmanager
def staged_folder(target: PathLike, *, owns: Iterable[str] = SET_NAMES, inputs: Iterable[PathLike] = (),
                  cancel: Optional[CancelToken] = None, flag: str = "output folder") -> Iterator[Path]:
    """A folder to write an output set in, swapped in for ``target`` as one unit.

    Write the files into the yielded folder; when the block ends without an
    exception (and ``cancel`` is not set) the target's other files are linked
    in and the folder replaces ``target`` atomically. On any exception,
    cancellation included, ``target`` is left as it was. Either way nothing
    of the staging folder remains. Inside another ``staged_folder`` of the
    same target (a report written with the results) it yields that folder:
    one unit.

    Parameters
    ----------
    target : path
        The output folder (checked by :func:`check_output_dir`).
    owns : names
        Files of ``target`` this set replaces: those not written again are
        removed (stale outputs); every other file is carried over.
    inputs : paths
        Files that must never be replaced or removed (the inputs).
    cancel : CancelToken, optional
        Checked before the swap: a cancelled write changes nothing.
    flag : str
        How messages name the folder.

    Raises
    ------
    InputError
        The folder is unusable, it would replace an input, or writing fails.
    """
    t = Path(target)
    if t.exists() and t.resolve() in _ACTIVE:
        yield t.resolve()
        return
    check_output_dir(t, flag)
    real = t.resolve() if t.is_dir() else Path(os.path.abspath(t))
    owned = set(owns)
    for i in inputs:
        ip = Path(i)
        if os.fspath(i) and ip.exists() and ip.resolve().parent == real and ip.name in owned:
            raise InputError(f"refusing to overwrite the input file {ip}: choose another output folder")
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(real.parent)
        stage = Path(tempfile.mkdtemp(prefix=_owner(STAGE_PREFIX), dir=real.parent))
    except OSError as exc:
        raise InputError(f"{flag} {t}: cannot write there ({exc.strerror or exc}); choose a folder you can "
                         "write to") from None
    _ACTIVE.add(stage)
    try:
        yield stage
        check(cancel)
        try:
            mode = (real.stat().st_mode & 0o7777) if real.is_dir() else 0o777 & ~_umask()
            if real.is_dir():
                _carry(real, stage, owned)
            os.chmod(stage, mode)
            _fsync_dir(stage)
            check(cancel)
            _swap(stage, real)
            _fsync_dir(real.parent)
        except OSError as exc:
            raise InputError(f"{flag} {t}: the outputs could not be put in place ({exc.strerror or exc}); "
                             "any previous outputs there are unchanged") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # the unfinished set, or the old one after the swap
        _ACTIVE.discard(stage)


def _carry(real: Path, stage: Path, owned: set[str]) -> None:
    """Hard-link the target's files this set does not own into the staging folder."""
    for e in os.scandir(real):
        name = e.name
        if name in owned or _old_temp(name) or (stage / name).exists():
            continue
        if e.is_dir(follow_symlinks=False):
            raise InputError(f"{real} now holds a folder ({name}): the outputs replace their folder as a whole; "
                             "give a new folder")
        try:
            os.link(e.path, stage / name, follow_symlinks=False)
        except OSError:  # no hard links on this file system: a copy
            shutil.copy2(e.path, stage / name, follow_symlinks=False)


def _old_temp(name: str) -> bool:
    """A temporary file an older version's per-file atomic write left (``.result.json.x1y2.tmp``)."""
    return name.startswith(".") and name.endswith(".tmp") and any(name.startswith(f".{n}.") for n in SET_NAMES)


def _swap(stage: Path, real: Path) -> None:
    """Put ``stage`` in place of ``real`` atomically; ``stage`` then holds the old content (if any)."""
    if not os.path.lexists(real):
        os.rename(stage, real)
        return
    if _exchange(stage, real):
        return
    # No RENAME_EXCHANGE (another OS or file system): two renames, the old set parked beside until the second.
    old = Path(tempfile.mkdtemp(prefix=_owner(STAGE_PREFIX), dir=real.parent))
    os.rmdir(old)
    os.rename(real, old)
    os.rename(stage, real)
    os.rename(old, stage)


def _exchange(a: Path, b: Path) -> bool:
    """Exchange two folders atomically (Linux ``renameat2``); False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _owner(prefix: str) -> str:
    """``prefix`` + this host and process: who may remove the folder if it is left behind."""
    host = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
    return f"{prefix}{host}-{os.getpid()}-"


def _remove_stale(parent: Path) -> None:
    """Remove the staging and probe folders in ``parent`` left by processes of this host that are gone
    (a batch on several hosts may share the folder: only this host's are judged)."""
    mine = _owner("").split("-")[0]
    try:
        entries = [e for e in os.scandir(parent) if e.name.startswith((STAGE_PREFIX, _PROBE_PREFIX))]
    except OSError:
        return
    for e in entries:
        fields = e.name.split("-")  # ".bofr", "stage", host, pid, random
        if len(fields) < 5 or fields[2] != mine or not fields[3].isdigit():
            continue
        pid = int(fields[3])
        if pid != os.getpid() and not _alive(pid):
            shutil.rmtree(e.path, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return True


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    from .files import _umask as umask

    return umask()
