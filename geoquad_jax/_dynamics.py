"""Quadrotor dynamics on SE(3), eqs. (2)-(5), and the rotor mixer, eq. (1)."""

from __future__ import annotations

import jax.numpy as jnp

from . import _so3
from ._types import QuadParams, State, _pytree

__all__ = [
    "StateDot",
    "dynamics",
    "mixer_matrix",
    "wrench_from_thrusts",
    "thrusts_from_wrench",
    "saturate_wrench",
    "prioritized_thrusts",
    "rotor_commands",
    "MIXERS",
]

#: the rotor mixers: "clip" clips each rotor thrust of eq. (1) (today's); "prioritized" keeps the
#: roll/pitch moments first, then the yaw moment, and gives up collective thrust
#: (:func:`prioritized_thrusts`)
MIXERS = ("clip", "prioritized")


@_pytree
class StateDot:
    """Time derivative of a State, with the attitude part left-trivialized:
    ``dR/dt = R hat(Omega)`` is carried as ``Omega`` (eq. 4)."""

    x_dot: object
    v_dot: object
    Omega: object
    omega_dot: object
    rotor_dot: object = None  # (4,) with rotor dynamics (State.rotor), else None


def dynamics(s: State, f, M, p: QuadParams, force=None, moment=None) -> StateDot:
    """Equations of motion (2)-(5):

    x' = v (2);  m v' = m g e3 - f R e3 (3);  R' = R hat(Omega) (4);
    J Omega' + Omega x J Omega = M (5).

    ``force`` (3,) (inertial frame) and ``moment`` (3,) (body frame), when given, are
    disturbances added to the right-hand sides of (3) and (5):
    m v' = m g e3 - f R e3 + force,  J Omega' + Omega x J Omega = M + moment.
    """
    e3 = jnp.asarray((0.0, 0.0, 1.0), s.x.dtype)
    v_dot = p.g * e3 - (f / p.m) * s.R[:, 2]
    if force is not None:
        v_dot = v_dot + force / p.m
    if moment is not None:
        M = M + moment
    JO = _so3.mv(p.J, s.omega)
    omega_dot = _solve3(p.J, M - _so3.cross(s.omega, JO))
    return StateDot(x_dot=s.v, v_dot=v_dot, Omega=s.omega, omega_dot=omega_dot)


def _solve3(J, b):
    """Solve ``J y = b`` for a 3x3 ``J`` by the adjugate (element-wise, batch friendly)."""
    c0 = _so3.cross(J[:, 1], J[:, 2])
    c1 = _so3.cross(J[:, 2], J[:, 0])
    c2 = _so3.cross(J[:, 0], J[:, 1])
    det = _so3.dot(J[:, 0], c0)
    return jnp.stack([_so3.dot(c0, b), _so3.dot(c1, b), _so3.dot(c2, b)]) / det


def mixer_matrix(p: QuadParams):
    """The 4x4 matrix of eq. (1): ``[f, M1, M2, M3] = mixer @ [f1, f2, f3, f4]``.

    Its determinant is ``8 c_tf d^2``; invertible iff d != 0 and c_tf != 0.
    """
    d, c = p.d, p.c_tf
    one = jnp.ones_like(d)
    z = jnp.zeros_like(d)
    return jnp.stack(
        [
            jnp.stack([one, one, one, one]),
            jnp.stack([z, -d, z, d]),
            jnp.stack([d, z, -d, z]),
            jnp.stack([-c, c, -c, c]),
        ]
    )


def wrench_from_thrusts(fi, p: QuadParams):
    """Eq. (1): rotor thrusts ``(4,)`` -> total thrust ``f`` and moment ``M (3,)``."""
    w = jnp.sum(mixer_matrix(p) * fi[None, :], axis=1)
    return w[0], w[1:]


def thrusts_from_wrench(f, M, p: QuadParams):
    """Eq. (1) inverted in closed form: ``(f, M) -> (f1, f2, f3, f4)``."""
    d, c = p.d, p.c_tf
    M1, M2, M3 = M[0], M[1], M[2]
    f1 = f / 4 + M2 / (2 * d) - M3 / (4 * c)
    f2 = f / 4 - M1 / (2 * d) + M3 / (4 * c)
    f3 = f / 4 - M2 / (2 * d) - M3 / (4 * c)
    f4 = f / 4 + M1 / (2 * d) + M3 / (4 * c)
    return jnp.stack([f1, f2, f3, f4])


def saturate_wrench(f, M, p: QuadParams, f_max, f_min=0.0):
    """Rotor saturation through the mixer: clip each ``f_i`` of eq. (1) to ``[f_min, f_max]``
    and map back.  Returns ``(f, M, saturated)``."""
    fi = thrusts_from_wrench(f, M, p)
    fc = jnp.clip(fi, f_min, f_max)
    f2, M2 = wrench_from_thrusts(fc, p)
    return f2, M2, jnp.any(fc != fi)


def prioritized_thrusts(f, M, p: QuadParams, f_min, f_max):
    """Rotor thrusts within ``[f_min, f_max]`` that keep the moments of the wrench ``(f, M)``
    with priorities: roll/pitch (M1, M2) first, then yaw (M3), then the collective thrust f.

    Eq. (1) splits the rotors into two pairs: (1, 3) carries the pitch moment,
    ``f_1,3 = T13 +- a`` with ``a = M2 / (2d)``, and (2, 4) the roll moment,
    ``f_4,2 = T24 +- b`` with ``b = M1 / (2d)``; the yaw moment shifts the pair means,
    ``T13 = f/4 - y``, ``T24 = f/4 + y`` with ``y = M3 / (4 c_tf)``.  With ``h = (f_max -
    f_min) / 2``:

    1. roll/pitch: if ``max(|a|, |b|) > h``, (a, b) are scaled by one factor so that it is
       ``h`` (the direction of (M1, M2) kept); otherwise they are kept exactly;
    2. yaw: a pair mean must lie in ``[f_min + |a|, f_max - |a|]`` (resp. ``|b|``); y is
       clipped to the range of half-differences of the two pair means that allows (which
       holds 0, so step 1 stays feasible);
    3. collective: ``f/4`` is clipped to the interval of pair-mean averages that both pairs
       allow with this y (never empty after step 2), i.e. the thrust nearest to the demand.

    Every rotor then lies in ``[f_min, f_max]``; (M1, M2) are exact unless step 1 scaled
    them, M3 unless step 2 clipped it.  (Where no rotor of eq. (1) is out of range it equals
    :func:`thrusts_from_wrench`: :func:`rotor_commands` returns that one then.)  ``f_max``
    may be inf (only a lower limit)."""
    d, c = p.d, p.c_tf
    a = M[1] / (2 * d)
    b = M[0] / (2 * d)
    y = M[2] / (4 * c)
    h = (f_max - f_min) / 2
    big = jnp.maximum(jnp.abs(a), jnp.abs(b))
    over = big > h
    scale = jnp.where(over, jnp.where(over, h, 1.0) / jnp.where(over, big, 1.0), 1.0)  # (double where)
    a, b = scale * a, scale * b
    lo13, hi13 = f_min + jnp.abs(a), f_max - jnp.abs(a)
    lo24, hi24 = f_min + jnp.abs(b), f_max - jnp.abs(b)
    y = jnp.clip(y, (lo24 - hi13) / 2, (hi24 - lo13) / 2)
    q = jnp.clip(f / 4, jnp.maximum(lo13 + y, lo24 - y), jnp.minimum(hi13 + y, hi24 - y))
    t13, t24 = q - y, q + y
    return jnp.clip(jnp.stack([t13 + a, t24 - b, t13 - a, t24 + b]), f_min, f_max)


def rotor_commands(f, M, p: QuadParams, f_max=None, f_min=None, mixer: str = "clip"):
    """The rotor thrusts ``(4,)`` that realize the wrench ``(f, M)`` by eq. (1) within the
    rotor limits ``[f_min, f_max]`` (None: 0, resp. no upper limit), and whether a limit
    acted.  ``mixer``: "clip" (each rotor clipped, as :func:`saturate_wrench`) or
    "prioritized" (:func:`prioritized_thrusts` where a rotor is out of range, else eq. 1)."""
    fi = thrusts_from_wrench(f, M, p)
    if f_max is None and f_min is None:
        return fi, jnp.asarray(False)
    lo = 0.0 if f_min is None else f_min
    if mixer == "clip":
        fc = jnp.clip(fi, lo, f_max)
    elif mixer == "prioritized":
        hi = jnp.inf if f_max is None else f_max
        out = jnp.any(fi < lo) | jnp.any(fi > hi)
        fc = jnp.where(out, prioritized_thrusts(f, M, p, lo, hi), fi)
    else:
        raise ValueError(f"unknown mixer {mixer!r}; choose one of {MIXERS}")
    return fc, jnp.any(fc != fi)
