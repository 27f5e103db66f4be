"""Checks at the API boundary: clear errors for bad input, before anything is traced.

Values that are tracers (inside ``jit``/``vmap``/``grad``) cannot be checked in Python;
for those, ``simulate`` sets per-sample flags instead (FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS,
FLAG_NONFINITE).
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from . import _so3
from ._plant import Plant
from ._types import FLAG_BAD_GAINS, FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS, FLAG_NONFINITE, Gains, QuadParams, State

#: the step counter is int32
MAX_STEPS = 2**31 - 2

__all__ = [
    "validate_state",
    "validate_state_batch",
    "validate_params",
    "validate_params_batch",
    "validate_gains_batch",
    "validate_gains",
    "validate_time",
    "validate_options",
    "check_float_dtypes",
    "check_no_lists",
    "validate_output_size",
    "trajectory_bytes",
    "max_output_bytes",
    "real_number",
    "rotation_tol",
    "input_flags",
]


def _concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def rotation_tol(dtype) -> float:
    """Tolerance on ||R^T R - I|| and |det R - 1| for "R is a rotation"."""
    return max(1e3 * float(jnp.finfo(dtype).eps), 1e-6)


def _shape(name, a, shape):
    s = tuple(np.shape(a))
    if s != shape:
        hint = " (simulate is single-vehicle: batch with jax.vmap)" if len(s) > len(shape) else ""
        raise ValueError(f"{name} must have shape {shape}, got {s}{hint}")


def validate_state(s: State, name="state"):
    if not isinstance(s, State):
        raise TypeError(f"{name} must be a geoquad_jax.State, got {type(s).__name__}")
    _shape(f"{name}.x", s.x, (3,))
    _shape(f"{name}.v", s.v, (3,))
    _shape(f"{name}.R", s.R, (3, 3))
    _shape(f"{name}.omega", s.omega, (3,))
    if s.rotor is not None:
        _shape(f"{name}.rotor", s.rotor, (4,))
    _float_dtypes(s, name)
    for fld in ("x", "v", "R", "omega") + (() if s.rotor is None else ("rotor",)):
        a = getattr(s, fld)
        if _concrete(a) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"{name}.{fld} has non-finite entries: {np.asarray(a)}")
    if _concrete(s.R):
        R = np.asarray(s.R, dtype=np.float64)
        tol = rotation_tol(jnp.asarray(s.R).dtype)
        orth = np.linalg.norm(R.T @ R - np.eye(3))
        det = np.linalg.det(R)
        if orth > tol or abs(det - 1.0) > tol:
            raise ValueError(
                f"{name}.R is not a rotation matrix: ||R^T R - I|| = {orth:.3g}, det R = {det:.6g} "
                f"(tolerance {tol:.1g}); use geoquad_jax.so3.project_to_so3 or build it with so3.exp"
            )


def _no_list(a, name):
    if isinstance(a, (list, tuple)):
        raise TypeError(f"{name} must be an array or a number, got a Python {type(a).__name__} (use jnp.asarray(...))")


def _float_dtypes(tree, name):
    """Every leaf float32 or float64 (complex, integer or 16-bit floats are refused: the
    tolerances and flags are set for these two); Python lists and tuples are refused by name."""
    for fld, a in vars(tree).items():
        if a is None or isinstance(a, str):  # an optional field that is off; a static option
            continue
        if hasattr(a, "__dataclass_fields__"):  # a nested pytree (a Plant's QuadParams)
            _float_dtypes(a, f"{name}.{fld}")
            continue
        _no_list(a, f"{name}.{fld}")
        if fld == "seed" and type(tree).__name__ == "Plant":
            continue
        dt = np.dtype(jnp.result_type(a))
        if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise TypeError(f"{name}.{fld} must be float32 or float64, got {dt} (cast with .astype(jnp.float32))")


def check_no_lists(tree, name):
    """No field of ``tree`` (a State, QuadParams, Gains) a Python list or tuple (TypeError naming it)."""
    for fld, a in vars(tree).items():
        _no_list(a, f"{name}.{fld}")


def check_float_dtypes(tree, name):
    """Every field of ``tree`` (a State, QuadParams) an array of float32 or float64 (before any cast)."""
    _float_dtypes(tree, name)


def validate_state_batch(s: State, name="s0"):
    """Every vehicle of a batched (batch last) State: finite, and R a rotation (where concrete).
    Raises naming the first bad vehicle."""
    _float_dtypes(s, name)
    if not _concrete(s.x, s.v, s.R, s.omega):
        return
    for fld in ("x", "v", "R", "omega") + (() if s.rotor is None else ("rotor",)):
        a = np.asarray(getattr(s, fld))
        bad = ~np.all(np.isfinite(a.reshape(-1, a.shape[-1])), axis=0)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{name}.{fld} of vehicle {i} has non-finite entries ({int(bad.sum())} vehicles bad)")
    R = np.moveaxis(np.asarray(s.R, np.float64), -1, 0)
    tol = rotation_tol(jnp.asarray(s.R).dtype)
    orth = np.linalg.norm(np.swapaxes(R, 1, 2) @ R - np.eye(3), axis=(1, 2))
    det = np.linalg.det(R)
    bad = (orth > tol) | (np.abs(det - 1.0) > tol)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"{name}.R of vehicle {i} is not a rotation matrix: ||R^T R - I|| = {orth[i]:.3g}, "
            f"det R = {det[i]:.6g} (tolerance {tol:.1g}; {int(bad.sum())} vehicles bad)"
        )


def validate_params_batch(p: QuadParams):
    """Every vehicle of batched (batch last) params, vectorized; raises naming the first bad one.
    A Plant: its nominal and actual params and its plant values."""
    if isinstance(p, Plant):
        validate_params_batch(p.nominal)
        if p.actual is not None:
            validate_params_batch(p.actual)
        _plant_values(p)
        return
    _float_dtypes(p, "params")
    if not _concrete(p.m, p.J, p.d, p.c_tf, p.g):
        return
    B = np.shape(p.m)[-1]
    sc = {f: np.broadcast_to(np.asarray(getattr(p, f), np.float64), (B,)) for f in ("m", "d", "c_tf", "g")}
    J = np.moveaxis(np.asarray(p.J, np.float64), -1, 0)
    fin = np.all(np.isfinite(J.reshape(B, -1)), axis=1)
    for v in sc.values():
        fin &= np.isfinite(v)
    sym = np.all(
        np.abs(J - np.swapaxes(J, 1, 2)) <= 1e-6 * np.abs(J).reshape(B, -1).max(axis=1)[:, None, None] + 1e-300,
        axis=(1, 2),
    )
    ev = np.linalg.eigvalsh(
        0.5
        * (np.where(fin[:, None, None], J, np.eye(3)) + np.swapaxes(np.where(fin[:, None, None], J, np.eye(3)), 1, 2))
    )
    checks = [
        ("not finite", ~fin),
        ("m <= 0", ~(sc["m"] > 0)),
        ("g <= 0", ~(sc["g"] > 0)),
        ("d == 0 (mixer of eq. 1 singular)", sc["d"] == 0),
        ("c_tf == 0 (mixer of eq. 1 singular)", sc["c_tf"] == 0),
        ("J not symmetric", fin & ~sym),
        ("J not positive definite", fin & (ev.min(axis=1) <= 0)),
    ]
    for what, bad in checks:
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"params of vehicle {i}: {what} ({int(bad.sum())} of {B} vehicles)")


def _tiny(a):
    """The smallest positive normal number of ``a``'s floating dtype (float64 for an integer
    one).  A gain must be at least this: a subnormal gain is flushed to 0 where the compiled code
    flushes denormals (XLA on GPUs; some XLA:CPU emitters), so "> 0" would depend on the backend."""
    dt = jnp.result_type(a)
    return float(np.finfo(dt if np.issubdtype(np.dtype(dt), np.floating) else np.float64).tiny)


def validate_gains_batch(k: Gains):
    """Every vehicle of batched (batch last) gains: finite and > 0; raises naming the first bad one."""
    for fld in ("kx", "kv", "kR", "kOmega"):
        a = getattr(k, fld)
        if not _concrete(a):
            continue
        v = np.asarray(a)
        ok = np.isfinite(v) & (v >= _tiny(v))
        bad = ~np.all(ok, axis=tuple(range(v.ndim - 1))) if v.ndim > 1 else ~ok
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"gains.{fld} of vehicle {i} must be finite and > 0 (a normal number, >= {_tiny(v):.4g}) "
                f"({int(bad.sum())} vehicles bad)"
            )


def validate_params(p: QuadParams):
    """One vehicle's params: a QuadParams, or a Plant (its nominal and actual QuadParams,
    and its plant values)."""
    if isinstance(p, Plant):
        return validate_plant(p)
    if not isinstance(p, QuadParams):
        raise TypeError(f"params must be a geoquad_jax.QuadParams or a geoquad_jax.Plant, got {type(p).__name__}")
    for fld in ("m", "d", "c_tf", "g"):
        _shape(f"params.{fld}", getattr(p, fld), ())
    _shape("params.J", p.J, (3, 3))
    _float_dtypes(p, "params")
    if not _concrete(p.m, p.J, p.d, p.c_tf, p.g):
        return
    vals = {f: float(np.asarray(getattr(p, f))) for f in ("m", "d", "c_tf", "g")}
    for f, v in vals.items():
        if not np.isfinite(v):
            raise ValueError(f"params.{f} must be finite, got {v}")
    if vals["m"] <= 0:
        raise ValueError(f"params.m (mass) must be > 0, got {vals['m']}")
    if vals["g"] <= 0:
        raise ValueError(f"params.g (gravity, along +e3: e3 points down) must be > 0, got {vals['g']}")
    if vals["d"] == 0 or vals["c_tf"] == 0:
        raise ValueError(
            f"the mixer of eq. (1) is singular (det = 8 c_tf d^2 = {8 * vals['c_tf'] * vals['d'] ** 2:g}): "
            f"need d != 0 and c_tf != 0, got d = {vals['d']}, c_tf = {vals['c_tf']}"
        )
    J = np.asarray(p.J, dtype=np.float64)
    if not np.all(np.isfinite(J)):
        raise ValueError(f"params.J has non-finite entries: {J}")
    if not np.all(np.abs(J - J.T) <= 1e-6 * np.abs(J).max()):  # relative: the rule of input_flags too
        raise ValueError(f"params.J (inertia) must be symmetric, got {J}")
    ev = np.linalg.eigvalsh(0.5 * (J + J.T))
    if ev.min() <= 0:
        raise ValueError(f"params.J (inertia) must be positive definite, eigenvalues {ev}")


#: (field, shape of one vehicle, rule) of a Plant's optional values
_PLANT_VALUES = (
    ("tau", (), "finite and > 0"),
    ("f_min", (), "finite and >= 0"),
    ("force", (3,), "finite"),
    ("moment", (3,), "finite"),
    ("gust", (3,), "finite and >= 0"),
    ("gust_time", (), "finite and > 0"),
    ("noise", (4,), "finite and >= 0"),
    ("seed", (), "a uint32"),
)


def _plant_values(pl):
    """A Plant's optional values, where concrete (any batch axes after the shape of one vehicle)."""
    for fld, _, rule in _PLANT_VALUES:
        a = getattr(pl, fld)
        if a is None or not _concrete(a):
            continue
        _no_list(a, f"params.{fld}")
        v = np.asarray(a)
        if fld == "seed":
            if v.dtype != np.uint32:
                raise TypeError(f"params.seed (the Plant's) must be uint32, got {v.dtype} (plant.sample_seed)")
            continue
        ok = np.isfinite(v)
        if ">" in rule:
            ok &= (v > 0) if "> 0" in rule else (v >= 0)
        if not np.all(ok):
            raise ValueError(f"params.{fld} (the Plant's) must be {rule}, got {v}")


def validate_plant(pl):
    """A single-vehicle Plant: its QuadParams (nominal, actual), the shapes and values of its
    optional parts; gust and noise need the seed (errors name the field)."""
    if not isinstance(pl.nominal, QuadParams):
        raise TypeError(f"params.nominal (a Plant's) must be a QuadParams, got {type(pl.nominal).__name__}")
    validate_params(pl.nominal)
    if pl.actual is not None:
        if not isinstance(pl.actual, QuadParams):
            raise TypeError(f"params.actual (a Plant's) must be a QuadParams or None, got {type(pl.actual).__name__}")
        validate_params(pl.actual)
    for fld, shape, _ in _PLANT_VALUES:
        if getattr(pl, fld) is not None:
            _shape(f"params.{fld}", getattr(pl, fld), shape)
    if (pl.gust is None) != (pl.gust_time is None):
        raise ValueError("params.gust and params.gust_time (a Plant's) go together: give both or neither")
    if (pl.gust is not None or pl.noise is not None) and pl.seed is None:
        raise ValueError("params.gust / params.noise (a Plant's) need params.seed (uint32; plant.sample_seed)")
    _float_dtypes(pl, "params")
    _plant_values(pl)


def validate_gains(k: Gains):
    if not isinstance(k, Gains):
        raise TypeError(f"gains must be a geoquad_jax.Gains, got {type(k).__name__}")
    for fld in ("kx", "kv", "kR", "kOmega"):
        a = getattr(k, fld)
        _no_list(a, f"gains.{fld}")
        s = tuple(np.shape(a))
        if s not in ((), (3,)):
            raise ValueError(f"gains.{fld} must be a scalar or have shape (3,), got {s}")
        if not np.issubdtype(np.dtype(jnp.result_type(a)), np.floating) and not np.issubdtype(
            np.dtype(jnp.result_type(a)), np.integer
        ):
            raise TypeError(f"gains.{fld} must be real, got {jnp.result_type(a)}")
        if _concrete(a):
            v = np.asarray(a)
            if not np.all(np.isfinite(v)) or np.any(v < _tiny(v)):
                raise ValueError(f"gains.{fld} must be finite and > 0 (a normal number, >= {_tiny(v):.4g}), got {v}")


_REAL = "a real number (int, float or a numpy scalar)"


def real_number(name: str, x, why: str = "", kind: str = _REAL) -> float:
    """``x`` as a float if it is one real number: a Python int or float, a numpy integer or
    floating scalar, or a concrete 0-d real array (numpy or JAX).  Anything else is a TypeError
    naming ``name`` (``kind``: what it must be; ``why``: appended): a string (even "0.01": no
    silent conversion), a bool, a complex number, a sequence or an array with more than one
    entry, a traced value."""
    if isinstance(x, (bool, np.bool_, str, bytes)):
        pass
    elif isinstance(x, (int, float, np.integer, np.floating)):
        return float(x)
    elif isinstance(x, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete number, not a traced value{why}")
    else:
        try:
            a = np.asarray(x)
        except Exception:  # noqa: BLE001 (whatever numpy makes of it, it is not a number)
            a = None
        if a is not None and a.shape == () and a.dtype.kind in "iuf":
            return float(a)
    raise TypeError(f"{name} must be {kind}, got {x!r}{why}")


def validate_time(dt, t_final) -> int:
    """Check dt and t_final (real numbers: see :func:`real_number`); return the number of steps."""
    why = " (dt and t_final fix the compiled time grid)"
    dt = real_number("dt", dt, why)
    t_final = real_number("t_final", t_final, why)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if not np.isfinite(t_final) or t_final < dt:
        raise ValueError(f"t_final must be finite and >= dt = {dt}, got {t_final}")
    if t_final / dt > MAX_STEPS:
        raise ValueError(
            f"t_final / dt = {t_final / dt:.3g} steps is more than the {MAX_STEPS} an int32 step counter "
            "allows; use a larger dt or a shorter horizon"
        )
    n = int(round(t_final / dt))
    if abs(n * dt - t_final) > 1e-9 * max(1.0, t_final) + 1e-6 * dt:
        raise ValueError(f"t_final = {t_final} is not a whole number of steps dt = {dt} (t_final/dt = {t_final / dt})")
    return n


def validate_options(integrator: str, save_every: int, n_steps: int, motor_limit):
    """The integrator name, ``save_every`` (a positive divisor of n_steps) and ``motor_limit``
    (None or a real number > 0); returns motor_limit as a float or None."""
    from ._integrators import INTEGRATORS

    if not isinstance(integrator, str):
        raise TypeError(f"integrator must be a string, one of {sorted(INTEGRATORS)}, got {integrator!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {sorted(INTEGRATORS)}")
    if (
        isinstance(save_every, bool)
        or not isinstance(save_every, (int, np.integer))
        or save_every < 1
        or n_steps % save_every
    ):
        raise ValueError(f"save_every must be a positive integer dividing n_steps = {n_steps}, got {save_every!r}")
    if motor_limit is None:
        return None
    motor_limit = real_number("motor_limit", motor_limit, kind=f"None or {_REAL}")
    if not (np.isfinite(motor_limit) and motor_limit > 0):
        raise ValueError(f"motor_limit must be finite and > 0, got {motor_limit}")
    return motor_limit


def input_flags(s: State, p: QuadParams, k: Gains | None = None):
    """Per-sample flags for inputs that are traced (batched), where Python cannot raise:
    FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS (m <= 0, g <= 0, J not SPD, d or c_tf zero, anything
    non-finite), FLAG_BAD_GAINS (a gain not finite and > 0), FLAG_NONFINITE (a non-finite
    initial state: the sample is frozen from the start)."""
    if isinstance(p, Plant):  # the nominal and actual params, and the plant's values
        fl = input_flags(s, p.nominal, k)
        if p.actual is not None:
            fl = fl | input_flags(s, p.actual)
        ok = jnp.asarray(True)
        for fld in ("tau", "f_min", "force", "moment", "gust", "gust_time", "noise"):
            a = getattr(p, fld)
            if a is not None:
                good = jnp.isfinite(a) & (a > 0) if fld in ("tau", "gust_time") else jnp.isfinite(a)
                ok = ok & jnp.all(good)
        return (fl | jnp.where(ok, 0, FLAG_BAD_PARAMS)).astype(jnp.int32)
    dtype = s.x.dtype
    tol = rotation_tol(dtype)
    R = s.R
    orth = _so3.orthogonality_error(R)
    det = _so3.dot(R[:, 0], _so3.cross(R[:, 1], R[:, 2]))
    badR = ~((orth <= tol) & (jnp.abs(det - 1.0) <= tol))
    J = p.J
    sym = jnp.all(jnp.abs(J - J.T) <= 1e-6 * jnp.max(jnp.abs(J)))
    # Sylvester's criterion on the leading minors
    m1 = J[0, 0]
    m2 = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
    m3 = _so3.dot(J[:, 0], _so3.cross(J[:, 1], J[:, 2]))
    spd = sym & (m1 > 0) & (m2 > 0) & (m3 > 0)
    fin = jnp.all(jnp.isfinite(J)) & jnp.isfinite(p.m) & jnp.isfinite(p.d) & jnp.isfinite(p.c_tf) & jnp.isfinite(p.g)
    badp = ~(fin & spd & (p.m > 0) & (p.g > 0) & (p.d != 0) & (p.c_tf != 0))
    fin_s = (
        jnp.all(jnp.isfinite(s.x))
        & jnp.all(jnp.isfinite(s.v))
        & jnp.all(jnp.isfinite(s.omega))
        & jnp.all(jnp.isfinite(R))
    )
    if s.rotor is not None:
        fin_s = fin_s & jnp.all(jnp.isfinite(s.rotor))
    fl = (
        jnp.where(badR, FLAG_BAD_INITIAL_R, 0)
        | jnp.where(badp, FLAG_BAD_PARAMS, 0)
        | jnp.where(fin_s, 0, FLAG_NONFINITE)
    )
    if k is not None:
        okk = jnp.asarray(True)
        for a in (k.kx, k.kv, k.kR, k.kOmega):
            okk = okk & jnp.all(jnp.isfinite(a) & (a >= _tiny(a)))
        fl = fl | jnp.where(okk, 0, FLAG_BAD_GAINS)
    return fl.astype(jnp.int32)


#: trajectories larger than this fraction of the physical memory are refused before anything
#: is allocated (override: the environment variable below, a number of bytes; "inf": no limit)
MAX_OUTPUT_FRACTION = 0.5
MAX_OUTPUT_ENV = "GEOQUAD_MAX_OUTPUT_BYTES"
# per sample and vehicle: t; the State (x, v, R, omega: 18); the ControlOutput (f, M, ex, ev, eR,
# eOmega, Psi, Rc, Omegac, Omegac_dot: 32) -- floats;  flags, mode, segment -- int32
_SAMPLE_FLOATS = 1 + 18 + 32
_SAMPLE_INTS = 3


def max_output_bytes() -> float:
    """The largest trajectory :func:`validate_output_size` accepts, in bytes: ``$GEOQUAD_MAX_OUTPUT_BYTES``
    if set, else MAX_OUTPUT_FRACTION of the physical memory (inf where that is unknown)."""
    env = os.environ.get(MAX_OUTPUT_ENV, "").strip()
    if env:
        try:
            v = float(env)
        except ValueError:
            v = math.nan
        if not v > 0:
            raise ValueError(
                f"{MAX_OUTPUT_ENV}={env!r}: expected a number of bytes > 0 (e.g. 4e10, or inf for no limit)"
            )
        return v
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not a POSIX system
        return math.inf
    return MAX_OUTPUT_FRACTION * phys


def trajectory_bytes(n_samples: int, n_vehicles: int, dtype) -> int:
    """Bytes of a Trajectory of ``n_samples`` samples of ``n_vehicles`` vehicles (float ``dtype``)."""
    per = _SAMPLE_FLOATS * np.dtype(dtype).itemsize + _SAMPLE_INTS * 4
    return int(n_samples) * int(n_vehicles) * per


def validate_output_size(n_samples: int, n_vehicles: int, dtype, where: str):
    """Refuse (ValueError) a trajectory above :func:`max_output_bytes`, naming its size and
    what to change, before anything is allocated."""
    need = trajectory_bytes(n_samples, n_vehicles, dtype)
    limit = max_output_bytes()
    if need > limit:
        raise ValueError(
            f"{where}: the trajectory would hold {n_samples} samples x {n_vehicles} vehicle(s) = {need / 1e9:.3g} GB, "
            f"more than the limit of {limit / 1e9:.3g} GB ({MAX_OUTPUT_FRACTION:g} of the physical memory, or "
            f"${MAX_OUTPUT_ENV}); keep fewer samples (a larger save_every), shorten t_final, or use "
            "simulate_batch(..., outputs='final'), which keeps the end state only"
        )
