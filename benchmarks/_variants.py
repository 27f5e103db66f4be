"""Benchmark-only controller variants.  NOT part of the library and never its default.

``PositionCommandNoFF``: position mode with the feed-forward DROPPED (Omega_c = dOmega_c = 0
in the moment of eq. (20)), as RotorPy, the Crazyflie firmware and Aerial Gym do.  This is a
different controller (with the paper's gains it can diverge; DESIGN.md), measured only to
show what the exact Omega_c / dOmega_c of eqs. (22)-(23), (36) cost.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import geoquad_jax as gq
from geoquad_jax import _so3
from geoquad_jax._commands import _cast
from geoquad_jax.controllers import attitude_moment, rc_from_force
from geoquad_jax.controllers._common import e3, finite_flag


class PositionCommandNoFF(gq.PositionCommand):
    """PositionCommand whose controller drops Omega_c and dOmega_c (eq. 20 with both zero)."""

    def control(self, s, t, p, k):
        ref = _cast(self.sample(t), s.x.dtype)
        E3 = e3(s.x.dtype)
        ex = s.x - ref.xd  # (17)
        ev = s.v - ref.xd_dot  # (18)
        A = -k.kx * ex - k.kv * ev - p.m * p.g * E3 + p.m * ref.xd_ddot  # (23)
        f = -_so3.dot(A, _so3.mv(s.R, E3))  # (19)
        Rc = rc_from_force(A, ref.b1d)  # (22)-(23), (36)
        z = jnp.zeros(3, s.x.dtype)
        M, eR, eOmega = attitude_moment(s.R, s.omega, Rc, z, z, p.J, k.kR, k.kOmega)  # (20), no feed-forward
        out = gq.ControlOutput(f=f, M=M, ex=ex, ev=ev, eR=eR, eOmega=eOmega, Psi=_so3.psi(s.R, Rc), Rc=Rc,
                               Omegac=z, Omegac_dot=z, flags=jnp.zeros((), jnp.int32))
        return finite_flag(out)


jax.tree_util.register_dataclass(PositionCommandNoFF, data_fields=["params"], meta_fields=["xd", "b1d", "heading_tol"])


def maneuver(mode: str, feedforward: bool = True):
    """A one-segment maneuver per flight mode for throughput runs (smooth commands, so every
    derivative the exact feed-forward needs is non-trivial)."""
    xd = lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), -1.0 + 0.0 * t])  # noqa: E731
    if mode == "position":
        cls = gq.PositionCommand if feedforward else PositionCommandNoFF
        return gq.Maneuver([gq.Segment(0.0, cls(xd=xd))], name=f"position{'' if feedforward else '-noff'}")
    if feedforward is False:
        raise ValueError("the dropped feed-forward variant exists for position mode only")
    if mode == "velocity":
        vd = lambda t: jnp.stack([-jnp.sin(t), jnp.cos(t), 0.0 * t])  # noqa: E731
        return gq.Maneuver([gq.Segment(0.0, gq.VelocityCommand(vd=vd))], name="velocity")
    if mode == "attitude":
        Rd = lambda t: _so3.exp(jnp.stack([0.3 * jnp.sin(t), 0.2 * t, 0.0 * t]))  # noqa: E731
        return gq.Maneuver([gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd, thrust="projected", x3d=-1.0))],
                           name="attitude")
    if mode == "hover":
        return gq.maneuvers.hover((0.0, 0.0, -1.0))
    raise ValueError(f"unknown mode {mode!r}")
