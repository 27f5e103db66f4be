"""``geoquad maneuver``: simulate a named maneuver, write its figure, print segment-end errors."""

from __future__ import annotations

import json
import os

NAMED = ("paper",)


def add_parser(sub):
    from ._integrators import INTEGRATORS
    from .cli import add_common, open_unit, positive_float
    from .controllers import THRUST_KINDS

    p = sub.add_parser(
        "maneuver",
        help="simulate a named maneuver (paper: Section 7) and plot it",
        description="Simulate a named maneuver, write a Fig. 5-style PNG and print the errors at the end of each segment.",
    )
    p.add_argument("name", choices=NAMED, help="paper: the five-mode maneuver of Section 7")
    p.add_argument("--dt", type=positive_float, default=1e-3, help="step size [s] (default 1e-3)")
    p.add_argument("--t-final", type=positive_float, default=12.0,
                   help="horizon [s], a whole number of steps --dt (default 12)")
    p.add_argument("--integrator", default="rk4", choices=sorted(INTEGRATORS), help="(default rk4)")
    p.add_argument(
        "--thrust",
        default="projected",
        choices=[k for k in THRUST_KINDS if k != "constant"],
        help="attitude-mode thrust law for segments (b), (d) (default projected; eq15 = Prop. 2 guarded)",
    )
    p.add_argument(
        "--heading-tol",
        type=open_unit,
        default=None,
        help="sine in (0, 1) below which Proj[b1d] counts as degenerate (default: the Section 7 value, 0.1)",
    )
    p.add_argument("--unscaled-gains", action="store_true", help="kx = 16, kv = 5.6 instead of 16 m, 5.6 m")
    add_common(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from .cli import check_steps, prepare_out

    # every check before any computation (the simulation takes a while)
    check_steps(args.dt, args.t_final)
    prepare_out(args.out)

    import jax.numpy as jnp
    import numpy as np

    import geoquad_jax as gq

    from .maneuvers import SECTION7_HEADING_TOL
    from .plots import format_table, plot_maneuver, segment_end_table

    dtype = jnp.float64 if args.x64 else jnp.float32
    htol = SECTION7_HEADING_TOL if args.heading_tol is None else args.heading_tol
    man = gq.maneuvers.paper_section7(thrust=args.thrust, heading_tol=htol)
    p = gq.QuadParams.paper(dtype)
    k = gq.Gains.paper(p, mass_scaled=not args.unscaled_gains, dtype=dtype)
    s0 = gq.State.hover(dtype=dtype)
    tr = gq.simulate(s0, man, p, k, dt=args.dt, t_final=args.t_final, integrator=args.integrator)
    rows = segment_end_table(tr, man)
    x3 = np.asarray(tr.state.x[:, 2])
    seg = np.asarray(tr.segment)
    lost = None
    if np.any(seg == 1):
        i0 = np.nonzero(seg == 1)[0]
        lost = float(x3[i0].max() - x3[i0[0]])  # altitude is -x3: a rise of x3 is a loss
    png = os.path.join(args.out, "maneuver_paper.png")
    plot_maneuver(tr, man, png, title=f"Section 7 maneuver ({args.thrust} thrust in attitude mode, dt={args.dt:g}, {jnp.dtype(dtype).name})")
    print(f"Section 7 maneuver, {args.integrator}, dt = {args.dt:g}, {jnp.dtype(dtype).name}, attitude thrust: {args.thrust}")
    print(format_table(rows))
    if lost is not None:
        print(f"altitude lost during segment (b): {lost:.3f} m (the paper: 'about 1 meter')")
    fl = int(np.asarray(tr.flags)[-1])
    if fl:
        print("flags raised during the run:", "; ".join(gq.describe_flags(fl)))
    with open(os.path.join(args.out, "maneuver_paper.json"), "w") as fh:
        json.dump({"segments": rows, "altitude_lost_b": lost, "flags": fl, "dt": args.dt, "thrust": args.thrust}, fh, indent=2)
    print(f"figure written to {os.path.abspath(png)}")
    return 0
