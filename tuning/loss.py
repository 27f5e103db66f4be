"""Rollout losses over scenario groups, and their gradients in forward or reverse mode.

The loss of one rollout is the time average over [0, T] (left Riemann sum on the step grid)

    (1/T) int ( w_x ||e_x||^2 + w_psi Psi + w_omega ||e_Omega||^2 + w_u u^2 ) dt,

    u^2 = (F_P (f - m g) / (m g))^2 + (M_P ||M|| / (m g d))^2,   F_P = m_P g_P,  M_P = m_P g_P d_P,

the control effort measured in the units of the paper's vehicle (m_P = 4.34 kg, d_P = 0.315 m,
g_P = 9.81: F_P = 42.6 N, M_P = 13.4 N m): for the paper's vehicle u^2 = (f - m g)^2 + ||M||^2
[N^2, (N m)^2], and for any other vehicle the same relative effort (the thrust relative to its
weight m g, the moment relative to m g d) costs the same, so one ``w_u`` serves every vehicle.
f and M are the applied wrench: with a rotor limit (``motor_limit``), the clipped one.

accumulated by a summary of the library's rollout (``gq.rollout``: the one time loop; no
stored trajectory).  A task's loss
is the weighted mean over its groups of the mean over each group's instances.

Gains are parametrized by their logarithms (``theta``): 4 numbers (scalar gains) or 12
(per-axis, kx[3], kv[3], kR[3], kOmega[3]).

Gradients (``grad_mode``):
  - ``"forward"``: ``jax.jvp`` with the P basis tangents batched by ``vmap`` (= ``jax.jacfwd``):
    the scan carries the state and its P sensitivities, memory independent of the horizon
    (DiffTune's sensitivity propagation).
  - ``"reverse"``: ``jax.value_and_grad`` with ``jax.checkpoint`` on the scan body, so the
    backward pass stores one carry per step and recomputes the step's internals.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

import geoquad_jax as gq
from geoquad_jax._plant import cast_params, nominal_params
from geoquad_jax._types import VEHICLE_VALUES
from geoquad_jax._validate import validate_time

__all__ = [
    "Weights",
    "theta_to_gains",
    "gains_to_theta",
    "make_task_loss",
    "task_data",
    "make_value_and_grad",
    "GAIN_NAMES",
]

GAIN_NAMES = ("kx", "kv", "kR", "kOmega")
_CAP = 1e6  # per-step integrand cap: a diverged rollout gives a large finite loss, not NaN
_PM, _PJ, _PD, _PC = VEHICLE_VALUES["paper"]
EFFORT_F = _PM * 9.81  #: F_P = m_P g [N], the thrust unit of the effort term
EFFORT_M = _PM * 9.81 * _PD  #: M_P = m_P g d_P [N m], the moment unit of the effort term


@dataclass(frozen=True)
class Weights:
    """Loss weights: position error [1/m^2], attitude error Psi, angular-velocity error
    [1/(rad/s)^2], effort (in the paper vehicle's units, see the module docstring)."""

    x: float = 1.0
    psi: float = 1.0
    omega: float = 0.1
    effort: float = 1e-4

    @classmethod
    def difftune(cls):
        """DiffTune's loss: position error only."""
        return cls(x=1.0, psi=0.0, omega=0.0, effort=0.0)


def theta_to_gains(theta) -> gq.Gains:
    """log-gains (4,) or (12,) -> Gains (scalar or per-axis)."""
    k = jnp.exp(theta)
    if theta.shape == (4,):
        return gq.Gains(k[0], k[1], k[2], k[3])
    if theta.shape == (12,):
        return gq.Gains(k[0:3], k[3:6], k[6:9], k[9:12])
    raise ValueError(f"theta must have shape (4,) (scalar gains) or (12,) (per-axis gains), got {theta.shape}")


def gains_to_theta(k: gq.Gains, per_axis: bool = False, dtype=None):
    vals = []
    for n in GAIN_NAMES:
        a = jnp.asarray(getattr(k, n), dtype if dtype is not None else jnp.result_type(float))
        if per_axis:
            a = jnp.broadcast_to(a, (3,))
        elif a.shape != ():
            raise ValueError(f"gains.{n} is per-axis {a.shape}; pass per_axis=True")
        vals.append(jnp.log(jnp.atleast_1d(a)))
    return jnp.concatenate(vals)


def loss_summary(weights: Weights, n_steps: int):
    """The loss integrand as a rollout :class:`geoquad_jax.Summary` (single vehicle):
    ``finalize`` gives ``(loss, (mean ||e_x||^2, max |f|, max ||M||, min and max rotor thrust of
    eq. 1, final ||e_x||))`` (f, M and the rotor thrusts: the applied wrench, clipped with a
    rotor limit).  Each step's integrand is capped at ``_CAP`` (a diverged rollout gives a large
    finite loss; the rollout itself freezes a sample whose state turns non-finite)."""

    def init(s0):
        z = jnp.zeros((), s0.x.dtype)
        return z, z, z, z, jnp.full((), jnp.inf, s0.x.dtype), jnp.full((), -jnp.inf, s0.x.dtype)

    def update(c, info):
        acc, accx, fmax, Mmax, fimin, fimax = c
        out, p = info.out, nominal_params(info.params)  # (a Plant: the controller's model)
        ex2 = jnp.sum(out.ex**2)
        mg = p.m * p.g
        u2 = (EFFORT_F * (out.f - mg) / mg) ** 2 + jnp.sum(out.M**2) * (EFFORT_M / (mg * p.d)) ** 2
        val = weights.x * ex2 + weights.psi * out.Psi + weights.omega * jnp.sum(out.eOmega**2) + weights.effort * u2
        val = jnp.where(jnp.isfinite(val), jnp.minimum(val, _CAP), _CAP)
        ex2 = jnp.where(jnp.isfinite(ex2), jnp.minimum(ex2, _CAP), _CAP)
        sg = jax.lax.stop_gradient
        fi = sg(gq.thrusts_from_wrench(out.f, out.M, p))
        fmax = jnp.maximum(fmax, sg(jnp.abs(out.f)))
        Mmax = jnp.maximum(Mmax, sg(jnp.sqrt(jnp.sum(out.M**2))))
        return acc + val, accx + ex2, fmax, Mmax, jnp.minimum(fimin, jnp.min(fi)), jnp.maximum(fimax, jnp.max(fi))

    def finalize(c, fin, _):
        acc, accx, fmax, Mmax, fimin, fimax = c
        exT = jax.lax.stop_gradient(jnp.sqrt(jnp.sum(fin.out.ex**2)))
        return acc / n_steps, (accx / n_steps, fmax, Mmax, fimin, fimax, exT)

    return gq.Summary(init=init, update=update, finalize=finalize)


def _group_loss(group, dt, weights: Weights, remat: bool, integrator, layout, motor_limit=None):
    """The group's losses at once, ``loss(theta, man, s0, p)`` with the instances on the
    LEADING axis (as :func:`task_data` gives them) -> per-instance ``(loss, (ex2, fmax,
    Mmax, fimin, fimax, exT))``: the library's rollout, batched (``layout``: ``"soa"`` or
    ``"vmap"``), each rotor thrust clipped to ``[0, motor_limit]`` if given."""
    n_steps = validate_time(dt, group.t_final)
    summary = loss_summary(weights, n_steps)
    from geoquad_jax._soa import DEFAULT_DUP_COST, REVERSE_DUP_COST

    # remat <=> reverse mode (optimize.py): the reverse pass prefers every shared value stored
    batch = gq.Batch(
        layout=layout, maneuver=True, params=True, dup_cost=REVERSE_DUP_COST if remat else DEFAULT_DUP_COST
    )

    def loss(theta, man, s0, p):
        dtype = theta.dtype
        last = lambda t: jax.tree_util.tree_map(lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1), t)  # noqa: E731
        cast = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
        k = cast(theta_to_gains(theta))
        return gq.rollout(
            last(man),
            cast(last(s0)),
            cast_params(last(p), dtype),
            k,
            summary,
            dt=dt,
            n_steps=n_steps,
            integrator=integrator,
            motor_limit=motor_limit,
            remat=remat,
            batch=batch,
        )

    return loss


LAYOUTS = ("auto", "soa", "vmap")

#: ``layout="auto"`` batches a group struct-of-arrays when (instances x parameters) reaches
#: this; below it, per-kernel overhead dominates (geoquad_tuning.bench_grad_modes, float32, 2-core CPU,
#: forward gradient: 1 rollout x 4000 steps, P = 4: soa 1.07 s, vmap 0.32 s; 3 x 4000, P = 12:
#: soa 1.09 s, vmap 1.46 s; 256 x 1000, P = 4 or 12: soa ~10x faster)
AUTO_SOA_MIN_WORK = 32


def make_task_loss(
    groups, dt=2.5e-3, weights: Weights = Weights(), remat=False, integrator="rk4", layout="auto", motor_limit=None
):
    """``f(theta, data) -> (loss, aux)`` over a task; ``data`` = the groups' batched pytrees
    (from :func:`task_data`), aux = {group name: per-instance mean ||e_x||^2,
    group name + "/fmax": per-instance max |f| [N], group name + "/Mmax": max ||M|| [N m],
    "/fimin", "/fimax": min and max rotor thrust of eq. (1) [N], "/exT": final ||e_x|| [m]}.
    ``motor_limit``: each rotor thrust clipped to ``[0, motor_limit]`` N in the rollouts (the
    vehicle's rotor limit: tuned gains are then gains for the saturating vehicle).

    ``layout="soa"`` batches each group's instances struct-of-arrays (~10x faster than
    ``"vmap"`` at 256 instances x 1000 steps on a CPU, value and gradients alike; equal to it to
    rounding, tests/test_tuning.py); ``"auto"`` (default) uses it for a group whose instances
    x parameters reach :data:`AUTO_SOA_MIN_WORK` and ``jax.vmap`` below that.  Jit ``f`` (or
    its gradient) with ``compiler_options=geoquad_jax._parallel.COMPILER_OPTIONS`` for that speed
    on a CPU."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")

    def one_group(g):
        soa = _group_loss(g, dt, weights, remat, integrator, "soa", motor_limit)
        vm = _group_loss(g, dt, weights, remat, integrator, "vmap", motor_limit)

        def fn(theta, man, s0, p):  # the choice is static: theta's shape is known at trace time
            use_soa = layout == "soa" or (layout == "auto" and g.size * theta.shape[0] >= AUTO_SOA_MIN_WORK)
            return (soa if use_soa else vm)(theta, man, s0, p)

        return fn

    fns = [one_group(g) for g in groups]
    ws = [float(g.weight) for g in groups]
    names = [g.name for g in groups]
    wsum = sum(ws)

    def f(theta, data):
        total = 0.0
        aux = {}
        for fn, w, name, (man, s0, p) in zip(fns, ws, names, data):
            l, (ex2, fmax, Mmax, fimin, fimax, exT) = fn(theta, man, s0, p)
            total = total + w * jnp.mean(l)
            aux[name] = ex2
            aux[name + "/fmax"] = fmax
            aux[name + "/Mmax"] = Mmax
            aux[name + "/fimin"] = fimin
            aux[name + "/fimax"] = fimax
            aux[name + "/exT"] = exT
        return total / wsum, aux

    return f


def task_data(groups, dtype=None):
    """The batched (maneuver, s0, params) of each group, cast to ``dtype`` (params: the
    group's Plant where it has one, ``scenarios.with_plant``)."""
    dtype = dtype if dtype is not None else jnp.result_type(float)
    cast = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
    p = lambda g: g.params if getattr(g, "plant", None) is None else g.plant  # noqa: E731
    return tuple((cast(g.maneuver), cast(g.s0), cast_params(p(g), dtype)) for g in groups)


def make_value_and_grad(f, mode="forward"):
    """``vg(theta, data) -> (loss, grad, aux)`` for ``f`` of :func:`make_task_loss` (not jitted).

    mode "forward": vmapped ``jax.jvp`` over the basis tangents; "reverse": ``jax.value_and_grad``
    (build ``f`` with ``remat=True`` for the checkpointed scan body)."""
    if mode == "forward":

        def vg(theta, data):
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
            g = lambda th: f(th, data)  # noqa: E731
            (val, aux), (tan, _) = jax.vmap(lambda v: jax.jvp(g, (theta,), (v,)), out_axes=((None, None), 0))(basis)
            return val, tan, aux

        return vg
    if mode == "reverse":

        def vg(theta, data):
            (val, aux), grad = jax.value_and_grad(f, has_aux=True)(theta, data)
            return val, grad, aux

        return vg
    raise ValueError(f"grad mode must be 'forward' or 'reverse', got {mode!r}")
