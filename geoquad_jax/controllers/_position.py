"""Position controlled flight mode (Section 5): eqs. (17)-(23) with b1c from eq. (36)."""

from __future__ import annotations

from .. import _so3
from .._types import ControlOutput, Gains, PositionRef, QuadParams, State
from ._attitude import attitude_moment
from ._common import e3, finite_flag
from ._computed_attitude import computed_attitude

__all__ = ["position_control"]


def position_control(s: State, ref: PositionRef, p: QuadParams, k: Gains, heading_tol=None) -> ControlOutput:
    """Geometric position tracking controller.

    ex = x - xd (17), ev = v - xd' (18);
    f = (kx ex + kv ev + m g e3 - m xd'') . R e3                                  (19)
    M = -kR eR - kOmega eOmega + Omega x J Omega - J(hat(Omega) R^T Rc Omegac - R^T Rc Omegac')   (20)
    with eR, eOmega of (21) and R_c of (22)-(23), (36).

    Omega_c and its derivative are exact: the force vector A = -kx ex - kv ev - m g e3 + m xd''
    is differentiated along the closed-loop model flow, v' = g e3 - (f/m) R e3 (eq. 3) with
    the thrust f of (19), and v'' = -(f' R e3 + f R hat(Omega) e3)/m with f' from (19) again.
    """
    dtype = s.x.dtype
    E3 = e3(dtype)
    m, g = p.m, p.g
    ex = s.x - ref.xd  # (17)
    ev = s.v - ref.xd_dot  # (18)
    A = -k.kx * ex - k.kv * ev - m * g * E3 + m * ref.xd_ddot  # b3c = -A/||A||, (23)
    b3 = _so3.mv(s.R, E3)  # R e3
    f = -_so3.dot(A, b3)  # (19)

    # derivatives along the closed-loop model flow (eqs. 2-4 with f of (19))
    v_dot = g * E3 - (f / m) * b3  # (3)
    ev_dot = v_dot - ref.xd_ddot
    A_dot = -k.kx * ev - k.kv * ev_dot + m * ref.xd_dddot
    b3_dot = _so3.mv(s.R, _so3.cross(s.omega, E3))  # d/dt R e3 = R hat(Omega) e3, (4)
    f_dot = -(_so3.dot(A_dot, b3) + _so3.dot(A, b3_dot))
    v_ddot = -(f_dot * b3 + f * b3_dot) / m
    ev_ddot = v_ddot - ref.xd_dddot
    A_ddot = -k.kx * ev_dot - k.kv * ev_ddot + m * ref.xd_ddddot

    Rc, Omegac, Omegac_dot, flags = computed_attitude(
        A, A_dot, A_ddot, ref.b1d, ref.b1d_dot, ref.b1d_ddot, s.R, m * g, heading_tol
    )
    M, eR, eOmega = attitude_moment(s.R, s.omega, Rc, Omegac, Omegac_dot, p.J, k.kR, k.kOmega)  # (20)-(21)
    out = ControlOutput(
        f=f,
        M=M,
        ex=ex,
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
