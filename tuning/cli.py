"""``geoquad tune``: tune the controller gains through rollouts.

Examples::

    geoquad tune --task circle --speed 2 --iterations 200 --out runs/circle2
    geoquad tune --task figure8 --vehicle crazyflie --iterations 50 --out runs/cf_fig8   # its 0.159 N rotor limit
    geoquad tune --task difftune --per-axis --iterations 100 --out runs/difftune
    geoquad tune --task hover --max-deg 30 --certified --psi1 0.15 --dt 5e-4 --t-final 2 --out runs/hover_cert
    geoquad tune --task circle --speed 2 --es --out runs/circle2_es   # also run the ES baseline
"""

from __future__ import annotations

import os
import time

# the default horizons [s] of make_task's groups (scenarios.py), for the --dt check before any
# computation; section7 keeps its 12 s maneuver whatever --t-final says
_TASK_HORIZONS = {
    "hover": (4.0,),
    "circle": (10.0,),
    "figure8": (10.0,),
    "section7": (12.0,),
    "mixed": (4.0, 10.0),
    "difftune": (10.0,),
}
_FIXED_HORIZON = ("section7",)


def _seed(s) -> int:
    import argparse

    from geoquad_jax.cli import nonneg_int

    v = nonneg_int(s)
    if v >= 2**31 - 2000:  # (the held-out split and the groups add offsets to the seed)
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**31 - 2000), got {s!r}")
    return v


def add_parser(subparsers):
    from geoquad_jax._cli_options import add_vehicle_options
    from geoquad_jax.cli import add_common, add_format, float_range, fraction, open_unit, positive_float, positive_int

    p = subparsers.add_parser(
        "tune",
        help="tune kx, kv, kR, kOmega by gradients through rollouts",
        description=__doc__,
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
    )
    from .scenarios import MAX_SPEED, TASKS

    p.add_argument("--task", choices=TASKS + ("basin",), default="circle")
    p.add_argument(
        "--speed",
        type=positive_float,
        nargs="+",
        default=None,
        help=f"circle / figure-eight speed(s) [m/s], each in (0, {MAX_SPEED:g}]",
    )
    p.add_argument("--iterations", type=positive_int, default=200)
    p.add_argument(
        "--lr", type=positive_float, default=0.05, help="Adam peak learning rate (> 0) on log-gains (default 0.05)"
    )
    p.add_argument("--certified", action="store_true", help="keep the Proposition 3 margin positive")
    p.add_argument(
        "--psi1", type=open_unit, default=0.5, help="psi1 in (0, 1) of Proposition 3 for --certified (default 0.5)"
    )
    p.add_argument("--per-axis", action="store_true", help="12 per-axis gains instead of 4 scalars")
    p.add_argument(
        "--mode",
        choices=("auto", "forward", "reverse"),
        default="auto",
        help="gradient mode (default auto: reverse for 12 gains over >= 64 rollouts, else forward; "
        "the measured faster one)",
    )
    p.add_argument(
        "--dt", type=positive_float, default=2.5e-3, help="step [s]; must divide the horizons (default 2.5e-3)"
    )
    p.add_argument(
        "--t-final",
        type=positive_float,
        default=None,
        help="override the task horizon [s] (a whole number of steps --dt; not for section7)",
    )
    p.add_argument(
        "--robust", type=fraction, default=0.0, help="draw m and J within +-this fraction in [0, 1) (e.g. 0.2)"
    )
    p.add_argument("--hover-n", type=positive_int, default=8, help="number of hover-recovery attitudes")
    p.add_argument(
        "--max-deg",
        type=float_range(0.0, 180.0, hi_open=False),
        default=175.0,
        help="largest hover initial attitude error in (0, 180] deg (default 175)",
    )
    p.add_argument(
        "--patience", type=positive_int, default=10, help="early stopping: held-out evaluations without improvement"
    )
    p.add_argument("--es", action="store_true", help="also run the ES baseline at the same rollout budget")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--no-figures", action="store_true")
    add_format(p)
    g = add_vehicle_options(p, unscaled=True)
    g.description = (
        "the vehicle the tasks fly and the gains the tuner starts from; with a rotor limit (the vehicle's, or "
        "--motor-limit) every training and evaluation rollout clips each rotor thrust to [0, F]"
    )
    from geoquad_jax._cli_options import add_plant_options

    add_plant_options(p)
    from .basin_task import add_arguments as _basin_arguments

    _basin_arguments(p)
    add_common(p, out_default="tune_out")
    p.set_defaults(func=run)
    return p


def _check(args):
    """Checks before any computation (argparse has checked each value on its own)."""
    from geoquad_jax.cli import CLIError, check_steps, prepare_out

    if args.t_final is not None and args.task in _FIXED_HORIZON:
        raise CLIError(
            f"--t-final does not apply to --task {args.task} (its horizon is fixed: "
            f"{', '.join(f'{h:g} s' for h in _TASK_HORIZONS[args.task])})"
        )
    horizons = (args.t_final,) if args.t_final is not None else _TASK_HORIZONS.get(args.task, ())
    for h in horizons:
        if args.t_final is None:
            try:
                check_steps(args.dt, h)
            except CLIError as err:
                raise CLIError(
                    f"--dt {args.dt:g} does not divide the {h:g} s horizon of --task {args.task}; "
                    "choose another --dt or give --t-final"
                ) from err
        else:
            check_steps(args.dt, h)
    prepare_out(args.out)


def _vehicle(args):
    """(params, gains, motor_limit, record) of the run; --task difftune starts from DiffTune's
    kx = 16, kv = 5.6 (not mass-scaled) unless gains are given."""
    from geoquad_jax._cli_options import vehicle_from_args

    start = None
    if args.task == "difftune" and not args.unscaled_gains and args.vehicle in (None, "paper"):
        start = {n: (v, f"--task difftune (DiffTune's {n} = {v:g})") for n, v in (("kx", 16.0), ("kv", 5.6))}
    return vehicle_from_args(args, gain_defaults=start)


def run(args):
    _check(args)
    params_h, gains_h, motor_limit, vrec = _vehicle(args)
    from geoquad_jax._cli_options import plant_from_args

    plant = plant_from_args(args)
    if plant is not None and args.task == "basin":
        from geoquad_jax.cli import CLIError

        raise CLIError("the plant options apply to the maneuver tasks, not (yet) to --task basin")
    if args.task == "basin":  # --task basin: geoquad_tuning.basin_task
        from .basin_task import run_cli

        return run_cli(args, params_h, gains_h, motor_limit, vrec)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import geoquad_jax as gq
    from geoquad_jax._cli_options import vehicle_lines
    from geoquad_jax._jsonio import write_json
    from geoquad_jax.cli import CLIError

    from . import figures
    from .loss import Weights, gains_to_theta
    from .optimize import (
        TuneConfig,
        es_search,
        evaluate,
        prop3_hypotheses,
        resolve_grad_mode,
        rotor_feasibility,
        tune,
    )
    from .scenarios import make_task

    difftune = args.task == "difftune"
    weights = Weights.difftune() if difftune else Weights()
    per_axis = args.per_axis
    dtype = jnp.float64 if args.x64 else jnp.float32
    params = params_h.astype(dtype)
    k0 = gains_h.astype(dtype)
    if not per_axis and any(jnp.shape(getattr(k0, n)) != () for n in ("kx", "kv", "kR", "kOmega")):
        raise CLIError("the start gains are per axis (the vehicle's or --kx..); tune them with --per-axis")
    theta0 = gains_to_theta(k0, per_axis=per_axis, dtype=dtype)
    train = make_task(
        args.task,
        args.speed,
        robust=args.robust,
        seed=args.seed,
        split="train",
        hover_n=args.hover_n,
        t_final=args.t_final,
        max_deg=args.max_deg,
        params=params,
    )
    val = make_task(
        args.task,
        args.speed,
        robust=args.robust,
        seed=args.seed,
        split="val",
        hover_n=args.hover_n,
        t_final=args.t_final,
        max_deg=args.max_deg,
        params=params,
    )
    if plant is not None:  # every rollout flies its own plant (the certificates keep the model)
        from .scenarios import with_plant

        train, val = with_plant(train, plant, 0), with_plant(val, plant, 1)
    cfg = TuneConfig(
        iterations=args.iterations,
        lr=args.lr,
        grad_mode=args.mode,
        dt=args.dt,
        certified=args.certified,
        psi1=args.psi1,
        patience=args.patience,
        seed=args.seed,
        motor_limit=motor_limit,
    )
    print(
        f"geoquad tune: task {args.task}, {sum(g.size for g in train)} training rollouts of "
        f"{', '.join(f'{g.t_final:g} s' for g in train)} at dt = {args.dt:g}, {theta0.shape[0]} log-gains, "
        f"{resolve_grad_mode(args.mode, theta0.shape[0], sum(g.size for g in train))}-mode gradients, {'certified' if args.certified else 'unconstrained'}, {dtype.__name__}"
    )
    for line in vehicle_lines(vrec):
        print(f"  {line}")
    ml = motor_limit
    l0, rmse0 = evaluate(theta0, train, args.dt, weights, motor_limit=ml)
    lv0, rmsev0 = evaluate(theta0, val, args.dt, weights, motor_limit=ml)
    res = tune(theta0, train, val, cfg, weights)  # (a ValueError becomes one line in geoquad_jax.cli.main)
    l1, rmse1 = evaluate(res.theta, train, args.dt, weights, motor_limit=ml)
    lv1, rmsev1 = evaluate(res.theta, val, args.dt, weights, motor_limit=ml)
    out = {
        "task": args.task,
        "vehicle": vrec,
        "motor_limit": ml,
        "plant": None if plant is None else plant.to_dict(),
        "speeds": args.speed,
        "per_axis": per_axis,
        "certified": args.certified,
        "grad_mode": res.config["grad_mode_used"],
        "dtype": dtype.__name__,
        "iterations_run": len(res.history["iter"]),
        "wall_s": res.wall_s,
        "initial": {
            "gains": {n: np.asarray(getattr(k0, n)).tolist() for n in ("kx", "kv", "kR", "kOmega")},
            "train_loss": l0,
            "val_loss": lv0,
            "train_rmse": rmse0,
            "val_rmse": rmsev0,
            "margin": res.history["margin"][0],
        },
        "tuned": {
            "gains": res.gains,
            "train_loss": l1,
            "val_loss": lv1,
            "train_rmse": rmse1,
            "val_rmse": rmsev1,
            "margin": res.margin,
        },
        "labels": {"train": [lab for g in train for lab in g.labels], "val": [lab for g in val for lab in g.labels]},
        # what each scenario group's command computes (geoquad_jax.command_fingerprint, over its batch of instances)
        "commands": [
            {
                "split": split,
                "group": g.name,
                "labels": g.labels,
                "command_fingerprint": gq.command_fingerprint(g.maneuver, dtype, batched=True),
            }
            for split, groups in (("train", train), ("val", val))
            for g in groups
        ],
        "config": res.config,
        "history": res.history,
    }
    feas = {
        "initial": rotor_feasibility(theta0, val, args.dt, weights, motor_limit=ml),
        "tuned": rotor_feasibility(jnp.asarray(res.theta, dtype), val, args.dt, weights, motor_limit=ml),
    }
    out["rotor_feasibility"] = feas
    ratios = {k: (np.asarray(rmse0[k]) / np.asarray(rmse1[k])).tolist() for k in rmse0 if "/" not in k}
    out["rmse_ratio_train"] = ratios
    print(f"  loss: train {l0:.5g} -> {l1:.5g}, held-out {lv0:.5g} -> {lv1:.5g}  ({res.wall_s:.1f} s)")
    print(f"  gains: {res.gains}")
    for name, fz in feas.items():
        dm = fz["demand"]
        line = (
            f"  rotor thrust, held-out rollouts, {name} gains: demanded {dm['rotor_thrust_min']:.4g} .. "
            f"{dm['rotor_thrust_max']:.4g} N"
        )
        if ml is not None:
            lim = fz["limited"]
            line += (
                f" ({'within' if dm['feasible'] else 'OUTSIDE'} [0, {ml:g}]); under the limit: final ||e_x|| <= "
                f"{lim['final_ex_max']:.3g} m, {lim['fell']} of {lim['instances']} fell"
            )
        print(line)
    from geoquad_jax import certificates as C

    with jax.enable_x64(True):
        m_start = float(
            C.prop3_certificate(
                gains_h.astype(jnp.float64),
                params_h.astype(jnp.float64),
                psi1=args.psi1,
                B=res.config["B"],
                ev0_norm=res.config["ev0"],
            ).margin
        )
    out["initial"]["margin"] = m_start
    moved = (
        f" (start moved into the certified set: scaling '{res.config['start_scaling']}' by "
        f"{res.config['start_scale']:.4g}, margin "
        f"{res.history['margin'][0]:.4g})"
        if res.config["start_scale"] != 1.0
        else ""
    )
    print(
        f"  Prop. 3 margin (psi1 = {args.psi1:g}, B = {res.config['B']:.4g}, ||e_v(0)|| = {res.config['ev0']:.3g}): "
        f"{m_start:.4g}{moved} -> {res.margin:.4g}"
    )
    hyp0 = prop3_hypotheses(theta0, train, args.psi1, args.dt)
    hyp1 = prop3_hypotheses(res.theta, train, args.psi1, args.dt)
    out["initial"]["prop3_hypotheses"], out["tuned"]["prop3_hypotheses"] = hyp0, hyp1
    print(
        f"  Prop. 3 hypotheses (26), (33) at t = 0: max Psi(R(0), Rc(0)) {hyp0['psi0_max']:.3g} -> "
        f"{hyp1['psi0_max']:.3g}; fraction of instances inside the region {hyp0['in_region']:.2f} -> "
        f"{hyp1['in_region']:.2f}"
    )
    for k in ratios:
        print(
            f"  RMSE e_x [{k}] before {np.round(rmse0[k], 4).tolist()} after {np.round(rmse1[k], 4).tolist()} "
            f"ratio {np.round(ratios[k], 3).tolist()}"
        )
        print(
            f"    peak thrust |f| [N] before {np.round(rmse0[k + '/fmax'], 1).tolist()} after "
            f"{np.round(rmse1[k + '/fmax'], 1).tolist()};  peak ||M|| [N m] before "
            f"{np.round(rmse0[k + '/Mmax'], 2).tolist()} after {np.round(rmse1[k + '/Mmax'], 2).tolist()}"
        )
    if args.es:
        budget = res.history["rollouts"][-1]
        t = time.time()
        es = es_search(theta0, train, budget, dt=args.dt, weights=weights, seed=args.seed, motor_limit=ml)
        wall_es = time.time() - t
        les, rmse_es = evaluate(jnp.asarray(es["theta"], dtype), train, args.dt, weights, motor_limit=ml)
        lves, _ = evaluate(jnp.asarray(es["theta"], dtype), val, args.dt, weights, motor_limit=ml)
        out["es"] = {
            "gains": es["gains"],
            "train_loss": les,
            "val_loss": lves,
            "train_rmse": rmse_es,
            "history": es["history"],
            "wall_s": wall_es,
            "budget_rollouts": budget,
        }
        print(
            f"  ES baseline at {budget} rollouts: train loss {les:.5g}, held-out {lves:.5g} ({wall_es:.1f} s); "
            f"gains {es['gains']}"
        )
        for k in ratios:
            print(
                f"    ES RMSE e_x [{k}] {np.round(rmse_es[k], 4).tolist()}, peak |f| "
                f"{np.round(rmse_es[k + '/fmax'], 1).tolist()} N, peak ||M|| {np.round(rmse_es[k + '/Mmax'], 2).tolist()} N m"
            )
    if not args.no_figures:
        fm = args.format
        cap = figures.caption(args.task, vrec, ml)
        figures.plot_losses(res.history, os.path.join(args.out, "loss.png"), title=cap, formats=fm)
        figures.plot_gains(res.history, os.path.join(args.out, "gains.png"), title=cap, formats=fm)
        figures.plot_tracking(
            theta0,
            res.theta,
            val,
            args.dt,
            os.path.join(args.out, "tracking_heldout.png"),
            title=cap,
            formats=fm,
            motor_limit=ml,
        )
        if args.es:
            figures.plot_grad_vs_es(
                res.history, out["es"]["history"], os.path.join(args.out, "grad_vs_es.png"), title=cap, formats=fm
            )
    path = os.path.join(args.out, "result.json")
    write_json(path, out, indent=1)
    print(f"  wrote {path}")
    return 0
