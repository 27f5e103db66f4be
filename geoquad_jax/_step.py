"""The one-step map: command -> reference sample -> controller -> (rotor saturation through
the mixer, eq. 1) -> dynamics eqs. (2)-(5) -> one integrator step, with the controller
re-evaluated at every stage and ``lax.switch`` on the maneuver segment.  Single vehicle."""

from __future__ import annotations

import jax.numpy as jnp

from ._dynamics import dynamics, saturate_wrench
from ._integrators import INTEGRATORS
from ._maneuver import Maneuver, as_maneuver
from ._plant import Plant, initial_rotors, measured_state, plant_dynamics, plant_wrench
from ._types import FLAG_MOTOR_SATURATED, FLAG_NONFINITE, Gains, QuadParams, State

__all__ = ["make_step", "closed_loop", "applied_control"]


def _applied(out, f, M, sat):
    """``out`` with the applied wrench (f, M), FLAG_MOTOR_SATURATED where a rotor limit acted
    and FLAG_NONFINITE where the mixer made the wrench non-finite."""
    bad = ~(jnp.isfinite(f) & jnp.all(jnp.isfinite(M)))
    fl = out.flags | jnp.where(sat, FLAG_MOTOR_SATURATED, 0) | jnp.where(bad, FLAG_NONFINITE, 0)
    return out.replace(f=f, M=M, flags=fl.astype(jnp.int32))


def _control(maneuver, s, t, idx, p, k, motor_limit, n):
    """(ControlOutput with the applied wrench, the rotor commands or None)."""
    if isinstance(p, Plant):
        out = maneuver.control(measured_state(s, p, n), t, idx, p.nominal, k)
        f, M, sat, f_cmd = plant_wrench(out, s, p, motor_limit)
        if f_cmd is None:  # no rotor-level part: the controller's wrench is applied as is
            return out, None
        return _applied(out, f, M, sat), f_cmd
    out = maneuver.control(s, t, idx, p, k)
    if motor_limit is None:
        return out, None
    f, M, sat = saturate_wrench(out.f, out.M, p, motor_limit)
    return _applied(out, f, M, sat), None


def applied_control(maneuver: Maneuver, s: State, t, idx, p: QuadParams, k: Gains, motor_limit=None, n=0):
    """The ControlOutput of segment ``idx`` at (s, t) with the wrench actually applied: with
    ``motor_limit``, each rotor thrust of eq. (1) clipped to ``[0, motor_limit]`` (f and M
    then hold the clipped wrench, FLAG_MOTOR_SATURATED marks a clip, and FLAG_NONFINITE a
    wrench that the mixer made non-finite).  ``p`` may be a :class:`~geoquad_jax.Plant`
    (then f, M are the wrench the plant applies; ``n``: the step, for its sensor noise)."""
    return _control(maneuver, s, t, idx, p, k, motor_limit, n)[0]


def closed_loop(maneuver: Maneuver, p: QuadParams, k: Gains, idx, motor_limit=None, n=0):
    """The closed-loop vector field ``F(state, t) -> (StateDot, ControlOutput)`` of segment ``idx``.

    With ``motor_limit``, each rotor thrust of eq. (1) is clipped to ``[0, motor_limit]``; the
    ControlOutput then carries the applied (clipped) f and M, and FLAG_MOTOR_SATURATED where a
    rotor was clipped (the commanded wrench is the controller's: ``maneuver.control``).
    ``p`` may be a :class:`~geoquad_jax.Plant` (``_plant.py``: mismatch, rotor dynamics,
    mixer, disturbances; sensor noise of step ``n``, held over the step's stages)."""

    def F(s, t):
        out, f_cmd = _control(maneuver, s, t, idx, p, k, motor_limit, n)
        if isinstance(p, Plant):
            return plant_dynamics(s, t, out.f, out.M, f_cmd, p), out
        return dynamics(s, out.f, out.M, p), out

    return F


class _Step:
    """``step(state, n, p, k) -> (next_state, out, segment, mode)``: one step from t = n dt;
    ``out`` is the ControlOutput at the start of the step.  ``step.sample(state, n, p, k)
    -> (out, segment, mode)``: the control at sample n without stepping, in the segment of
    the step that ends there (the last sample of a rollout)."""

    def __init__(self, maneuver, dt, integrator, motor_limit):
        self.maneuver, self.dt, self.motor_limit = maneuver, dt, motor_limit
        self.method = INTEGRATORS[integrator]

    def _t(self, n, dtype):
        return jnp.asarray(n, dtype) * jnp.asarray(self.dt, dtype)

    def __call__(self, s: State, n, p: QuadParams, k: Gains):
        m = self.maneuver
        idx = m.segment_index(n, self.dt)
        F = closed_loop(m, p, k, idx, self.motor_limit, n)
        s_next, out = self.method(F, s, self._t(n, s.x.dtype), jnp.asarray(self.dt, s.x.dtype))
        return s_next, out, idx, m.mode_at(idx)

    def sample(self, s: State, n, p: QuadParams, k: Gains):
        m = self.maneuver
        s = initial_rotors(s, p, self.motor_limit)  # (a Plant with a rotor lag, from a state without rotors)
        idx = m.segment_index(jnp.maximum(jnp.asarray(n, jnp.int32) - 1, 0), self.dt)
        out = applied_control(m, s, self._t(n, s.x.dtype), idx, p, k, self.motor_limit, n)
        return out, idx, m.mode_at(idx)


def make_step(maneuver, dt: float, integrator: str = "rk4", motor_limit: float | None = None):
    """The pure one-step map ``step(state, n, p, k) -> (next_state, out, segment, mode)`` that
    every rollout scans (``n``: the integer step index, t = n dt; ``out``: the ControlOutput at
    the start of the step).  ``maneuver``: a Maneuver, Segment or command."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {sorted(INTEGRATORS)}")
    return _Step(as_maneuver(maneuver), dt, integrator, motor_limit)
