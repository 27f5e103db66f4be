"""Integrators for the closed loop: one function per method, and INTEGRATORS.

Each takes a closed-loop vector field ``F(state, t) -> (StateDot, ControlOutput)`` and
returns ``(next_state, output_at_step_start)``.  The control is re-evaluated at every
stage (it is part of the vector field).

* ``rk4``   — classic 4th-order Runge-Kutta on (x, v, R, Omega) with R in R^{3x3}
  (dR/dt = R hat(Omega), eq. 4), then R projected back to SO(3) by one Newton-Schulz
  polar step (error e -> O(e^2); the method stays 4th order).
* ``rkmk4`` — Runge-Kutta-Munthe-Kaas, 4th order: R_{n+1} = R_n exp(theta) with theta from
  classic RK4 on theta' = dexp^{-1}_{-theta}(Omega) (truncated after the 1/12 term, enough
  for order 4).  R stays on SO(3) to rounding, with no projection.
* ``euler`` — explicit Euler with the exact exponential for R (a 1st-order Lie-Euler
  step, for tests and comparisons).
"""

from __future__ import annotations

from collections.abc import Callable

from . import _so3
from ._types import State

__all__ = ["rk4", "rkmk4", "lie_euler", "INTEGRATORS"]


def _lin(s: State, h, d, R=None):
    """s + h * d for the Euclidean parts; R given separately."""
    return State(
        x=s.x + h * d.x_dot,
        v=s.v + h * d.v_dot,
        R=s.R if R is None else R,
        omega=s.omega + h * d.omega_dot,
        rotor=_rotor(s, h, d),
    )


def _rotor(s: State, h, d):
    """The rotor thrusts (State.rotor) + h * d.rotor_dot; None without rotor dynamics, and
    held where the vector field gives them no derivative."""
    if s.rotor is None or d.rotor_dot is None:
        return s.rotor
    return s.rotor + h * d.rotor_dot


def _rk4_rotor(s: State, w, k1, k2, k3, k4):
    """The RK4 combination of the rotor derivatives (see :func:`_rotor`)."""
    if s.rotor is None or k1.rotor_dot is None:
        return s.rotor
    return s.rotor + w * (k1.rotor_dot + 2 * k2.rotor_dot + 2 * k3.rotor_dot + k4.rotor_dot)


def rk4(F: Callable, s: State, t, dt):
    """Classic RK4 + projection of R to SO(3). See module docstring."""
    h = dt

    def Rdot(st, d):
        return _so3.mhat(st.R, d.Omega)

    k1, out = F(s, t)
    s2 = _lin(s, h / 2, k1, s.R + (h / 2) * Rdot(s, k1))
    k2, _ = F(s2, t + h / 2)
    s3 = _lin(s, h / 2, k2, s.R + (h / 2) * Rdot(s2, k2))
    k3, _ = F(s3, t + h / 2)
    s4 = _lin(s, h, k3, s.R + h * Rdot(s3, k3))
    k4, _ = F(s4, t + h)
    w = h / 6
    x = s.x + w * (k1.x_dot + 2 * k2.x_dot + 2 * k3.x_dot + k4.x_dot)
    v = s.v + w * (k1.v_dot + 2 * k2.v_dot + 2 * k3.v_dot + k4.v_dot)
    om = s.omega + w * (k1.omega_dot + 2 * k2.omega_dot + 2 * k3.omega_dot + k4.omega_dot)
    R = s.R + w * (Rdot(s, k1) + 2 * Rdot(s2, k2) + 2 * Rdot(s3, k3) + Rdot(s4, k4))
    return State(x=x, v=v, R=_so3.project_to_so3(R), omega=om, rotor=_rk4_rotor(s, w, k1, k2, k3, k4)), out


def _dexpinv_neg(theta, Omega):
    """theta' = dexp^{-1}_{-theta}(Omega) = Omega + theta x Omega / 2 + theta x (theta x Omega) / 12 + O(|theta|^4)."""
    c = _so3.cross(theta, Omega)
    return Omega + 0.5 * c + _so3.cross(theta, c) / 12.0


def rkmk4(F: Callable, s: State, t, dt):
    """Runge-Kutta-Munthe-Kaas (order 4) on SO(3) x R^9. See module docstring."""
    h = dt
    R0 = s.R

    k1, out = F(s, t)
    th1 = k1.Omega  # dexpinv at theta = 0
    theta2 = (h / 2) * th1
    s2 = _lin(s, h / 2, k1, _so3.mm(R0, _so3.exp(theta2)))
    k2, _ = F(s2, t + h / 2)
    th2 = _dexpinv_neg(theta2, k2.Omega)
    theta3 = (h / 2) * th2
    s3 = _lin(s, h / 2, k2, _so3.mm(R0, _so3.exp(theta3)))
    k3, _ = F(s3, t + h / 2)
    th3 = _dexpinv_neg(theta3, k3.Omega)
    theta4 = h * th3
    s4 = _lin(s, h, k3, _so3.mm(R0, _so3.exp(theta4)))
    k4, _ = F(s4, t + h)
    th4 = _dexpinv_neg(theta4, k4.Omega)
    w = h / 6
    theta = w * (th1 + 2 * th2 + 2 * th3 + th4)
    x = s.x + w * (k1.x_dot + 2 * k2.x_dot + 2 * k3.x_dot + k4.x_dot)
    v = s.v + w * (k1.v_dot + 2 * k2.v_dot + 2 * k3.v_dot + k4.v_dot)
    om = s.omega + w * (k1.omega_dot + 2 * k2.omega_dot + 2 * k3.omega_dot + k4.omega_dot)
    return State(x=x, v=v, R=_so3.mm(R0, _so3.exp(theta)), omega=om, rotor=_rk4_rotor(s, w, k1, k2, k3, k4)), out


def lie_euler(F: Callable, s: State, t, dt):
    """Explicit Euler with R_{n+1} = R_n exp(dt Omega_n) (first order)."""
    k1, out = F(s, t)
    return _lin(s, dt, k1, _so3.mm(s.R, _so3.exp(dt * k1.Omega))), out


INTEGRATORS = {"rk4": rk4, "rkmk4": rkmk4, "euler": lie_euler}
