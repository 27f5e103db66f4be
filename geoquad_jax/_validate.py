"""Checks at the API boundary: clear errors for bad input, before anything is traced.

Values that are tracers (inside ``jit``/``vmap``/``grad``) cannot be checked in Python;
for those, ``simulate`` sets per-sample flags instead (FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS,
FLAG_NONFINITE).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _so3
from ._types import FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS, Gains, QuadParams, State

__all__ = ["validate_state", "validate_params", "validate_gains", "validate_time", "validate_options", "rotation_tol",
           "input_flags"]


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
    for fld in ("x", "v", "R", "omega"):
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


def validate_params(p: QuadParams):
    if not isinstance(p, QuadParams):
        raise TypeError(f"params must be a geoquad_jax.QuadParams, got {type(p).__name__}")
    for fld in ("m", "d", "c_tf", "g"):
        _shape(f"params.{fld}", getattr(p, fld), ())
    _shape("params.J", p.J, (3, 3))
    if not _concrete(p.m, p.J, p.d, p.c_tf, p.g):
        return
    vals = {f: float(np.asarray(getattr(p, f))) for f in ("m", "d", "c_tf", "g")}
    for f, v in vals.items():
        if not np.isfinite(v):
            raise ValueError(f"params.{f} must be finite, got {v}")
    if vals["m"] <= 0:
        raise ValueError(f"params.m (mass) must be > 0, got {vals['m']}")
    if vals["d"] == 0 or vals["c_tf"] == 0:
        raise ValueError(
            f"the mixer of eq. (1) is singular (det = 8 c_tf d^2 = {8 * vals['c_tf'] * vals['d'] ** 2:g}): "
            f"need d != 0 and c_tf != 0, got d = {vals['d']}, c_tf = {vals['c_tf']}"
        )
    J = np.asarray(p.J, dtype=np.float64)
    if not np.all(np.isfinite(J)):
        raise ValueError(f"params.J has non-finite entries: {J}")
    if not np.allclose(J, J.T, rtol=1e-6, atol=1e-9 * max(1.0, np.abs(J).max())):
        raise ValueError(f"params.J (inertia) must be symmetric, got {J}")
    ev = np.linalg.eigvalsh(0.5 * (J + J.T))
    if ev.min() <= 0:
        raise ValueError(f"params.J (inertia) must be positive definite, eigenvalues {ev}")


def validate_gains(k: Gains):
    if not isinstance(k, Gains):
        raise TypeError(f"gains must be a geoquad_jax.Gains, got {type(k).__name__}")
    for fld in ("kx", "kv", "kR", "kOmega"):
        a = getattr(k, fld)
        s = tuple(np.shape(a))
        if s not in ((), (3,)):
            raise ValueError(f"gains.{fld} must be a scalar or have shape (3,), got {s}")
        if _concrete(a):
            v = np.asarray(a)
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"gains.{fld} must be finite and > 0, got {v}")


def validate_time(dt, t_final) -> int:
    """Check dt and t_final; return the number of steps."""
    try:
        dt = float(dt)
        t_final = float(t_final)
    except TypeError as err:
        raise TypeError("dt and t_final must be Python numbers (they fix the compiled time grid)") from err
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if not np.isfinite(t_final) or t_final < dt:
        raise ValueError(f"t_final must be finite and >= dt = {dt}, got {t_final}")
    n = int(round(t_final / dt))
    if abs(n * dt - t_final) > 1e-9 * max(1.0, t_final) + 1e-6 * dt:
        raise ValueError(f"t_final = {t_final} is not a whole number of steps dt = {dt} (t_final/dt = {t_final / dt})")
    return n


def validate_options(integrator: str, save_every: int, n_steps: int, motor_limit):
    """The integrator name, ``save_every`` (a positive divisor of n_steps) and ``motor_limit``
    (None or > 0); returns motor_limit as a float or None."""
    from ._integrators import INTEGRATORS

    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {sorted(INTEGRATORS)}")
    if isinstance(save_every, bool) or not isinstance(save_every, int) or save_every < 1 or n_steps % save_every:
        raise ValueError(f"save_every must be a positive integer dividing n_steps = {n_steps}, got {save_every!r}")
    if motor_limit is None:
        return None
    try:
        motor_limit = float(motor_limit)
    except (TypeError, ValueError) as err:
        raise TypeError(f"motor_limit must be a number or None, got {motor_limit!r}") from err
    if not (np.isfinite(motor_limit) and motor_limit > 0):
        raise ValueError(f"motor_limit must be finite and > 0, got {motor_limit}")
    return motor_limit


def input_flags(s: State, p: QuadParams):
    """Per-sample flags for inputs that are traced (batched), where Python cannot raise."""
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
    badp = ~(spd & (p.m > 0) & (p.d != 0) & (p.c_tf != 0))
    return (jnp.where(badR, FLAG_BAD_INITIAL_R, 0) | jnp.where(badp, FLAG_BAD_PARAMS, 0)).astype(jnp.int32)
