"""The ``geoquad`` command line tool.

Sub-commands live in their own modules, each exposing ``add_parser(subparsers)`` that
registers a parser with ``set_defaults(func=...)``; this file assembles them and holds what
they share: the argparse ``type=`` validators (:func:`positive_float`, :func:`finite_float`,
:func:`positive_int`, :func:`open_unit`, ...), :func:`check_steps`, :func:`prepare_out`
and the one place (:func:`main`) that turns errors into one-line messages.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import shlex
import sys
import tempfile

__all__ = [
    "CLIError",
    "UsageExit",
    "Parser",
    "main",
    "build_parser",
    "add_common",
    "prepare_out",
    "command_line",
    "check_steps",
    "finite_float",
    "positive_float",
    "nonneg_float",
    "positive_int",
    "nonneg_int",
    "open_unit",
    "fraction",
    "float_range",
    "figure_formats",
    "add_format",
]

# (name, module): each module defines add_parser(subparsers)
SUBCOMMANDS = [
    ("maneuver", "geoquad_jax._cli_maneuver"),
    ("basin", "geoquad_jax.basin._cli"),
    ("sweep", "geoquad_jax.basin._cli_sweep"),
    ("certify", "geoquad_jax._cli_certify"),
    ("tune", "geoquad_tuning.cli"),
    ("falsify", "geoquad_jax._cli_falsify"),
]

DEBUG_ENV = "GEOQUAD_DEBUG"

EPILOG = f"""\
Errors are reported as one line 'geoquad COMMAND: error: MESSAGE' on stderr, with exit code 2
for bad arguments or input files and 1 for failures while running (I/O, an unreachable
coordinator).  Set {DEBUG_ENV}=1 to get the full Python traceback instead.  'geoquad maneuver'
also exits 1 when its run is not a valid answer (a non-finite state, or R left SO(3)), saying
so on its last line.  JSON files are strict JSON: non-finite values are null, named in the
file's 'nonfinite_values' field.
"""


class CLIError(Exception):
    """An error the CLI reports as one line (no traceback); ``code`` is the exit status
    (2: bad arguments or input, 1: a failure while running)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class UsageExit(SystemExit):
    """What :class:`Parser` raises for a bad command line: ``code`` 2 (as argparse), and
    ``str()`` the one-line message (argparse's own SystemExit only says "2")."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(code)
        self.message = message

    def __str__(self) -> str:
        return self.message


class Parser(argparse.ArgumentParser):
    """argparse.ArgumentParser whose errors print the usage and one line
    "PROG: error: MESSAGE" to stderr, then raise :class:`UsageExit` (exit code 2).
    Sub-command parsers inherit the class (``add_subparsers`` uses ``type(self)``)."""

    def error(self, message):
        self.print_usage(sys.stderr)
        line = f"{self.prog}: error: {' '.join(str(message).split())}"
        print(line, file=sys.stderr)
        raise UsageExit(line)


# --------------------------------------------------------------------------------------
# argparse type= validators: argparse reports their ArgumentTypeError as
# "geoquad SUB: error: argument --opt: MESSAGE" (exit 2, with the usage line)


def _float(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None


def _int(s) -> int:
    try:
        return int(s)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None


def finite_float(s) -> float:
    """A finite float (no nan, no inf)."""
    v = _float(s)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {s!r}")
    return v


def positive_float(s) -> float:
    """A finite float > 0."""
    v = finite_float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {s!r}")
    return v


def nonneg_float(s) -> float:
    """A finite float >= 0."""
    v = finite_float(s)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {s!r}")
    return v


def positive_int(s) -> int:
    """An integer >= 1."""
    v = _int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {s!r}")
    return v


def nonneg_int(s) -> int:
    """An integer >= 0."""
    v = _int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {s!r}")
    return v


def float_range(lo: float, hi: float, lo_open: bool = True, hi_open: bool = True):
    """A type= function accepting finite floats in the interval (lo, hi) / [lo, hi] / ..."""
    text = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"

    def check(s) -> float:
        v = finite_float(s)
        ok_lo = v > lo if lo_open else v >= lo
        ok_hi = v < hi if hi_open else v <= hi
        if not (ok_lo and ok_hi):
            raise argparse.ArgumentTypeError(f"must lie in {text}, got {s!r}")
        return v

    check.__name__ = f"float in {text}"
    return check


open_unit = float_range(0.0, 1.0)  # (0, 1): psi1, a sine tolerance
fraction = float_range(0.0, 1.0, lo_open=False)  # [0, 1): a relative spread


def figure_formats(s) -> tuple:
    """A comma-separated list of figure formats from png, pdf, svg (e.g. "png,pdf")."""
    from .plots import FIGURE_FORMATS

    fm = tuple(dict.fromkeys(t.strip().lower() for t in str(s).split(",") if t.strip()))
    bad = [f for f in fm if f not in FIGURE_FORMATS]
    if not fm or bad:
        raise argparse.ArgumentTypeError(f"expected formats from {', '.join(FIGURE_FORMATS)} (e.g. png,pdf), got {s!r}")
    return fm


def add_format(parser):
    """The figure-format option of the sub-commands that draw figures: ``--format png,pdf,svg``."""
    parser.add_argument(
        "--format",
        type=figure_formats,
        default=("png",),
        metavar="FMT[,FMT]",
        help="figure formats, any of png, pdf, svg, written side by side (default png)",
    )


def check_steps(dt: float, t_final: float, dt_opt: str = "--dt", t_opt: str = "--t-final") -> int:
    """``t_final`` must be a whole number of steps ``dt`` (both finite and > 0): the number of
    steps, or a :class:`CLIError` naming the options.  (Same tolerance as the library's
    ``validate_time``; checked here so the error comes before any computation.)"""
    if not (math.isfinite(dt) and dt > 0):
        raise CLIError(f"{dt_opt} must be finite and > 0, got {dt:g}")
    if not (math.isfinite(t_final) and t_final >= dt):
        raise CLIError(f"{t_opt} must be finite and >= {dt_opt} = {dt:g}, got {t_final:g}")
    n = int(round(t_final / dt))
    if abs(n * dt - t_final) > 1e-9 * max(1.0, t_final) + 1e-6 * dt:
        raise CLIError(
            f"{t_opt} {t_final:g} is not a whole number of steps {dt_opt} {dt:g} "
            f"({t_opt}/{dt_opt} = {t_final / dt:.6g})"
        )
    return n


def prepare_out(path: str, opt: str = "--out") -> str:
    """Make sure the output folder ``path`` exists and is writable (create it if missing);
    a :class:`CLIError` if it is a file, cannot be created or cannot be written to.  Call it
    before any computation, so that a bad ``--out`` does not cost a whole run."""
    if not path:
        raise CLIError(f"{opt} must not be empty")
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"{opt} {path!r} exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise CLIError(f"{opt} {path!r}: cannot create the folder ({err.strerror or err})") from err
    if not os.access(path, os.W_OK | os.X_OK):
        raise CLIError(f"{opt} {path!r} is not writable")
    try:  # os.access does not see read-only mounts, ACLs, quotas...: write a real file
        fd, tmp = tempfile.mkstemp(prefix=".geoquad_write_test_", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise CLIError(f"{opt} {path!r} is not writable ({err.strerror or err})") from err
    return path


def command_line(args: argparse.Namespace) -> str:
    """The ``geoquad ...`` command line that repeats a run: every option of ``args``'s
    sub-command with its value (defaults too, so a later change of a default does not change
    what it means), except ``--out`` (where the files went is not part of the run) and
    options left unset (None)."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[args.command]
    words = ["geoquad", args.command]
    for act in sub._actions:
        if isinstance(act, argparse._HelpAction) or act.dest == "out":
            continue
        v = getattr(args, act.dest, None)
        if not act.option_strings:  # positional
            words += [str(x) for x in _as_list(v)]
        elif act.nargs == 0:  # a flag
            if v:
                words.append(act.option_strings[-1])
        elif isinstance(act, argparse._AppendAction) and v is not None:  # a repeatable option: once per value
            for x in v:
                words += [act.option_strings[-1], str(x)]
        elif v is not None:
            vals = [repr(x) if isinstance(x, float) else str(x) for x in _as_list(v)]
            if act.nargs is None and isinstance(v, tuple):  # one word parsed into a tuple ("a,b,c": gains, formats)
                vals = [",".join(vals)]
            words += [act.option_strings[-1]] + vals
    return " ".join(shlex.quote(w) for w in words)  # (a value with a space, e.g. a --mark label, stays one word)


def _as_list(v) -> list:
    return list(v) if isinstance(v, (list, tuple)) else [v]


def add_common(parser: argparse.ArgumentParser, out_default: str = "geoquad_out"):
    """Options every sub-command takes: --x64 and --out."""
    parser.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    parser.add_argument(
        "--out",
        default=out_default,
        help=f"output folder (default: {out_default or 'none'}); "
        "created if missing, checked for writability before any computation",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="geoquad",
        description="Geometric tracking control of a quadrotor on SE(3) (Lee, Leok & McClamroch 2010), in JAX.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for _name, modname in SUBCOMMANDS:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as err:
            if err.name and modname.startswith(err.name):
                continue  # that sub-command is not installed in this build
            raise
        mod.add_parser(sub)
    return parser


def _one_line(err: BaseException) -> str:
    if isinstance(err, KeyError) and len(err.args) == 1:
        msg = f"missing key {err.args[0]!r}"
    else:
        msg = str(err) or type(err).__name__
    return " ".join(msg.split())


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    name = f"{parser.prog} {args.command}"
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        if getattr(args, "x64", False):
            import jax

            jax.config.update("jax_enable_x64", True)
        return int(args.func(args) or 0)
    except (CLIError, ValueError, TypeError, OSError, KeyError, json.JSONDecodeError) as err:
        if debug:
            raise
        if isinstance(err, CLIError):
            code = err.code
        elif isinstance(err, OSError):
            code = 1  # a failure while running (a write, a read)
        else:
            code = 2  # bad input, reported by the library's checks
        print(f"{name}: error: {_one_line(err)}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # import main from the package module (not this __main__ copy), so that CLIError raised by
    # the sub-commands (which import geoquad_jax.cli) is the class main catches
    from geoquad_jax.cli import main as _main

    sys.exit(_main())
