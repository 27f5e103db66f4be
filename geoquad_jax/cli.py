"""The ``geoquad`` command line tool.

Sub-commands live in their own modules, each exposing ``add_parser(subparsers)`` that
registers a parser with ``set_defaults(func=...)``; this file only assembles them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (name, module): each module defines add_parser(subparsers)
SUBCOMMANDS = [
    ("maneuver", "geoquad_jax._cli_maneuver"),
    ("basin", "geoquad_jax.basin._cli"),
    ("certify", "geoquad_jax._cli_certify"),
    ("tune", "geoquad_tuning.cli"),
]


def add_common(parser: argparse.ArgumentParser, out_default: str = "geoquad_out"):
    """Options every sub-command takes: --x64 and --out."""
    parser.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    parser.add_argument("--out", default=out_default, help=f"output folder (default: {out_default})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="geoquad",
        description="Geometric tracking control of a quadrotor on SE(3) (Lee, Leok & McClamroch 2010), in JAX.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in SUBCOMMANDS:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as err:
            if err.name and modname.startswith(err.name):
                continue  # that sub-command is not installed in this build
            raise
        mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if getattr(args, "x64", False):
        import jax

        jax.config.update("jax_enable_x64", True)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
