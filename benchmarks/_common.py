"""Shared benchmark helpers
=========================

What several benchmarks do the same way: write a virtual case's files
(:func:`case_files`), print one line of its scores (:func:`score_line`),
tabulate its defects (:func:`defect_lines`), run one measurement in a
fresh child process of the benchmark itself (:func:`child_or_args`) and
byte-compile a tree before its fresh processes are timed (:func:`byte_compile`).
Imported as ``_common`` (the benchmarks folder is on ``sys.path`` when a
benchmark runs as ``python benchmarks/NAME.py``); it changes no ``sys.path``
(a child may import ``bofr_core`` from another tree).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, Optional


def case_files(name: str, directory: Path) -> tuple[Any, dict[str, Path], list[dict]]:
    """Virtual case ``name`` (seed 0) written as ``bofr synth`` writes it into ``directory / name``.

    Returns
    -------
    case : bofr_core.synthetic.Case
    paths : dict
        ``"cad"``, ``"scan"``, ``"zones"``, ... -> file.
    zones : list of dict
        The case's named contour zones (what ``--zones`` reads).
    """
    from bofr_core.synthetic import make_case, write_case

    case = make_case(name, seed=0)
    paths = write_case(case, Path(directory) / name)
    return case, paths, json.loads(paths["zones"].read_text())["zones"]


def score_line(s: dict) -> str:
    """The scores of :func:`accuracy.score` on one line, um."""
    return (f"holes/contours worst {s['worst_hole_contour_um']:7.1f} um  zero {s['worst_zero_um']:6.1f}  "
            f"dent {s['worst_dent_um']:6.1f}  SAE {s['sae_um']:6.1f}  fit p95 {s['fit_p95_um']:6.1f} um")


def defect_lines(rows: list[dict], column: str, heading: Callable[[str], str] = str) -> list[str]:
    """Markdown lines of a per-defect table: per case and defect, its known amplitude and, per value
    of ``rows[i][column]`` (a method, an alignment), the estimated amplitude (error), um.

    ``rows`` are :func:`accuracy.score` rows (``case``, ``defects``, ``column``); ``heading`` names
    a column's value in the header; a defect a row did not score reads ``-``.
    """
    cols = list(dict.fromkeys(r[column] for r in rows))
    lines = ["| case | defect | KDA | " + " | ".join(heading(c) for c in cols) + " |",
             "|---|---|---|" + "---|" * len(cols)]
    for case in dict.fromkeys(r["case"] for r in rows):
        per = {r[column]: {d["id"]: d for d in r["defects"]} for r in rows if r["case"] == case}
        for i, d0 in next(iter(per.values())).items():
            found = [per.get(c, {}).get(i) for c in cols]
            cells = ["-" if d is None else "NOT MEASURED" if d["error_um"] != d["error_um"]  # NaN: no estimate
                     else f"{1000 * d['eda_mm']:.0f} ({d['error_um']:.0f})" for d in found]
            lines.append(f"| {case} | {i} | {1000 * d0['kda_mm']:.0f} | " + " | ".join(cells) + " |")
    return lines


def child_or_args(ap: argparse.ArgumentParser, child: Callable[[argparse.Namespace], None],
                  *hidden: str) -> Optional[argparse.Namespace]:
    """The benchmark's arguments, or None after running ``child(args)`` in a child process.

    The benchmark starts its children as ``python NAME.py --child-out FILE`` with the ``hidden``
    flags (not shown by ``--help``); the child writes its measurement to FILE.
    """
    for flag in ("--child-out", *hidden):
        ap.add_argument(flag, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child_out:
        child(a)
        return None
    return a


def byte_compile(root: Path) -> None:
    """Byte-compile the ``bofr_core`` package in ``root``, as installing it does.

    With PYTHONDONTWRITEBYTECODE set (as on the development VM) every fresh
    process would otherwise compile bofr_core from source, about 0.3 s that an
    installed copy (pip compiles at install; an editable one on first import)
    never pays. compileall writes the cache whatever that variable says.
    """
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(Path(root) / "bofr_core")], check=True,
                   stdout=subprocess.DEVNULL)
