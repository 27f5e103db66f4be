"""Commands: differentiable functions of time, and their Taylor-mode derivatives.

A command holds plain Python callables of time (``t -> array``).  Sampling a command at
``t`` evaluates the callable and its derivatives to the order its controller needs by
Taylor-mode automatic differentiation (``jax.experimental.jet``), so users never write a
derivative by hand: position mode needs x_d to the 4th derivative, velocity mode v_d to
the 3rd, attitude mode R_d to the 2nd (Omega_d and its derivative).

A command may carry ``params`` (any pytree of arrays); its callables are then called as
``fn(t, params)``.  ``params`` is a data leaf: it can be vmapped or differentiated.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.experimental.jet import jet

from . import _so3
from ._types import AttitudeRef, ControlOutput, Gains, PositionRef, QuadParams, State, VelocityRef, _pytree
from .controllers import AttitudeThrust, attitude_control, position_control, velocity_control
from .controllers._attitude import as_thrust

__all__ = [
    "PositionCommand",
    "VelocityCommand",
    "AttitudeCommand",
    "taylor",
    "Constant",
    "MODE_ATTITUDE",
    "MODE_POSITION",
    "MODE_VELOCITY",
    "MODE_NAMES",
]

MODE_ATTITUDE, MODE_POSITION, MODE_VELOCITY = 0, 1, 2
MODE_NAMES = ("attitude", "position", "velocity")


def taylor(fn: Callable, t, order: int):
    """``[fn(t), fn'(t), ..., fn^(order)(t)]`` by Taylor-mode AD (``jet``).

    Falls back to nested ``jax.jvp`` if ``fn`` uses a primitive that ``jet`` lacks.
    """
    t = jnp.asarray(t)
    if order == 0:
        return [fn(t)]
    series = [jnp.ones_like(t)] + [jnp.zeros_like(t)] * (order - 1)
    try:
        y, ys = jet(fn, (t,), (series,))
        return [y] + list(ys)
    except NotImplementedError:  # pragma: no cover - depends on the user's function
        out = []
        g = fn
        for _ in range(order + 1):
            out.append(g(t))
            g = _deriv(g)
        return out


def _deriv(g):
    return lambda t: jax.jvp(g, (t,), (jnp.ones_like(t),))[1]


class Constant:
    """A constant command value (hashable by value, so equal commands share a compilation)."""

    def __init__(self, value):
        a = jnp.asarray(value, float)
        self.shape = tuple(a.shape)
        self.value = tuple(float(v) for v in a.reshape(-1).tolist())

    def __call__(self, t, *_):
        return jnp.reshape(jnp.asarray(self.value, jnp.result_type(t)), self.shape) + 0.0 * t

    def __eq__(self, other):
        return isinstance(other, Constant) and (other.shape, other.value) == (self.shape, self.value)

    def __hash__(self):
        return hash(("Constant", self.shape, self.value))

    def __repr__(self):
        return f"Constant({self.value if self.shape else self.value[0]})"


def _fn(name, fn):
    """A callable of t, or a constant (number/sequence/array) turned into :class:`Constant`."""
    if callable(fn):
        return fn
    try:
        return Constant(fn)
    except Exception as err:  # noqa: BLE001
        raise TypeError(f"{name} must be a callable of time t -> array or a constant array, got {fn!r}") from err


def _const(value):
    return Constant(value)


def _bind(fn, params):
    if params is None:
        return lambda t: jnp.asarray(fn(t))
    return lambda t: jnp.asarray(fn(t, params))


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


def _check_tol(tol):
    if tol is not None and not (0 < float(tol) < 1):
        raise ValueError(f"heading_tol must be in (0, 1) (a sine), got {tol}")


def _set_fn(obj, name):
    object.__setattr__(obj, name, _fn(name, getattr(obj, name)))


@_pytree(meta=("xd", "b1d", "heading_tol"))
class PositionCommand:
    """Position mode command (Section 5): ``xd(t) -> (3,)``, ``b1d(t) -> (3,)`` (default e1).

    Sampled with derivatives: x_d to the 4th, b1d to the 2nd.  ``heading_tol``: below this
    sine of the angle between b1d and b3c, Proj[b1d] (eq. 36) counts as degenerate and the
    flagged fallback of :func:`~geoquad_jax.computed_attitude` is used (default sqrt(eps)).
    """

    xd: Callable
    b1d: Callable = field(default_factory=lambda: _const((1.0, 0.0, 0.0)))
    params: Any = None
    heading_tol: float | None = None
    mode = MODE_POSITION

    def __post_init__(self):
        _set_fn(self, "xd")
        _set_fn(self, "b1d")
        _check_tol(self.heading_tol)

    def sample(self, t) -> PositionRef:
        x = taylor(_bind(self.xd, self.params), t, 4)
        b = taylor(_bind(self.b1d, self.params), t, 2)
        return PositionRef(
            xd=x[0], xd_dot=x[1], xd_ddot=x[2], xd_dddot=x[3], xd_ddddot=x[4], b1d=b[0], b1d_dot=b[1], b1d_ddot=b[2]
        )

    def control(self, s: State, t, p: QuadParams, k: Gains) -> ControlOutput:
        return position_control(s, _cast(self.sample(t), s.x.dtype), p, k, self.heading_tol)


@_pytree(meta=("vd", "b1d", "heading_tol"))
class VelocityCommand:
    """Velocity mode command (Section 6): ``vd(t) -> (3,)``, ``b1d(t) -> (3,)`` (default e1).

    ``heading_tol`` as for :class:`PositionCommand` (eq. 52)."""

    vd: Callable
    b1d: Callable = field(default_factory=lambda: _const((1.0, 0.0, 0.0)))
    params: Any = None
    heading_tol: float | None = None
    mode = MODE_VELOCITY

    def __post_init__(self):
        _set_fn(self, "vd")
        _set_fn(self, "b1d")
        _check_tol(self.heading_tol)

    def sample(self, t) -> VelocityRef:
        v = taylor(_bind(self.vd, self.params), t, 3)
        b = taylor(_bind(self.b1d, self.params), t, 2)
        return VelocityRef(vd=v[0], vd_dot=v[1], vd_ddot=v[2], vd_dddot=v[3], b1d=b[0], b1d_dot=b[1], b1d_ddot=b[2])

    def control(self, s: State, t, p: QuadParams, k: Gains) -> ControlOutput:
        return velocity_control(s, _cast(self.sample(t), s.x.dtype), p, k, self.heading_tol)


@_pytree(meta=("Rd", "thrust", "x3d"))
class AttitudeCommand:
    """Attitude mode command (Section 4): ``Rd(t) -> (3, 3)`` and a thrust law.

    thrust: an :class:`AttitudeThrust`, one of ``"eq15"`` (Prop. 2, guarded), ``"projected"``,
    ``"hover"``, or a number (constant thrust).  ``x3d``: the altitude command for the
    altitude laws, a number or a callable of t (required by ``"eq15"`` and ``"projected"``).
    Omega_d = (R_d^T R_d')^vee and its derivative come from Taylor-mode AD of ``Rd``.
    """

    Rd: Callable
    thrust: Any = "eq15"
    x3d: Any = None
    params: Any = None
    mode = MODE_ATTITUDE

    def __post_init__(self):
        _set_fn(self, "Rd")
        th = as_thrust(self.thrust)
        object.__setattr__(self, "thrust", th)
        if th.needs_altitude and self.x3d is None:
            raise ValueError(f"AttitudeCommand with thrust {th.kind!r} needs an altitude command x3d= (number or callable)")
        if self.x3d is not None:
            _set_fn(self, "x3d")

    def sample(self, t) -> AttitudeRef:
        Rs = taylor(_bind(self.Rd, self.params), t, 2)
        Rd, Rd_dot, Rd_ddot = Rs
        Omegad = _so3.vee(_so3.mm(Rd.T, Rd_dot))
        Omegad_dot = _so3.vee(_so3.mm(Rd.T, Rd_ddot))
        if self.x3d is None:
            z = jnp.zeros((), Rd.dtype)
            h = [z, z, z]
        else:
            h = taylor(_bind(self.x3d, self.params), t, 2)
        return AttitudeRef(Rd=Rd, Omegad=Omegad, Omegad_dot=Omegad_dot, x3d=h[0], x3d_dot=h[1], x3d_ddot=h[2])

    def control(self, s: State, t, p: QuadParams, k: Gains) -> ControlOutput:
        return attitude_control(s, _cast(self.sample(t), s.x.dtype), p, k, thrust=self.thrust)
