"""``geoquad falsify``: search a region of initial conditions for failing starts.

Examples::

    geoquad falsify --mode attitude --region prop1 --t-final 6 --starts 64 --iterations 30 --out fz_prop1
    geoquad falsify --mode position --region prop4 --t-final 6 --starts 64 --iterations 18 --restart-after 3 --out fz_prop4
    geoquad falsify --mode position --region prop4 --study basin_pos --out fz_seeded     # seed from a study
    geoquad falsify --mode attitude --region box --angle-max 120 --omega-max 5 --random --out fz_box
    geoquad falsify --replay fz_prop4/result.json:0      # re-run the worst start found, print its class
"""

from __future__ import annotations

import json
import math
import os


def add_parser(subparsers):
    import argparse

    from .cli import (
        add_common,
        add_format,
        float_range,
        nonneg_float,
        nonneg_int,
        open_unit,
        positive_float,
        positive_int,
    )

    REGION_KINDS = ("prop1", "prop3", "prop4", "prop6", "prop7", "box")  # = geoquad_jax.falsify.REGION_KINDS

    p = subparsers.add_parser(
        "falsify",
        help="gradient search for failing initial conditions in a region",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--mode", choices=("attitude", "position", "velocity"), default="attitude")
    p.add_argument(
        "--region",
        choices=REGION_KINDS,
        default=None,
        help="certified region of Props. 1/3/4/6/7 or a box (default: prop1, prop4, prop7 by mode)",
    )
    p.add_argument(
        "--psi-margin",
        type=float_range(0.0, 1.0, lo_open=False),
        default=1e-4,
        help="certified regions: Psi(0) <= top - this (default 1e-4)",
    )
    p.add_argument(
        "--omega-margin",
        type=float_range(0.0, 1.0, lo_open=False),
        default=1e-3,
        help="certified regions: ||e_Omega(0)||^2 <= (1 - this) * bound (default 1e-3)",
    )
    p.add_argument(
        "--angle-min",
        type=float_range(0.0, 180.0, lo_open=False, hi_open=False),
        default=0.0,
        help="box: smallest rotation angle of R(0) [deg]",
    )
    p.add_argument(
        "--angle-max",
        type=float_range(0.0, 180.0, lo_open=False, hi_open=False),
        default=180.0,
        help="box: largest rotation angle of R(0) [deg]",
    )
    p.add_argument("--axis", type=float, nargs=3, default=None, help="box: fixed rotation axis of R(0)")
    p.add_argument("--omega-max", type=nonneg_float, default=20.0, help="box: ||Omega(0)|| bound [rad/s]")
    p.add_argument("--x-radius", type=nonneg_float, default=0.0, help="x(0) in the ball of this radius about 0")
    p.add_argument("--v-radius", type=nonneg_float, default=0.0, help="v(0) in the ball of this radius about 0")
    p.add_argument(
        "--heading-tol",
        type=open_unit,
        default=None,
        help="position/velocity: PositionControl/VelocityControl heading_tol (default: bare eq. 36/52)",
    )
    p.add_argument("--t-final", type=positive_float, default=4.0)
    p.add_argument("--dt", type=positive_float, default=2e-3)
    p.add_argument("--psi1", type=open_unit, default=0.9, help="psi1 of Props. 3/6 (default 0.9, as the basin study)")
    p.add_argument("--starts", type=positive_int, default=32, help="starts searched at once")
    p.add_argument("--iterations", type=nonneg_int, default=30)
    p.add_argument("--lr", type=positive_float, default=0.05, help="Adam step (rad; omega-scale rad/s)")
    p.add_argument("--omega-scale", type=positive_float, default=5.0)
    p.add_argument(
        "--tail",
        type=float_range(0.0, 1.0, hi_open=False),
        default=0.25,
        help="fraction of the horizon the score averages (default 0.25)",
    )
    p.add_argument("--w-div", type=nonneg_float, default=1.0, help="weight of the soft divergence term")
    p.add_argument(
        "--restart-after",
        type=nonneg_int,
        default=0,
        help="restart a start after this many failing iterations in a row (0: never)",
    )
    p.add_argument("--study", default=None, help="basin study folder: seed from its failures / near-failures")
    p.add_argument("--random", action="store_true", help="also run a same-budget random search")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument(
        "--replay",
        default=None,
        metavar="RESULT.json[:I]",
        help="re-run worst start I (default 0) of a result file and print its class, with the result's vehicle, "
        "gains, rotor limit, integrator, tolerances and dtype; the default and the --heading-tol commands are "
        "rebuilt (checked against the result's command_fingerprint), any other command is refused",
    )
    p.add_argument("--no-figure", action="store_true")
    from ._cli_options import add_plant_options, add_vehicle_options

    add_format(p)
    add_vehicle_options(p)
    add_plant_options(p)
    add_common(p, out_default="falsify_out")
    p.set_defaults(func=run)
    return p


_DEFAULT_REGION = {"attitude": "prop1", "position": "prop4", "velocity": "prop7"}


def _config(args, params, gains, motor_limit):
    from ._cli_options import plant_from_args
    from .falsify import FalsifyConfig, Region, region_mode

    kind = args.region or _DEFAULT_REGION[args.mode]
    if kind != "box" and region_mode(kind) != args.mode:
        from .cli import CLIError

        raise CLIError(f"--region {kind} belongs to {region_mode(kind)} mode, not --mode {args.mode}")
    reg = Region(
        kind,
        psi_margin=args.psi_margin,
        omega_margin=args.omega_margin,
        angle_min=math.radians(args.angle_min),
        angle_max=math.radians(args.angle_max),
        axis=None if args.axis is None else tuple(args.axis),
        omega_max=args.omega_max,
        x_radius=args.x_radius,
        v_radius=args.v_radius,
    )
    from .falsify import hover_or_hold

    if args.heading_tol is not None and args.mode == "attitude":
        from .cli import CLIError

        raise CLIError("--heading-tol applies to position and velocity mode only")
    command, _ = hover_or_hold(args.mode, args.heading_tol)
    return FalsifyConfig(
        mode=args.mode,
        region=reg,
        command=command,
        params=params,
        gains=gains,
        t_final=args.t_final,
        dt=args.dt,
        motor_limit=motor_limit,
        psi1=args.psi1,
        n_starts=args.starts,
        iterations=args.iterations,
        lr=args.lr,
        omega_scale=args.omega_scale,
        tail=args.tail,
        w_div=args.w_div,
        seed=args.seed,
        dtype="float64" if args.x64 else "float32",
        plant=plant_from_args(args),
    )


def _replay(args):
    import numpy as np

    import geoquad_jax as gq

    from ._fingerprint import CommandMismatchError
    from ._jsonio import dumps
    from .cli import CLIError
    from .falsify import rebuild_command, replay

    path, _, idx = args.replay.partition(":")
    try:
        i = int(idx) if idx else 0
    except ValueError:
        raise CLIError(f"--replay: bad index {idx!r} (RESULT.json[:I])") from None
    with open(path) as fh:
        d = json.load(fh)
    worst = d.get("worst", [])
    if not 0 <= i < len(worst):
        raise CLIError(f"--replay: {path} has {len(worst)} worst starts, no index {i}")
    c = d["config"]
    fp = c.get("command_fingerprint")  # (results written before fingerprints: the description decides)
    try:
        command, _ = rebuild_command(c["mode"], c.get("command"), fp, c["dtype"])
    except ValueError as err:
        raise CLIError(
            f"--replay rebuilds the default and the --heading-tol commands, but {path} searched another one; "
            "replay this start with its Python snippet and the searched command (falsify.replay(..., command=...))"
        ) from err
    dt_ = np.float64 if c["dtype"] == "float64" else np.float32
    s = worst[i]["state"]
    try:
        s0 = gq.State(**{k: np.asarray(v, dt_) for k, v in s.items()})
    except (TypeError, ValueError) as err:  # null (a non-finite value in strict JSON), a string, ...
        raise CLIError(f"--replay: worst[{i}].state of {path} is not a state of numbers ({err})") from None
    # (the state is then checked as simulate checks it: finite, R a rotation; a ValueError naming it)
    # the run's vehicle, gains, rotor limit, integrator, tolerances and dtype, all from the result
    k = gq.Gains(**{n: np.asarray(v, np.float64) for n, v in c["gains"].items()})
    p = gq.QuadParams(**{n: np.asarray(v, np.float64) for n, v in c["params"].items()})
    try:
        out = replay(
            s0,
            mode=c["mode"],
            command=command,
            params=p,
            gains=k,
            t_final=c["t_final"],
            dt=c["dt"],
            integrator=c["integrator"],
            motor_limit=c["motor_limit"],
            psi1=c["psi1"],
            dtype=c["dtype"],
            plant=c.get("plant"),
            command_fingerprint=fp,  # checked before anything runs
            **c.get("tolerances", {}),
        )
    except CommandMismatchError as err:
        raise CLIError(
            f"--replay rebuilds the default and the --heading-tol commands, but {path} searched another one ({err}); "
            "replay this start with its Python snippet and the searched command"
        ) from err
    from .vehicles import record

    vrec = d.get("vehicle") or record(p, k, c["motor_limit"])
    out["vehicle"] = vrec["label"]
    print(dumps({"stored_class": worst[i]["class_name"], **out}, indent=1))  # strict JSON
    return 0


def run(args):
    from ._jsonio import write_json
    from .cli import CLIError, check_steps, prepare_out

    if args.replay:
        if args.x64:
            import jax

            jax.config.update("jax_enable_x64", True)
        return _replay(args)
    check_steps(args.dt, args.t_final)
    if args.angle_min > args.angle_max:
        raise CLIError(f"--angle-min {args.angle_min:g} exceeds --angle-max {args.angle_max:g}")
    if args.study is not None and not os.path.isdir(args.study):
        raise CLIError(f"--study {args.study!r} is not a folder")
    from ._cli_options import vehicle_from_args, vehicle_lines

    params, gains, motor_limit, vrec = vehicle_from_args(args)
    cfg = _config(args, params, gains, motor_limit)
    prepare_out(args.out)

    from .falsify import falsify, plot_falsify, random_search

    print(
        f"geoquad falsify: {cfg.mode} mode, region {cfg.region.kind}, {cfg.n_starts} starts x "
        f"{cfg.iterations} iterations, t_final {cfg.t_final:g} s, dt {cfg.dt:g}"
    )
    for line in vehicle_lines(vrec):
        print(f"  {line}")
    res = falsify(cfg, study=args.study, progress=True, restart_after=args.restart_after)
    d = res.to_dict()
    d["vehicle"] = vrec
    rnd = None
    if args.random:
        rnd = random_search(cfg, res.rollouts, seed=args.seed + 1)
        d["random_search"] = {k: v for k, v in rnd.items() if k not in ("scores", "classes")}
        print(
            f"  random search, {rnd['rollouts']} rollouts: best score {rnd['best']:.3f} (class {rnd['best_class']}), "
            f"{rnd['n_fail']} failing, {rnd['n_distinct']} distinct ({rnd['wall_s']:.0f} s)"
        )
    path = os.path.join(args.out, "result.json")
    write_json(path, d, indent=1)
    w = res.worst[0] if res.worst else None
    print(
        f"  {res.rollouts} rollouts in {res.wall_s:.0f} s (compile {res.compile_s:.0f} s); every iterate inside the "
        f"region: {res.inside_all}; failing iterates {len(res.failures)}, distinct {res.n_distinct}"
    )
    if w:
        print(
            f"  worst: score {w['score']:.3f}, {w['class_name']}, Psi(0) {w['psi0']:.6f}, "
            f"||e_Omega(0)|| {w['eomega0']:.4f}\n  replay: geoquad falsify --replay {path}:0\n  {w['replay']}"
        )
    else:
        print("  no start stayed inside the region (nothing to report or replay): check the region's bounds")
    if not args.no_figure:
        print(f"  figure {plot_falsify(res, os.path.join(args.out, 'falsify.png'), random=rnd, formats=args.format)}")
    print(f"  wrote {path}")
    return 0
