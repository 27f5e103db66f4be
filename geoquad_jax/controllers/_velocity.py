"""Velocity controlled flight mode (Section 6): eqs. (37)-(42) with b1c from eq. (52)."""

from __future__ import annotations

import jax.numpy as jnp

from .. import _so3
from .._types import ControlOutput, Gains, QuadParams, State, VelocityRef
from ._attitude import attitude_moment
from ._common import e3, finite_flag
from ._computed_attitude import computed_attitude

__all__ = ["velocity_control"]


def velocity_control(s: State, ref: VelocityRef, p: QuadParams, k: Gains, heading_tol=None) -> ControlOutput:
    """Geometric velocity tracking controller.

    ev = v - vd (37);  f = (kv ev + m g e3 - m vd') . R e3 (38);  M of (39) with eR, eOmega of
    (40) and R_c of (41)-(42), (52).  Omega_c, Omega_c' are exact derivatives along the
    closed-loop model flow (as in position mode, with A = -kv ev - m g e3 + m vd').
    ``ex`` is reported as zeros (position is not tracked in this mode).
    """
    dtype = s.x.dtype
    E3 = e3(dtype)
    m, g = p.m, p.g
    ev = s.v - ref.vd  # (37)
    A = -k.kv * ev - m * g * E3 + m * ref.vd_dot  # b3c = -A/||A||, (42)
    b3 = _so3.mv(s.R, E3)
    f = -_so3.dot(A, b3)  # (38)

    v_dot = g * E3 - (f / m) * b3  # (3)
    ev_dot = v_dot - ref.vd_dot
    A_dot = -k.kv * ev_dot + m * ref.vd_ddot
    b3_dot = _so3.mv(s.R, _so3.cross(s.omega, E3))
    f_dot = -(_so3.dot(A_dot, b3) + _so3.dot(A, b3_dot))
    v_ddot = -(f_dot * b3 + f * b3_dot) / m
    ev_ddot = v_ddot - ref.vd_ddot
    A_ddot = -k.kv * ev_ddot + m * ref.vd_dddot

    Rc, Omegac, Omegac_dot, flags = computed_attitude(
        A, A_dot, A_ddot, ref.b1d, ref.b1d_dot, ref.b1d_ddot, s.R, m * g, heading_tol
    )
    M, eR, eOmega = attitude_moment(s.R, s.omega, Rc, Omegac, Omegac_dot, p.J, k.kR, k.kOmega)  # (39)-(40)
    out = ControlOutput(
        f=f,
        M=M,
        ex=jnp.zeros(3, dtype),
        ev=ev,
        eR=eR,
        eOmega=eOmega,
        Psi=_so3.psi(s.R, Rc),
        Rc=Rc,
        Omegac=Omegac,
        Omegac_dot=Omegac_dot,
        flags=flags,
    )
    return finite_flag(out)
