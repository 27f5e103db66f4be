"""``simulate``: the single entry point — a jit-compiled ``lax.scan`` over integrator steps.

Data flow (DESIGN.md): command -> Taylor-mode reference sample -> controller -> (optional
rotor saturation through the mixer, eq. 1) -> dynamics eqs. (2)-(5) -> integrator step,
with the controller re-evaluated at every stage and ``lax.switch`` on the maneuver segment.
Everything is single-vehicle; batch with ``jax.vmap`` over the state, gains or params.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._dynamics import dynamics, saturate_wrench
from ._integrators import INTEGRATORS
from ._maneuver import Maneuver, as_maneuver
from ._types import FLAG_NONFINITE, ControlOutput, Gains, QuadParams, State, _pytree
from ._validate import input_flags, validate_gains, validate_params, validate_state, validate_time

__all__ = ["Trajectory", "simulate", "make_step", "closed_loop"]


@_pytree
class Trajectory:
    """A simulated trajectory, sampled every ``save_every`` steps (N samples, t = 0 included).

    t: (N,);  state: State with leading axis N;  mode: (N,) int flight mode (0 attitude,
    1 position, 2 velocity);  segment: (N,) int active segment;  out: ControlOutput with
    leading axis N (the control applied from that sample on, and its diagnostics).
    ``flags`` accumulates: sample n carries every flag raised at or before it.
    """

    t: Any
    state: State
    mode: Any
    segment: Any
    out: ControlOutput

    f = property(lambda self: self.out.f)
    M = property(lambda self: self.out.M)
    ex = property(lambda self: self.out.ex)
    ev = property(lambda self: self.out.ev)
    eR = property(lambda self: self.out.eR)
    eOmega = property(lambda self: self.out.eOmega)
    Psi = property(lambda self: self.out.Psi)
    Rc = property(lambda self: self.out.Rc)
    Omegac = property(lambda self: self.out.Omegac)
    Omegac_dot = property(lambda self: self.out.Omegac_dot)
    flags = property(lambda self: self.out.flags)


def closed_loop(maneuver: Maneuver, p: QuadParams, k: Gains, idx, motor_limit=None):
    """The closed-loop vector field ``F(state, t) -> (StateDot, ControlOutput)`` of segment ``idx``."""

    def F(s, t):
        out = maneuver.control(s, t, idx, p, k)
        f, M = out.f, out.M
        if motor_limit is not None:
            f, M, _ = saturate_wrench(f, M, p, motor_limit)
        return dynamics(s, f, M, p), out

    return F


def make_step(maneuver, dt: float, integrator: str = "rk4", motor_limit: float | None = None):
    """A pure one-step map ``step(state, n, p, k) -> (next_state, out, segment, mode)``.

    ``n`` is the integer step index (time ``t = n dt``); ``out`` is the ControlOutput at the
    start of the step.  This is what ``simulate`` scans; basin studies and the tuner scan it
    with their own carries.
    """
    maneuver = as_maneuver(maneuver)
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {sorted(INTEGRATORS)}")
    method = INTEGRATORS[integrator]

    def step(s: State, n, p: QuadParams, k: Gains):
        dtype = s.x.dtype
        idx = maneuver.segment_index(n, dt)
        t = jnp.asarray(n, dtype) * jnp.asarray(dt, dtype)
        F = closed_loop(maneuver, p, k, idx, motor_limit)
        s_next, out = method(F, s, t, jnp.asarray(dt, dtype))
        return s_next, out, idx, maneuver.mode_at(idx)

    return step


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


# XLA:CPU's newer fusion emitters compile this graph ~25% slower with no run-time gain
# (measured: benchmarks/NOTES.md); the option is ignored by other backends.
_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def top_level_jit(fun, static_argnames, compiler_options):
    """``jax.jit(fun)`` with ``compiler_options`` when called at top level.

    JAX accepts ``compiler_options`` only on a top-level jit; under an enclosing trace
    (``jax.vmap``, ``jax.grad``, a user's ``jax.jit``) the same function runs as a plain nested
    jit, without the options (they tune XLA:CPU's compile time and speed; results agree to
    rounding, and nested batched rollouts run slower).
    """
    top = jax.jit(fun, static_argnames=static_argnames, compiler_options=compiler_options)
    nested = jax.jit(fun, static_argnames=static_argnames)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(args)):
            return nested(*args, **kwargs)
        try:
            return top(*args, **kwargs)
        except ValueError as err:  # inside a trace whose arguments are all constants
            if "compiler_options" not in str(err):
                raise
            return nested(*args, **kwargs)

    call.top, call.nested = top, nested
    call._cache_size = top._cache_size  # compilations of the top-level program (tests count them)
    call.lower = top.lower
    return call


def _simulate(s0, maneuver, p, k, *, dt, n_steps, integrator, save_every, motor_limit):
    dtype = jnp.result_type(s0.x)
    s0 = _cast(s0, dtype)
    p = _cast(p, dtype)
    k = _cast(k, dtype)
    step = make_step(maneuver, dt, integrator, motor_limit)
    flags0 = input_flags(s0, p)

    def one(carry, n):
        s, fl = carry
        s_next, out, idx, mode = step(s, n, p, k)
        bad = ~_finite_state(s)
        fl = fl | out.flags | jnp.where(bad, FLAG_NONFINITE, 0).astype(jnp.int32)
        out = out.replace(flags=fl)
        return (s_next, fl), (s, out, idx, mode)

    def block(carry, n0):
        ns = n0 + jnp.arange(save_every, dtype=jnp.int32)
        carry, (ss, outs, idxs, modes) = jax.lax.scan(one, carry, ns)
        first = lambda a: a[0]  # noqa: E731
        return carry, jax.tree_util.tree_map(first, (ss, outs, idxs, modes))

    n_blocks = n_steps // save_every
    starts = jnp.arange(n_blocks, dtype=jnp.int32) * save_every
    if save_every == 1:
        (sN, flN), (ss, outs, idxs, modes) = jax.lax.scan(one, (s0, flags0), starts)
    else:
        (sN, flN), (ss, outs, idxs, modes) = jax.lax.scan(block, (s0, flags0), starts)
    # the final sample: the state at t_final and the control there (segment of step n_steps - 1)
    nN = jnp.asarray(n_steps, jnp.int32)
    idxN = maneuver.segment_index(nN - 1, dt)
    tN = jnp.asarray(n_steps, dtype) * jnp.asarray(dt, dtype)
    outN = maneuver.control(sN, tN, idxN, p, k)
    badN = ~_finite_state(sN)
    outN = outN.replace(flags=flN | outN.flags | jnp.where(badN, FLAG_NONFINITE, 0).astype(jnp.int32))
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    states = jax.tree_util.tree_map(cat, ss, sN)
    outs = jax.tree_util.tree_map(cat, outs, outN)
    idxs = cat(idxs, idxN)
    modes = cat(modes, maneuver.mode_at(idxN))
    ts = jnp.concatenate([starts, nN[None]]).astype(dtype) * jnp.asarray(dt, dtype)
    return Trajectory(t=ts, state=states, mode=modes, segment=idxs, out=outs)


def _finite_state(s):
    return jnp.all(jnp.isfinite(s.x)) & jnp.all(jnp.isfinite(s.v)) & jnp.all(jnp.isfinite(s.R)) & jnp.all(
        jnp.isfinite(s.omega)
    )


def _check_commands(maneuver: Maneuver):
    """Sample each segment's command at its start time; a non-finite value is an error.

    Skipped for commands whose ``params`` are traced (batched), where the per-sample
    FLAG_NONFINITE reports it instead."""
    for i, seg in enumerate(maneuver.segments):
        c = seg.command
        leaves = jax.tree_util.tree_leaves(c.params)
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            continue
        ref = c.sample(jnp.asarray(seg.t_start, jnp.result_type(float)))
        for name, val in vars(ref).items():
            if isinstance(val, jax.core.Tracer):  # inside someone's jit: cannot look
                return
            a = np.asarray(val)
            if not np.all(np.isfinite(a)):
                raise ValueError(
                    f"the command of segment {i} ({type(c).__name__}) is not finite at t = {seg.t_start}: {name} = {a}"
                )


_simulate = top_level_jit(
    _simulate,
    static_argnames=("dt", "n_steps", "integrator", "save_every", "motor_limit"),
    compiler_options=_COMPILER_OPTIONS,
)


def simulate(
    s0: State,
    maneuver,
    params: QuadParams,
    gains: Gains,
    dt: float = 1e-3,
    t_final: float = 10.0,
    integrator: str = "rk4",
    save_every: int = 1,
    motor_limit: float | None = None,
) -> Trajectory:
    """Simulate the closed loop from ``s0`` under ``maneuver`` (a Maneuver or one command).

    Args:
      s0: initial State (single vehicle; ``jax.vmap`` for batches).
      maneuver: a :class:`Maneuver` or a single command.
      params, gains: :class:`QuadParams`, :class:`Gains` (cast to the dtype of ``s0.x``).
      dt: step size (> 0);  t_final: horizon, a whole number of steps.
      integrator: a key of ``INTEGRATORS`` (``"rk4"``, ``"rkmk4"``, ``"euler"``).
      save_every: keep every ``save_every``-th sample (must divide the number of steps).
      motor_limit: if given, each rotor thrust of eq. (1) is clipped to ``[0, motor_limit]``.

    Returns a :class:`Trajectory` with ``n_steps // save_every + 1`` samples.
    Jit-compiled; differentiable in ``s0``, params and gains; vmappable over each.
    """
    maneuver = as_maneuver(maneuver)
    validate_state(s0, "s0")
    validate_params(params)
    validate_gains(gains)
    n_steps = validate_time(dt, t_final)
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {sorted(INTEGRATORS)}")
    if not isinstance(save_every, int) or save_every < 1 or n_steps % save_every:
        raise ValueError(f"save_every must be a positive integer dividing n_steps = {n_steps}, got {save_every!r}")
    if motor_limit is not None:
        motor_limit = float(motor_limit)
        if not motor_limit > 0:
            raise ValueError(f"motor_limit must be > 0, got {motor_limit}")
    _check_commands(maneuver)
    # cast outside the jit: Python floats and arrays of another dtype would otherwise retrace
    dtype = jnp.result_type(s0.x)
    s0, params, gains = _cast(s0, dtype), _cast(params, dtype), _cast(gains, dtype)
    return _simulate(
        s0,
        maneuver,
        params,
        gains,
        dt=float(dt),
        n_steps=n_steps,
        integrator=integrator,
        save_every=save_every,
        motor_limit=motor_limit,
    )
