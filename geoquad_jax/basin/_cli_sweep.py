"""``geoquad sweep``: a stability atlas, the basin over a grid of gains and vehicle parameters.

    geoquad sweep --mode attitude --grid kR=1:30:20 --grid kOmega=0.5:8:20 --log
                  --samples 4096 --t-final 5 --motor-limit 15 --out DIR
                  [--grid NAME=V1,V2,...] [--mark LABEL:NAME=V,NAME=V] [--resume | --overwrite]
                  [every option of geoquad basin: --vehicle, --kx ..., --mass, --omega-max, --seed, ...]

Grid axes (--grid, repeatable; the last one varies fastest): kx, kv, kR, kOmega (every axis of
the gain; kR.3, kOmega.12: those axes only), m [kg], J_scale (the inertia times it),
motor_limit [N].  NAME=START:STOP:N gives N evenly spaced values (--log: geometrically), or
list them, NAME=V1,V2,...; every value > 0.  Off the grid, the gains, mass, inertia and rotor
limit are the vehicle's (or --kx ..., --mass ..., --motor-limit): gains are not rescaled with
m or J_scale.  Every cell is a basin study of --samples samples on the same initial
conditions (same --seed, same sample indices), all cells in one compiled program (one per
distinct rotor limit), chunked and resumable in --out like geoquad basin; --samples is per
cell.  Writes sweep.json (per cell: values, converged fraction with its 95% Wilson interval,
class fractions, median and 95th-percentile convergence time, the Props. 1/3/6 verdict on the
cell's gains) and atlas.png.  Re-run one cell alone with geoquad basin and the cell's values
(--kR ..., --mass ..., --inertia-scale ..., --motor-limit ...).
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    from ..cli import add_common
    from ._cli import add_study_options

    p = subparsers.add_parser(
        "sweep",
        help="stability atlas (issue 17): basin studies over a grid of gains / mass / inertia / rotor limit",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("the grid")
    g.add_argument(
        "--grid",
        action="append",
        default=None,
        metavar="NAME=START:STOP:N|NAME=V1,V2,...",
        help="a grid axis (repeatable): kx, kv, kR, kOmega (kR.3: one axis of the gain), m, J_scale, motor_limit",
    )
    g.add_argument("--log", action="store_true", help="START:STOP:N axes spaced geometrically")
    g.add_argument(
        "--mark",
        action="append",
        default=None,
        metavar="LABEL:NAME=V[,NAME=V]",
        help="a point to mark on the atlas (repeatable), e.g. 'tuned:kR=7.09,kOmega=3.15' (the vehicle's own "
        "values are always marked)",
    )
    add_study_options(p, what="sweep")
    add_common(p, out_default="sweep_out")
    p.set_defaults(func=run)
    return p


def _parse_marks(specs) -> dict:
    from ..cli import CLIError
    from ._sweep import _axis_name

    marks = {}
    for spec in specs or []:
        label, sep, rest = str(spec).rpartition(":")
        if not sep or not label or not rest:
            raise CLIError(f"--mark {spec!r}: expected LABEL:NAME=V[,NAME=V]")
        vals = {}
        for item in rest.split(","):
            name, eq, v = item.partition("=")
            try:
                _axis_name(name.strip())
                vals[name.strip()] = float(v)
            except ValueError as err:
                raise CLIError(f"--mark {spec!r}: {err if eq else 'expected NAME=V'}") from None
        marks[label] = vals
    return marks


def run(args) -> int:
    from .._cli_options import plant_from_args, vehicle_from_args, vehicle_lines
    from ..cli import CLIError, check_steps, command_line, prepare_out
    from ._cli import _check_host_devices, _check_manifests, _set_host_devices, study_config
    from ._sweep import parse_grid

    # every check before JAX starts or anything computes
    check_steps(args.dt, args.t_final)
    if not args.grid:
        raise CLIError("no --grid axis given (e.g. --grid kR=1:30:20)")
    axes = []
    for spec in args.grid:
        try:
            axes.append(parse_grid(spec, log=args.log))
        except ValueError as err:
            raise CLIError(f"--grid {spec}: {err}") from None
    marks = _parse_marks(args.mark)
    n_host = _check_host_devices(args)
    prepare_out(args.out)
    _check_manifests(args.out, 0, 1, args.overwrite)
    params, gains, motor_limit, vrec = vehicle_from_args(args)
    if plant_from_args(args) is not None:
        raise CLIError(
            "the plant options (--rotor-tau, --mixer, mismatch, disturbances, noise) are not supported by sweep yet"
        )
    base = study_config(args, params, gains, motor_limit)
    from ._sweep import SweepConfig, default_marks

    try:
        cfg = SweepConfig(base=base, axes=tuple(axes))
    except ValueError as err:
        raise CLIError(str(err)) from None
    marks = {**default_marks(cfg, f"vehicle {vrec['name']} (as given)"), **marks}

    _set_host_devices(n_host, explicit=bool(args.host_devices))
    import jax

    from ._sweep import sweep

    print(
        f"geoquad sweep: {cfg.mode} mode, {' x '.join(f'{n}[{len(v)}]' for n, v in cfg.axes)} = {cfg.n_cells} cells "
        f"x {base.n_samples} samples = {cfg.n_samples} rollouts of {base.n_steps} steps of {base.dt:g} s, "
        f"{base.dtype}, {jax.local_device_count()} local device(s) -> {args.out}",
        file=sys.stderr,
    )
    for line in vehicle_lines(vrec):
        print(f"  {line}", file=sys.stderr)
    res = sweep(
        base,
        cfg.axes,
        args.out,
        resume=args.resume,
        overwrite=args.overwrite,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
        vehicle=vrec,
        marks=marks,
        plots=not args.no_plots,
        formats=args.format,
        command_line=command_line(args),
    )
    t = res.study.timing
    if t.get("samples"):
        print(
            f"  compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s for {t['samples']} new rollouts "
            f"({t['samples'] * base.n_steps / t['run_s']:.3g} vehicle-steps/s)"
        )
    best = max(res.cells, key=lambda c: c["converged_fraction"] if c["converged_fraction"] is not None else -1)
    lo, hi = best["converged_fraction_wilson"]
    vals = ", ".join(f"{k} = {v:.4g}" for k, v in best["values"].items())
    print(f"  best cell {best['cell']}: {vals}: converged {best['converged_fraction']:.4f} [95% {lo:.4f}, {hi:.4f}]")
    for p in res.paths:
        print(f"  wrote {p}")
    if not res.paths:
        print(f"  (nothing written: out {os.fspath(args.out)!r})")
    return 0
