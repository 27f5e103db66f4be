"""``simulate``: one vehicle, the full trajectory.

``simulate`` is the rollout of ``_rollout.py`` (the one time loop) with the trajectory
summary, jit-compiled.  Data flow: command -> Taylor-mode reference sample -> controller ->
(optional rotor saturation through the mixer, eq. 1) -> dynamics eqs. (2)-(5) -> integrator
step (``_step.py``).  Batches go through :func:`~geoquad_jax.simulate_batch`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._commands import cast_tree
from ._maneuver import Maneuver, as_maneuver
from ._parallel import top_level_jit
from ._rollout import rollout, trajectory_summary
from ._step import closed_loop, make_step
from ._types import ControlOutput, Gains, QuadParams, State, _pytree
from ._validate import validate_gains, validate_options, validate_params, validate_state, validate_time

__all__ = ["Trajectory", "simulate", "make_step", "closed_loop", "check_commands"]


@_pytree
class Trajectory:
    """A simulated trajectory, sampled every ``save_every`` steps (N samples, t = 0 included).

    t: (N,);  state: State with leading axis N;  mode: (N,) int flight mode (0 attitude,
    1 position, 2 velocity);  segment: (N,) int active segment;  out: ControlOutput with
    leading axis N (the control applied from that sample on, and its diagnostics).
    ``flags`` accumulates: sample n carries every flag raised at or before it.  A step that
    gave a non-finite state freezes the sample (later samples repeat the last finite state)
    and sets ``FLAG_NONFINITE`` from the next sample on.  (From ``simulate_batch`` every leaf
    has the batch as its last axis.)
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


def trajectory_from(result, dt: float, dtype) -> Trajectory:
    """Wrap the trajectory summary's ``(n, states, modes, segments, outs)`` as a Trajectory."""
    n, states, modes, segs, outs = result
    return Trajectory(t=n.astype(dtype) * jnp.asarray(dt, dtype), state=states, mode=modes, segment=segs, out=outs)


def _simulate(s0, maneuver, p, k, *, dt, n_steps, integrator, save_every, motor_limit):
    res = rollout(maneuver, s0, p, k, trajectory_summary(), dt=dt, n_steps=n_steps, integrator=integrator,
                  motor_limit=motor_limit, save_every=save_every)
    return trajectory_from(res, dt, s0.x.dtype)


_simulate = top_level_jit(_simulate, static_argnames=("dt", "n_steps", "integrator", "save_every", "motor_limit"))


def check_commands(maneuver: Maneuver):
    """Sample each segment's command at its start time; a non-finite value is an error.

    Skipped for commands whose ``params`` are traced (batched), where the per-sample
    FLAG_NONFINITE reports it instead."""
    for i, seg in enumerate(maneuver.segments):
        c = seg.command
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(c.params)):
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
    """Simulate the closed loop of one vehicle from ``s0`` under ``maneuver``.

    Args:
      s0: initial State (one vehicle; batches go through :func:`~geoquad_jax.simulate_batch`).
      maneuver: a :class:`Maneuver`, a :class:`Segment` or a single command (default controller).
      params, gains: :class:`QuadParams`, :class:`Gains` (cast to the dtype of ``s0.x``).
      dt: step size (> 0);  t_final: horizon, a whole number of steps.
      integrator: a key of ``INTEGRATORS`` (``"rk4"``, ``"rkmk4"``, ``"euler"``).
      save_every: keep every ``save_every``-th sample (must divide the number of steps).
      motor_limit: if given, each rotor thrust of eq. (1) is clipped to ``[0, motor_limit]``.

    Returns a :class:`Trajectory` with ``n_steps // save_every + 1`` samples.
    Jit-compiled; differentiable in ``s0``, params and gains.
    """
    maneuver = as_maneuver(maneuver)
    validate_state(s0, "s0")
    validate_params(params)
    validate_gains(gains)
    n_steps = validate_time(dt, t_final)
    motor_limit = validate_options(integrator, save_every, n_steps, motor_limit)
    check_commands(maneuver)
    # cast outside the jit: Python floats and arrays of another dtype would otherwise retrace
    dtype = jnp.result_type(s0.x)
    s0, params, gains = cast_tree(s0, dtype), cast_tree(params, dtype), cast_tree(gains, dtype)
    return _simulate(s0, maneuver, params, gains, dt=float(dt), n_steps=n_steps, integrator=integrator,
                     save_every=save_every, motor_limit=motor_limit)
