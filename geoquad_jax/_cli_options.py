"""The one vehicle / gains / rotor-limit option set of every ``geoquad`` sub-command.

``add_vehicle_options(parser)`` registers one argparse group::

    --vehicle NAME|FILE.json     a preset (paper, fdcl, crazyflie) or a vehicle file
                                 (geoquad_jax.vehicles: m, J, d, c_tf, g, frame, motor_limit, gains)
    --kx --kv --kR --kOmega K    a gain, scalar or per axis "K1,K2,K3" (> 0); the gains not given
                                 are the vehicle's own (its preset or file gains)
    --motor-limit F|none         rotor thrust limit [N] (default: the vehicle's; "none": no limit)
    --unscaled-gains (--no-mass) the paper's kx = 16, kv = 5.6 instead of 16 m, 5.6 m (where offered)
    --mass M, --inertia J, --inertia-scale S   the vehicle's m and J overridden (gains not rescaled)

and :func:`vehicle_from_args` turns them into pytrees and a record: ``(params, gains,
motor_limit, record)`` (host copies, numpy float64; ``record`` is
:func:`geoquad_jax.vehicles.record`, which every artifact stores and whose ``sources`` say
which gain came from where).  :func:`vehicle_lines` are the lines a sub-command prints.
Later options (plant, disturbances, sweeps) join the same group, the same vehicle-file schema
(``geoquad_jax.vehicles``) and these two functions.
"""

from __future__ import annotations

import argparse
import math

__all__ = [
    "add_vehicle_options",
    "vehicle_from_args",
    "vehicle_lines",
    "gain_value",
    "NO_LIMIT",
    "add_plant_options",
    "plant_from_args",
]

from .vehicles import GAIN_NAMES

NO_LIMIT = "none"


def _positive(s) -> float:
    try:
        v = float(s)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {s!r}")
    return v


def gain_value(s):
    """A gain: one number, or three numbers "a,b,c" (a diagonal gain), each finite and > 0."""
    parts = str(s).split(",")
    if len(parts) == 1:
        return _positive(parts[0])
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected one number or three 'a,b,c' (per axis), got {s!r}")
    return tuple(_positive(p) for p in parts)


def motor_limit_value(s):
    """A rotor thrust limit [N] > 0, or "none" (no limit)."""
    if str(s).strip().lower() == NO_LIMIT:
        return NO_LIMIT
    return _positive(s)


def add_vehicle_options(parser, motor_limit: bool = True, unscaled: bool = False):
    """Register the vehicle / gains / rotor-limit group on ``parser`` (see the module docstring)."""
    g = parser.add_argument_group("vehicle, gains and rotor limit")
    g.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|FILE.json",
        help="a preset (paper: Section 7, the default; fdcl: the authors' lab vehicle; crazyflie: a Crazyflie 2.x) "
        "or a vehicle file (JSON: m, J, d, c_tf, optional g, frame '+'|'x', motor_limit, gains; "
        "see geoquad_jax.vehicles)",
    )
    for n in GAIN_NAMES:
        g.add_argument(
            f"--{n}",
            type=gain_value,
            default=None,
            metavar="K|K1,K2,K3",
            help=f"{n} (> 0; per axis as three numbers); default: the vehicle's own",
        )
    if motor_limit:
        g.add_argument(
            "--motor-limit",
            type=motor_limit_value,
            default=None,
            metavar="F|none",
            help="clip each rotor thrust to [0, F] N through the mixer of eq. (1) (default: the vehicle's own "
            "limit: none for paper, 10.52 N for fdcl, 0.159 N for crazyflie; 'none': no limit)",
        )
    add_mass_inertia_options(g)
    if unscaled:
        g.add_argument(
            "--no-mass",
            "--unscaled-gains",
            dest="unscaled_gains",
            action="store_true",
            help="the paper's gains read as kx = 16, kv = 5.6 (DiffTune's reading) instead of 16 m, 5.6 m "
            "(with --vehicle paper)",
        )
    return g


def vehicle_from_args(args, gain_defaults: dict | None = None):
    """``(params, gains, motor_limit, record)`` from the options of :func:`add_vehicle_options`
    (host pytrees, numpy float64; the rotor limit: ``--motor-limit``, else the vehicle's).  A
    bad vehicle file or a conflict is a :class:`geoquad_jax.cli.CLIError` naming the option
    (exit 2).  ``gain_defaults``: ``{name: (value, where it comes from)}`` for gains not given
    on the command line, in place of the vehicle's (a sub-command's own start, e.g. DiffTune's)."""
    from . import vehicles
    from .cli import CLIError

    name = getattr(args, "vehicle", None)
    try:
        v = vehicles.resolve(name)
    except OSError as err:
        raise CLIError(f"--vehicle {name}: cannot read the file ({err.strerror or err})") from err
    except ValueError as err:
        raise CLIError(f"--vehicle: {err}") from err
    gains = {n: getattr(args, n, None) for n in GAIN_NAMES}
    given_by = {n: f"--{n}" for n in GAIN_NAMES}
    if getattr(args, "unscaled_gains", False):
        if v.name != "paper":
            raise CLIError(
                f"--unscaled-gains (--no-mass) applies to the paper's gains (--vehicle paper), not --vehicle {name}"
            )
        for n, val in (("kx", 16.0), ("kv", 5.6)):
            if gains[n] is not None:
                raise CLIError(f"--unscaled-gains (--no-mass) sets {n} = {val:g}; it conflicts with --{n}")
            gains[n] = val
            given_by[n] = "--unscaled-gains (kx = 16, kv = 5.6)"
    for n, (val, label) in (gain_defaults or {}).items():
        if gains[n] is None:
            gains[n], given_by[n] = val, label
    ml = getattr(args, "motor_limit", None)
    kw = {}
    if ml is not None:
        kw["motor_limit"] = None if ml == NO_LIMIT else ml
        given_by["motor_limit"] = "--motor-limit"
    v = vehicles.resolve(v, gains, given_by=given_by, **kw)
    v = _apply_mass_inertia(args, v)
    return v.params, v.gains, v.motor_limit, v.record()


def _inertia_value(s):
    """J [kg m^2]: three numbers "J1,J2,J3" (a diagonal) or nine (a 3x3 matrix, row by row)."""
    parts = str(s).split(",")
    if len(parts) not in (3, 9):
        raise argparse.ArgumentTypeError(f"expected 3 numbers (a diagonal) or 9 (a 3x3 matrix), got {s!r}")
    vals = []
    for t in parts:
        try:
            vals.append(float(t))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers, got {s!r}") from None
    return tuple(vals)


def add_mass_inertia_options(g):
    """--mass, --inertia, --inertia-scale: the vehicle's mass and inertia overridden (the gains
    not given stay the vehicle's own: they are not rescaled), e.g. to re-run one cell of a
    ``geoquad sweep`` over m or J_scale."""
    g.add_argument(
        "--mass", type=_positive, default=None, metavar="M", help="vehicle mass [kg] (default: the vehicle's)"
    )
    g.add_argument(
        "--inertia",
        type=_inertia_value,
        default=None,
        metavar="J1,J2,J3|J11,...,J33",
        help="inertia [kg m^2], diagonal or 3x3 row by row (symmetric positive definite; default: the vehicle's)",
    )
    g.add_argument(
        "--inertia-scale",
        type=_positive,
        default=None,
        metavar="S",
        help="the inertia times S (of --inertia if given, else the vehicle's; a sweep's J_scale)",
    )


def _apply_mass_inertia(args, v):
    import numpy as np

    from . import vehicles
    from .cli import CLIError

    m, J, s = (getattr(args, n, None) for n in ("mass", "inertia", "inertia_scale"))
    if m is None and J is None and s is None:
        return v
    p, sources = v.params, dict(v.sources)
    Jm = np.asarray(p.J, np.float64)
    if J is not None:
        a = np.asarray(J, np.float64)
        try:
            Jm = vehicles._inertia("--inertia", a if a.size == 3 else a.reshape(3, 3))
        except ValueError as err:
            raise CLIError(str(err).replace("--inertia: field 'J'", "--inertia")) from err
        sources["J"] = "--inertia"
    if s is not None:
        Jm = s * Jm
        sources["J"] = f"{sources.get('J', 'the vehicle')} x --inertia-scale {s:g}"
    if m is not None:
        sources["m"] = "--mass"
    p = p.replace(m=np.asarray(m if m is not None else p.m, np.float64), J=Jm)
    return v.replace(params=p, sources=sources)


def vehicle_lines(record) -> list:
    """What a sub-command prints about its vehicle: the one-line description and the sources."""
    from . import vehicles

    return [vehicles.describe(record)] + ["  " + s for s in vehicles.source_lines(record)]


# --------------------------------------------------------------------------------------
# the plant apart from the controller (geoquad_jax._plant.PlantSpec)


def _numbers(n):
    def parse(s):
        parts = str(s).split(",")
        if len(parts) != n:
            raise argparse.ArgumentTypeError(f"expected {n} numbers 'a,b,...', got {s!r}")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {s!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"expected finite numbers, got {s!r}")
        return vals

    return parse


def _nonneg(s) -> float:
    try:
        v = float(s)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {s!r}")
    return v


#: option -> PlantSpec field
PLANT_OPTIONS = {
    "mixer": "mixer",
    "rotor_tau": "tau",
    "rotor_min": "f_min",
    "plant_mass": "mass_scale",
    "plant_inertia": "inertia_scale",
    "plant_mass_spread": "mass_spread",
    "plant_inertia_spread": "inertia_spread",
    "disturbance_force": "force",
    "disturbance_moment": "moment",
    "gust": "gust",
    "gust_time": "gust_time",
    "sensor_noise": "noise",
    "plant_seed": "seed",
}


def add_plant_options(parser):
    """Register the plant group (all off by default: the vehicle flown is the controller's
    model, rotors respond instantly and are clipped one by one)."""
    g = parser.add_argument_group("plant apart from the controller (all off by default)")
    g.add_argument(
        "--mixer",
        choices=("clip", "prioritized"),
        default=None,
        help="rotor mixer at the rotor limits: clip each rotor thrust (default) or prioritized (roll/pitch, then "
        "yaw, then collective thrust gives way)",
    )
    for flag, typ, metavar, what in (
        ("--rotor-tau", _positive, "S", "rotor lag time constant [s]"),
        ("--rotor-min", _nonneg, "F", "lower rotor thrust limit [N]"),
        ("--plant-mass", _positive, "S", "actual mass = S x the model's"),
        ("--plant-inertia", _positive, "S", "actual J = S x the model's"),
        ("--plant-mass-spread", float, "W", "per sample, the actual mass scale times a factor uniform on [1-W, 1+W]"),
        ("--plant-inertia-spread", float, "W", "likewise for the inertia"),
        ("--disturbance-force", _numbers(3), "FX,FY,FZ", "constant force, inertial frame (e3 down) [N]"),
        ("--disturbance-moment", _numbers(3), "MX,MY,MZ", "constant moment, body frame [N m]"),
        ("--gust", _numbers(3), "SX,SY,SZ", "gust force std per axis [N] (with --gust-time)"),
        ("--gust-time", _positive, "T", "gust correlation time [s]"),
        (
            "--sensor-noise",
            _numbers(4),
            "SX,SV,SR,SO",
            "sensor noise std on position [m], velocity [m/s], attitude [rad], angular velocity [rad/s]",
        ),
        ("--plant-seed", int, "N", "seed of the gusts, noise and spreads (default 0)"),
    ):
        g.add_argument(flag, type=typ, default=None, metavar=metavar, help=what)
    return g


def plant_from_args(args):
    """The :class:`~geoquad_jax._plant.PlantSpec` of the options of :func:`add_plant_options`,
    or None when none is given (the model itself).  A bad combination is a CLIError naming
    the options."""
    from ._plant import PlantSpec
    from .cli import CLIError

    kw = {field: getattr(args, opt) for opt, field in PLANT_OPTIONS.items() if getattr(args, opt, None) is not None}
    if not kw:
        return None
    if "gust_time" in kw and "gust" not in kw:
        kw["gust"] = (0.0, 0.0, 0.0)
    if "gust" in kw and "gust_time" not in kw:
        raise CLIError("--gust needs --gust-time (the correlation time)")
    try:
        spec = PlantSpec(**kw)
    except (TypeError, ValueError) as err:
        raise CLIError(f"plant options: {err}") from err
    return None if spec.trivial else spec
