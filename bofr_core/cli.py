"""Command line
============

``bofr register``  one rigid pre-alignment and one nonrigid CPD run.
``bofr inspect``   the full inspection: search, selection, defects, outputs.
``bofr demo``      ``bofr inspect`` on the bundled demo case.
``bofr synth``     write a virtual case study with known defects.
``bofr batch``     inspect many scans of one part on Dask: summary.csv and a trend report.

Exit codes: 0 ok; 2 a user's mistake (a bad file, flag, zone file or output
folder: one line on stderr naming it); 1 another failure ("internal error ...
please report it" only for a bug); 3 ``bofr batch`` finished but one or more
parts could not be inspected (every other part, summary.csv and the trend
report are complete; a part out of tolerance is a result: exit 0); 130
stopped by SIGINT (Ctrl-C), 143 by SIGTERM (one line; nothing half-done is
written: :mod:`bofr_core.cli_signals`).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Sequence, TextIO

from . import __version__
from .errors import BofrError, Cancelled, InputError
from .progress import CancelToken, Progress, check

if TYPE_CHECKING:
    from .pipeline import Inspection, InspectionSettings

EXIT_OK, EXIT_FAILURE, EXIT_INPUT, EXIT_CANCELLED = 0, 1, 2, 130  # 143 for SIGTERM
EXIT_NOT_INSPECTED = 3  # bofr batch: some parts could not be inspected (the others are complete)


class ProgressPrinter:
    """Progress lines on stderr: rewritten in place on a terminal, one line per
    event (throttled) otherwise."""

    def __init__(self, stream: TextIO = sys.stderr, quiet: bool = False, min_interval: float = 0.5,
                 cancel: Optional[CancelToken] = None) -> None:
        self.stream = stream
        self.quiet = quiet
        self.cancel = cancel  # once set, every progress event stops the computation (raises Cancelled)
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.min_interval = min_interval
        self.width = 0

    def __call__(self, ev: Progress) -> None:
        check(self.cancel)
        if self.quiet:
            return
        now = time.perf_counter()
        final = ev.total is not None and ev.done >= ev.total
        if ev.stage == "cpd" and not final and now - self.last < self.min_interval:
            return
        self.last = now
        elapsed = now - self.t0
        line = f"[{elapsed:6.1f} s] {ev.stage}: {ev.message}"
        if ev.stage == "search" and ev.total:
            frac = ev.done / ev.total
            eta = elapsed / frac - elapsed if frac > 0 else float("nan")
            line = f"[{elapsed:6.1f} s] evaluation {int(ev.done)} of {int(ev.total)}  {ev.message}  ETA {eta:5.0f} s"
        if self.tty:
            pad = max(0, self.width - len(line))
            self.stream.write("\r" + line + " " * pad)
            self.width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty and not self.quiet and self.width:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------- register
def cmd_register(args: argparse.Namespace) -> int:
    from .align import AlignmentResult, align_rigid
    from .registration.cpd import nonrigid_cpd
    from .criteria import evaluate
    from .files import atomic_write_text, to_json
    from .io import write_mesh
    from .pipeline import in_millimetres, load_mesh
    from .proximity import SurfaceQuery
    from .schema import REGISTER, check_values
    from .staging import check_output_file
    from .units import check_units

    check_values(REGISTER, vars(args))
    out = check_output_file(args.output)
    if out.suffix.lower() not in (".ply", ".stl"):
        raise InputError(f"-o {out}: the registered scan is written as .ply or .stl")
    if args.json is not None:
        check_output_file(args.json, "--json")
    cancel = getattr(args, "cancel", None)
    pr = ProgressPrinter(quiet=args.quiet, cancel=cancel)
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    _refuse_overwrite(out, args.cad, args.scan)
    if args.json:
        _refuse_overwrite(Path(args.json), args.cad, args.scan)
    cad, cad_info = in_millimetres(*load_mesh(args.cad), args.cad_units, "--cad-units")
    scan, scan_info = in_millimetres(*load_mesh(args.scan), args.scan_units, "--scan-units")
    check_units(cad, scan, cad_info.name, scan_info.name)
    t_read = time.perf_counter() - t0
    cad_query = SurfaceQuery(cad)
    t0 = time.perf_counter()
    al = (AlignmentResult.identity() if args.no_align
          else align_rigid(scan, cad, cad_query=cad_query, progress=pr, cancel=cancel))
    aligned = al.apply(scan.vertices)
    t_align = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = nonrigid_cpd(aligned, cad.vertices, lam=args.lam, beta=args.beta, w=args.w, max_iter=args.max_iter,
                       tol=args.tol, progress=pr, cancel=cancel)
    t_cpd = time.perf_counter() - t0
    t0 = time.perf_counter()
    rest = scan.copy(vertices=aligned)
    crit = evaluate(rest, res.vertices, cad, noise=args.noise, cad_query=cad_query)
    t_crit = time.perf_counter() - t0
    pr.done()
    check(cancel)
    out.parent.mkdir(parents=True, exist_ok=True)
    registered = scan.copy(vertices=res.vertices)
    write_mesh(out, registered, point_data={"distance": crit.reg_to_cad, "strain": crit.vertex_strain},
               comment=f"BOFR Inspect {__version__} nonrigid CPD lam={args.lam} beta={args.beta} w={args.w}")
    doc = {
        "format": "bofr-register-result", "version": __version__, "units": "mm",
        "inputs": {"cad": cad_info.__dict__, "scan": scan_info.__dict__},
        "settings": {"lam": args.lam, "beta": args.beta, "w": args.w, "max_iter": args.max_iter, "tol": args.tol,
                     "align": not args.no_align, "noise": args.noise, "cad_units": args.cad_units,
                     "scan_units": args.scan_units},
        "alignment": al.to_dict(),
        "iterations": res.iterations, "converged": res.converged,
        "kernel_rank": res.kernel_rank, "kernel_rel_error": res.kernel_rel_error,
        **crit.scalars(),
        "output": str(out),
        "timing": {"read_s": t_read, "align_s": t_align, "cpd_s": t_cpd, "criteria_s": t_crit,
                   "total_s": time.perf_counter() - t_all},
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.json), to_json(doc))
    if not args.quiet:
        print(f"registered {scan.n_vertices} vertices in {res.iterations} iterations "
              f"({'converged' if res.converged else 'max iterations'}), {t_cpd:.2f} s")
        print(f"Hausdorff {crit.hausdorff:.4f} mm  strain {crit.strain:.5f}  stretch {crit.stretch:.5f} mm  "
              f"QoS {crit.qos:.1f} %")
        print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return EXIT_OK


def _refuse_overwrite(out: Path, *inputs: str) -> None:
    for i in inputs:
        if Path(i).exists() and _same_file(out, Path(i)):
            raise InputError(f"refusing to overwrite the input file {i}: choose another output path")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and a.resolve() == b.resolve()
    except OSError:  # a name too long ... is not an input
        return False


# ---------------------------------------------------------------------- inspect
def _settings_from(args: argparse.Namespace) -> InspectionSettings:
    from .measure.annotations import cli_requests
    from .pipeline import InspectionSettings

    bounds = {}
    for spec in args.bounds or []:
        try:
            name, rng = spec.split("=", 1)
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise InputError(f"--bounds {spec!r}: write NAME=LOW:HIGH, e.g. lam=0.1:100") from None
        bounds[name.strip()] = (lo, hi)
    zones = _read_zones(Path(args.zones)) if getattr(args, "zones", None) else []
    return InspectionSettings(
        zones=zones, method=args.method, evals=args.evals, tolerance=args.tolerance, noise=args.noise, w=args.w,
        seed=args.seed, align=not args.no_align, select=args.select, max_scan_triangles=args.max_scan_triangles,
        workers=args.workers, elastic_limit=args.elastic_limit, bounds=bounds, alignment=args.align,
        time_limit=args.time_limit, cad_chord_tol=args.cad_chord_tol, cad_side=args.cad_side,
        cad_units=args.cad_units, scan_units=args.scan_units,
        **cli_requests(args.scale, args.scale_range, args.scale_step, args.probe, args.section),
    )


def _read_zones(path: Path) -> list[dict]:
    """User contour zones from a JSON file (:func:`bofr_core.schema.read_zones`: a list of
    ``{"name", "polyline" | "arc_interval" | "vertex_ids"}``, or ``{"zones": [...]}``)."""
    from .schema import read_zones

    return read_zones(path)


def cmd_inspect(args: argparse.Namespace, cad: Optional[Path] = None, scan: Optional[Path] = None) -> int:
    from .pipeline import run_inspection
    from .session import write_outputs
    from .staging import check_output_dir

    cad = Path(cad or args.cad)
    scan = Path(scan or args.scan)
    for p in (cad, scan):
        if p.exists() and _same_file(Path(args.output), p):
            raise InputError(f"-o {args.output} is an input file: give a folder for the outputs")
    outdir = check_output_dir(args.output)  # before any work: empty, a file, not writable ...
    settings = _settings_from(args)
    settings.validate()
    report = _report_module() if getattr(args, "report", False) else None  # a missing extra fails now too
    cancel = getattr(args, "cancel", None)
    pr = ProgressPrinter(quiet=args.quiet, cancel=cancel)
    insp = run_inspection(cad, scan, settings, progress=pr, cancel=cancel)
    pr.done()
    check(cancel)  # stopped: nothing is written
    extra = None if report is None else (lambda d: report.write_report(insp, d))  # in the same unit
    paths = write_outputs(insp, outdir, inputs=(cad, scan), extra=extra, cancel=cancel)
    args.written = outdir
    if not args.quiet:
        print(summary(insp))
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return EXIT_OK


def _report_module() -> Any:
    """``bofr_report``: the renderer lives outside the core (it needs matplotlib,
    reportlab and pyvista's plotting, which the core must never import), loaded by name."""
    import importlib

    try:
        return importlib.import_module("bofr_report")
    except ImportError as exc:
        raise InputError(f"--report cannot run ({exc}): install the report extra: pip install -e '.[report]'") \
            from None


def summary(insp: Inspection) -> str:
    """Readable summary of an inspection for stdout."""
    s = insp.search
    ev = s.evaluations[insp.selected]
    params = ", ".join(f"{k} = {v:.4g}" for k, v in ev.params.items())
    lines = [
        f"BOFR Inspect {__version__}: {insp.scan_info.name} against {insp.cad_info.name} "
        f"(method {insp.settings.method}, {len(s.evaluations)} evaluations, {len(s.pareto)} on the Pareto front"
        + (", CANCELLED" if s.cancelled else "") + ")",
        f"selected evaluation {insp.selected}: {params}",
        f"  {s.selection_reason}",
        f"  Hausdorff {insp.criteria.hausdorff:.4f} mm, strain {insp.criteria.strain:.2e}, "
        f"QoS {insp.criteria.qos:.1f} % of vertices beyond {insp.settings.noise * 1000:.0f} um",
    ]
    for w in insp.warnings:
        lines.append(f"warning: {w}")
    lines.append(insp.defects.summary())
    lines.append(f"total {insp.timing['total_s']:.1f} s")
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    from .data import demo_case

    demo = demo_case()  # an InputError naming what is missing if the install is broken
    if args.zones is None:
        args.zones = str(demo / "zones.json")  # the demo part's named contour zones A-D
    return cmd_inspect(args, demo / "cad.ply", demo / "scan.ply")


def cmd_synth(args: argparse.Namespace) -> int:
    from .synthetic import ALL_CASES, conditions_from_options, make_case, write_case
    from .schema import SEED, Spec, check_value
    from .staging import check_output_dir
    from .synthetic.conditions import resolve_case

    if args.case not in ALL_CASES:
        raise InputError(f"unknown case {args.case!r}: choose one of {', '.join(ALL_CASES)}")
    check_value(SEED, args.seed, "--seed")
    if args.occlusions is not None:
        check_value(Spec("int", 0, 1000), args.occlusions, "--occlusions")
    out = check_output_dir(args.output, whole=False)
    cond = conditions_from_options(resolve_case(args.case)[1], args.clutter, args.occlusions,
                                   True if args.uneven else None, args.points)
    case = make_case(args.case, seed=args.seed, pose=args.pose, conditions=cond)
    check(getattr(args, "cancel", None))  # stopped: nothing is written
    paths = write_case(case, out)
    if not args.quiet:
        print(f"case {case.name}: CAD {case.cad.n_vertices} vertices, SCAN {case.scan.n_vertices} vertices, "
              f"{len(case.defects)} known defects")
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return EXIT_OK


# ----------------------------------------------------------------------- parser
def _add_inspect_options(p: argparse.ArgumentParser) -> None:
    from .brep import SIDES
    from .registration.methods import DEFAULT_METHOD, METHODS

    p.add_argument("-o", "--output", required=True, help="output directory (created)")
    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"registrar and objectives (default {DEFAULT_METHOD})")
    p.add_argument("--evals", type=int, default=None,
                   help="black-box evaluation budget (default: " + ", ".join(
                       f"{m.default_evals} for {m.name}" for m in METHODS.values()) + ")")
    p.add_argument("--tolerance", type=float, default=1.0, help="profile tolerance, mm (default 1.0)")
    p.add_argument("--noise", type=float, default=0.025, help="scanner noise / QoS threshold, mm (default 0.025)")
    p.add_argument("--w", type=float, default=0.1, help="CPD outlier weight in [0, 1) (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    p.add_argument("--no-align", action="store_true", help="skip the rigid pre-alignment")
    p.add_argument("--align", default="best-fit", metavar="best-fit|holes:H1,H2|rps:FILE.json",
                   help="rigid pre-alignment: best fit (default), two datum holes (named as in the report; "
                        "the first fixes the position, the second the rotation) or 3-2-1/RPS datums from a "
                        "JSON file (docs/align.md)")
    p.add_argument("--select", type=int, default=None, metavar="INDEX",
                   help="show this evaluation instead of the recommended member")
    p.add_argument("--max-scan-triangles", type=int, default=20_000,
                   help="simplify scans with more triangles before the search (default 20000)")
    p.add_argument("--workers", type=int, default=2, help="parallel evaluation processes (default 2)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop the search after this long (evaluations still running are stopped and recorded as "
                        "failed); each evaluation is also limited to 10x the first one's time, at least 10 s")
    p.add_argument("--elastic-limit", action="store_true",
                   help="members needing strain beyond yield/E (Al 7050) are infeasible")
    p.add_argument("--bounds", action="append", metavar="NAME=LOW:HIGH",
                   help="search bounds of one parameter, e.g. lam=0.1:100 (repeatable)")
    p.add_argument("--zones", metavar="FILE.json",
                   help="named contour zones to measure (JSON list of {name, polyline | arc_interval | vertex_ids})")
    p.add_argument("--scale", choices=["tolerance", "surface"], default=None,
                   help="deviation colour scale: bands at the tolerance (default) or the surface's measured range")
    p.add_argument("--scale-range", nargs=2, type=float, metavar=("LOW", "HIGH"), help="colour scale range, mm")
    p.add_argument("--scale-step", type=float, metavar="STEP", help="colour band width, mm (0: continuous)")
    p.add_argument("--probe", action="append", metavar="[NAME=]X,Y,Z",
                   help="probe a point (CAD frame, mm; --probe=-5,0,0 for a negative X): result.json probes and a "
                        "report callout (repeatable)")
    p.add_argument("--section", action="append", metavar="x=240|X1,Y1,Z1:X2,Y2,Z2",
                   help="cross-section: an axis plane, or the plane through two points and the CAD normal (repeatable)")
    p.add_argument("--cad-chord-tol", type=float, default=0.005, metavar="MM",
                   help="STEP/IGES CAD: largest facet distance from the B-rep surface, mm (default 0.005)")
    p.add_argument("--cad-side", choices=list(SIDES), default=None,
                   help="STEP/IGES thin solid: the skin to inspect (default: the convex one, or +z when flat)")
    _add_units_options(p)
    p.add_argument("--report", action="store_true", help="also write report.pdf, report.html and deviations.csv")
    p.add_argument("--quiet", action="store_true", help="no progress and no summary")


def _add_units_options(p: argparse.ArgumentParser) -> None:
    from .schema import UNITS

    for who in ("cad", "scan"):
        p.add_argument(f"--{who}-units", choices=list(UNITS), default="mm",
                       help=f"the unit the {who.upper()} file is in, converted to mm when read (default mm)")


def cmd_batch(args: argparse.Namespace) -> int:
    import importlib

    from .batch import run_batch
    from .staging import check_output_dir

    check_output_dir(args.output, whole=False)  # before any work
    dask_workers, args.workers = args.workers, 1  # each inspection searches in one process, in its Dask task
    pr = ProgressPrinter(quiet=args.quiet)
    batch = run_batch(args.cad, args.scans, args.output, _settings_from(args), scheduler=args.scheduler,
                      workers=dask_workers, progress=pr, report=args.report)
    pr.done()
    paths = dict(batch.files)
    try:  # the trend report needs the renderer, which the core never imports: by name
        paths.update(importlib.import_module("bofr_report.trend").write_trend(batch))
    except ImportError as exc:
        print(f"bofr: no trend report ({exc}): install the report extra: pip install -e '.[report]'", file=sys.stderr)
    if not args.quiet:
        for p in batch.failed:
            print(f"  {p.serial}: {p.verdict}: {'; '.join(p.failures) or p.error}")
        print("wrote " + ", ".join(str(p) for p in paths.values()))
        print(f"{batch.tally()} ({batch.counts()['skipped']} already complete); {batch.seconds:.1f} s on "
              f"{batch.scheduler}")  # the last line: what a script reads, with the exit code
    return EXIT_NOT_INSPECTED if batch.not_inspected else EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bofr", description="BOFR Inspect: fixtureless inspection of compliant "
                                     "parts by bi-objective flexible registration. Units are millimetres.")
    parser.add_argument("--version", action="version", version=f"bofr {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    r = sub.add_parser("register", help="pre-align and run one nonrigid CPD registration")
    r.add_argument("cad", help="nominal CAD mesh (STL, OFF, PLY, OBJ, VTK, VTP)")
    r.add_argument("scan", help="free-state scan mesh")
    r.add_argument("-o", "--output", required=True, help="registered scan (.ply or .stl)")
    r.add_argument("--lam", type=float, default=2.0, help="CPD smoothness strength lambda (default 2)")
    r.add_argument("--beta", type=float, default=2.0, help="CPD kernel width beta, normalised units (default 2)")
    r.add_argument("--w", type=float, default=0.1, help="outlier weight in [0, 1) (default 0.1)")
    r.add_argument("--max-iter", type=int, default=150, help="maximum CPD iterations (default 150)")
    r.add_argument("--tol", type=float, default=1e-5,
                   help="relative objective change to stop at (default 1e-5; 0 runs exactly --max-iter)")
    r.add_argument("--noise", type=float, default=0.025, help="QoS threshold, mm (default 0.025)")
    r.add_argument("--no-align", action="store_true", help="skip the rigid pre-alignment")
    r.add_argument("--json", help="also write a JSON with transform, iterations, criteria and timings")
    _add_units_options(r)
    r.add_argument("--quiet", action="store_true", help="no progress and no summary")
    r.set_defaults(func=cmd_register)

    i = sub.add_parser("inspect", help="full inspection: search, selection, defects")
    i.add_argument("cad", help="nominal CAD mesh")
    i.add_argument("scan", help="free-state scan: a mesh, or a point cloud (PLY without faces, .xyz .asc .pts .txt)")
    _add_inspect_options(i)
    i.set_defaults(func=cmd_inspect)

    d = sub.add_parser("demo", help="bofr inspect on the bundled demo case")
    _add_inspect_options(d)
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("synth", help="write a virtual case study with known defects")
    s.add_argument("case", help="A1, A2, A3, B, C or D (the paper's), R1-R5, S1, S2 (scanned as real parts are: "
                                "docs/synthetic.md)")
    s.add_argument("-o", "--output", required=True, help="output directory")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--pose", action="store_true", help="apply a random rigid scanner pose")
    s.add_argument("--clutter", metavar="bars,table,touching|none",
                   help="pieces that are not the part: support bars 10 mm below it, the table around it, a tab "
                        "touching its edge (default: the case's own)")
    s.add_argument("--occlusions", type=int, metavar="N", help="N patches missing, half of them cutting the outer edge")
    s.add_argument("--uneven", action="store_true", help="half of the part at twice the density")
    s.add_argument("--points", choices=["ply", "xyz", "none"],
                   help="write the scan as a point cloud: PLY without faces, or x y z text")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_synth)

    b = sub.add_parser("batch", help="inspect many scans of one part on Dask: summary.csv and a trend report",
                       conflict_handler="resolve")  # its --workers are Dask workers, not evaluation processes
    b.add_argument("cad", help="nominal CAD: a mesh, or STEP/IGES")
    b.add_argument("scans", nargs="+", help="scans: files, folders of scans, or a CSV with the columns serial,scan")
    _add_inspect_options(b)
    b.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler, tcp://host:port (default: a LocalCluster on this machine)")
    b.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes, one thread each (default: the cores, at most one per part)")
    b.set_defaults(func=cmd_batch)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``bofr`` console script (exit codes: the module docstring)."""
    from .cli_signals import SignalGuard

    # SIGINT/SIGTERM become a cancellation (bofr_core.cli_signals), blocked first of all: before an
    # import starts a thread (NumPy's BLAS pool), which would inherit an unblocked mask.
    with SignalGuard() as guard:
        args = build_parser().parse_args(argv)
        args.cancel, args.written = guard.token, None
        if args.func is cmd_batch:  # its Dask processes are spawned, and would inherit the blocked signals
            guard.release()
            args.cancel = None
        code, message = _run(args)
    if guard.signum is not None:
        done = f"; the outputs in {args.written} are complete" if args.written else ": nothing was written"
        print(f"bofr: stopped by {guard.describe()}{done}", file=sys.stderr)
        return guard.exit_code
    if message:
        print(message, file=sys.stderr)
    return code


def _run(args: argparse.Namespace) -> tuple[int, str]:
    """Run the command: its exit code and the one line to print on stderr (or "")."""
    try:
        return int(args.func(args)), ""
    except InputError as exc:
        return EXIT_INPUT, f"bofr: error: {_one_line(exc)}"
    except (Cancelled, KeyboardInterrupt):
        return EXIT_CANCELLED, "bofr: cancelled"
    except BofrError as exc:
        return EXIT_FAILURE, f"bofr: failed: {_one_line(exc)}"
    except MemoryError:
        return EXIT_FAILURE, "bofr: failed: out of memory; try a smaller --max-scan-triangles"
    except OSError as exc:
        return EXIT_FAILURE, f"bofr: failed: {exc.strerror or exc} ({exc.filename or ''})"
    except Exception as exc:  # a bug: say so in one line, keep the details for a report
        import traceback

        log = Path.home() / ".bofr-crash.log"
        try:
            log.write_text(traceback.format_exc())
            where = f"; details in {log}"
        except OSError:
            where = ""
        return EXIT_FAILURE, f"bofr: internal error ({type(exc).__name__}: {_one_line(exc)}){where}. Please report it."


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).splitlines())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
