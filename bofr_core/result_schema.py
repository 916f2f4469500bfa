"""The schema of a session's result.json
======================================

What :func:`bofr_core.session.load_inspection` uses of a ``result.json``,
checked before anything is built from it (:func:`check_result`): the inputs,
the settings (by the settings schema, :func:`bofr_core.schema.check_settings`),
the evaluations, the front, the selected member, the alignment. A file that
is not an object, of another format or unit, or with an entry of the wrong
type, out of range or inconsistent is refused with one line naming the file
and the key.
"""
from __future__ import annotations

from typing import Any, Optional

from .errors import InputError
from .schema import Spec, _list, _object, _show, check_settings, check_value, is_int, is_real

_LONG_TEXT = Spec("str", hi=1 << 20, none=True)


def _int(v: Any, label: str, lo: int = 0, hi: int = 2**62, none: bool = False) -> Optional[int]:
    return check_value(Spec("int", lo, hi, none=none), v, label)


def _opt_real(v: Any, label: str) -> Optional[float]:
    return check_value(Spec("real", none=True), v, label)


def _matrix4(v: Any, label: str) -> None:
    if not (isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) and len(r) == 4 for r in v)
            and all(is_real(x) for r in v for x in r)):
        raise InputError(f"{label} must be a 4 x 4 matrix of finite numbers")


def check_result(d: Any, where: str, fmt: str) -> None:
    """Check what :func:`bofr_core.session.load_inspection` uses of a ``result.json``.

    Parameters
    ----------
    d : any
        The parsed document.
    where : str
        The file, for the messages.
    fmt : str
        The ``format`` it must declare.

    Raises
    ------
    InputError
        Not an object, another format or unit, or an entry of the wrong type,
        out of range or inconsistent (``selected`` not a successful evaluation ...).
    """
    d = _object(d, where, " as BOFR Inspect writes it")
    if d.get("format") != fmt:
        raise InputError(f"{where}: not a BOFR Inspect result (format {_show(d.get('format'))}, expected {fmt!r})")
    if d.get("units", "mm") != "mm":
        raise InputError(f"{where}: units {_show(d.get('units'))}: only results in millimetres can be reopened")
    inputs = _object(d.get("inputs"), f"{where}: inputs")
    for role in ("cad", "scan"):
        info = _object(inputs.get(role), f"{where}: inputs.{role}")
        lab = f"{where}: inputs.{role}"
        for k in ("path", "name", "sha256"):
            check_value(Spec("str"), info.get(k), f"{lab}.{k}")
        for k in ("n_vertices", "n_faces"):
            _int(info.get(k), f"{lab}.{k}")
        _object(info.get("validation"), f"{lab}.validation")
        if info.get("features") is not None:
            _object(info["features"], f"{lab}.features")
        unknown = set(info) - {"path", "name", "sha256", "n_vertices", "n_faces", "validation", "features"}
        if unknown:
            raise InputError(f"{lab}: unknown keys {sorted(unknown)}: the result is from another version")
    check_settings(d.get("settings"), where=f"{where}: settings")
    _check_search(d, where)
    al = _object(d.get("alignment"), f"{where}: alignment")
    _matrix4(al.get("transform"), f"{where}: alignment.transform")
    if al.get("best_fit_transform") is not None:
        _matrix4(al["best_fit_transform"], f"{where}: alignment.best_fit_transform")
    for k in ("score", "rms_mm", "median_mm", "runner_up_score", "runner_up_angle_deg"):
        _opt_real(al.get(k), f"{where}: alignment.{k}")
    for k, kind in (("hypotheses", list), ("datums", list), ("residuals", dict)):
        if al.get(k) is not None and not isinstance(al[k], kind):
            raise InputError(f"{where}: alignment.{k} must be a {'list' if kind is list else 'JSON object'}")
    rm = _object(d.get("registration_mesh", {}), f"{where}: registration_mesh")
    check_value(Spec("bool"), rm.get("simplified", False), f"{where}: registration_mesh.simplified")
    for k in ("n_vertices", "n_faces"):
        _int(rm.get(k), f"{where}: registration_mesh.{k}", none=True)
    timing = _object(d.get("timing", {}), f"{where}: timing")
    for k, v in timing.items():
        check_value(Spec("real"), v, f"{where}: timing.{k}")
    if d.get("excluded") is not None:
        ex = _object(d["excluded"], f"{where}: excluded")
        if ex.get("pieces") is not None and not isinstance(ex["pieces"], list):
            raise InputError(f"{where}: excluded.pieces must be a list")
        if ex.get("thresholds_mm") is not None:
            _object(ex["thresholds_mm"], f"{where}: excluded.thresholds_mm")


def _check_search(d: dict, where: str) -> None:
    params = _list(d.get("parameters", []), f"{where}: parameters", "parameters", 50)
    names = []
    for i, p in enumerate(params):
        p = _object(p, f"{where}: parameters[{i}]")
        names.append(check_value(Spec("str"), p.get("name"), f"{where}: parameters[{i}].name"))
    evs = _list(d.get("evaluations"), f"{where}: evaluations", "evaluations")
    n = len(evs)
    for i, e in enumerate(evs):
        lab = f"{where}: evaluations[{i}]"
        e = _object(e, lab)
        if _int(e.get("index"), f"{lab}.index") != i:
            raise InputError(f"{lab}.index must be {i} (evaluations are stored in order), got {_show(e.get('index'))}")
        check_value(Spec("bool"), e.get("ok"), f"{lab}.ok")
        for k in names:
            check_value(Spec("real"), e.get(k), f"{lab}.{k}")
        for k in ("hausdorff", "strain", "stretch", "qos", "fit", "max_vertex_strain", "seconds",
                  "register_seconds", "criteria_seconds"):
            _opt_real(e.get(k), f"{lab}.{k}")
        _int(e.get("iterations", 0), f"{lab}.iterations")
        _int(e.get("warm_start_from"), f"{lab}.warm_start_from", hi=max(n - 1, 0), none=True)
        for k in ("feasible", "converged"):
            check_value(Spec("bool", none=True), e.get(k), f"{lab}.{k}")
        check_value(_LONG_TEXT, e.get("error"), f"{lab}.error")
    search = _object(d.get("search") or {}, f"{where}: search")
    for k, src in (("pareto", d), ("nomad_pareto", search)):
        for j, x in enumerate(_list(src.get(k, []), f"{where}: {k}", "evaluation numbers")):
            _int(x, f"{where}: {k}[{j}]", hi=max(n - 1, 0))
    sel = d.get("selected")
    if sel is None:
        raise InputError(f"{where}: the saved inspection shows no member (\"selected\" is null): run it again")
    if not is_int(sel) or not 0 <= sel < n:
        raise InputError(f"{where}: \"selected\" must be the number of one of the {n} evaluations "
                         f"(an integer from 0 to {n - 1}), got {_show(sel)}")
    if evs[int(sel)].get("ok") is not True:
        raise InputError(f"{where}: \"selected\" is evaluation {sel}, which did not succeed; the result is damaged")
    _int(d.get("recommended"), f"{where}: recommended", hi=max(n - 1, 0), none=True)
    obj = _list(d.get("objectives", ["hausdorff", "strain"]), f"{where}: objectives", "criteria names", 2)
    if len(obj) != 2 or not all(isinstance(x, str) for x in obj):
        raise InputError(f"{where}: objectives must be two criteria names, got {_show(obj)}")
    check_value(_LONG_TEXT, d.get("selection_reason"), f"{where}: selection_reason")
    check_value(_LONG_TEXT, search.get("stop_reason"), f"{where}: search.stop_reason")
    check_value(Spec("bool"), d.get("cancelled", False), f"{where}: cancelled")
    for k in ("settings", "time_guard"):
        if search.get(k) is not None:
            _object(search[k], f"{where}: search.{k}")
    if search.get("nomad_parameters") is not None:
        _list(search["nomad_parameters"], f"{where}: search.nomad_parameters", "lines", 1000)
    _opt_real(search.get("seconds"), f"{where}: search.seconds")
