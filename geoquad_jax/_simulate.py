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
from ._plant import cast_params
from ._rollout import check_block, rollout, trajectory_summary
from ._step import closed_loop, make_step
from ._types import ControlOutput, Gains, QuadParams, State, _pytree
from ._validate import (
    validate_gains,
    validate_options,
    validate_output_size,
    validate_params,
    validate_state,
    validate_time,
)

__all__ = ["Trajectory", "simulate", "make_step", "closed_loop", "check_commands"]


@_pytree
class Trajectory:
    """A simulated trajectory, sampled every ``save_every`` steps (N samples, t = 0 included).

    t: (N,);  state: State with leading axis N;  mode: (N,) int flight mode (0 attitude,
    1 position, 2 velocity);  segment: (N,) int active segment;  out: ControlOutput with
    leading axis N (the control applied from that sample on, and its diagnostics).
    ``flags`` accumulates: sample n carries every flag raised at or before it.  A sample
    that goes non-finite is frozen at the last finite block boundary (the checks run once per
    block of ``check_every`` steps; later samples repeat that state, ``FLAG_NONFINITE`` set
    from the sample after it; with ``check_every=1``: the last finite state, flagged from the
    next sample on; see ``_rollout.py``).  (From ``simulate_batch`` every leaf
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

    def problems(self) -> list[str]:
        """Why this trajectory (concrete, after the run) is not a valid answer; ``[]`` if it is.

        A step gave a non-finite state (``FLAG_NONFINITE``: the sample was frozen there), R left
        SO(3) (``FLAG_R_NOT_ROTATION``: Psi, e_R and all built on R are meaningless then, e.g.
        Psi above its bound 2), or a saved value is not finite (the fields are named).  For a
        batch, any vehicle counts."""
        from ._types import FLAG_NAMES, FLAG_NONFINITE, FLAG_R_NOT_ROTATION

        fl = int(np.bitwise_or.reduce(np.asarray(self.flags)[-1].reshape(-1)))
        out = [FLAG_NAMES[b] for b in (FLAG_NONFINITE, FLAG_R_NOT_ROTATION) if fl & b]
        paths, leaves = zip(*jax.tree_util.tree_flatten_with_path(self)[0])
        bad = [jax.tree_util.keystr(k).lstrip(".") for k, a in zip(paths, leaves) if not np.all(np.isfinite(a))]
        if bad:
            out.append("non-finite saved values: " + ", ".join(bad))
        return out


def trajectory_from(result, dt: float, dtype) -> Trajectory:
    """Wrap the trajectory summary's ``(n, states, modes, segments, outs)`` as a Trajectory."""
    n, states, modes, segs, outs = result
    return Trajectory(t=n.astype(dtype) * jnp.asarray(dt, dtype), state=states, mode=modes, segment=segs, out=outs)


def _simulate(s0, maneuver, p, k, *, dt, n_steps, integrator, save_every, motor_limit, check_every=None):
    res = rollout(
        maneuver,
        s0,
        p,
        k,
        trajectory_summary(),
        dt=dt,
        n_steps=n_steps,
        integrator=integrator,
        motor_limit=motor_limit,
        save_every=save_every,
        check_every=check_every,
    )
    return trajectory_from(res, dt, s0.x.dtype)


_simulate = top_level_jit(
    _simulate, static_argnames=("dt", "n_steps", "integrator", "save_every", "motor_limit", "check_every")
)


_REF_SHAPES = {
    "xd": (3,),
    "xd_dot": (3,),
    "xd_ddot": (3,),
    "xd_dddot": (3,),
    "xd_ddddot": (3,),
    "b1d": (3,),
    "b1d_dot": (3,),
    "b1d_ddot": (3,),
    "vd": (3,),
    "vd_dot": (3,),
    "vd_ddot": (3,),
    "vd_dddot": (3,),
    "Rd": (3, 3),
    "Omegad": (3,),
    "Omegad_dot": (3,),
    "x3d": (),
    "x3d_dot": (),
    "x3d_ddot": (),
}


def check_commands(maneuver: Maneuver):
    """Sample each segment's command at its start time: every output must have its shape
    (x_d, v_d, b1d (3,), R_d (3, 3), x3d ()), be finite, and R_d must be a rotation;
    otherwise a ValueError.

    Skipped for commands whose ``params`` are traced (batched); the controllers then flag a
    non-finite or invalid command per sample (FLAG_NONFINITE, FLAG_BAD_COMMAND)."""
    from ._validate import rotation_tol

    for i, seg in enumerate(maneuver.segments):
        c = seg.command
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(c.params)):
            continue
        where = f"the command of segment {i} ({type(c).__name__}) at t = {seg.t_start}"
        ref = c.sample(jnp.asarray(seg.t_start, jnp.result_type(float)))
        for name, val in vars(ref).items():
            if isinstance(val, jax.core.Tracer):  # inside someone's jit: cannot look
                return
            a = np.asarray(val)
            want = _REF_SHAPES.get(name)
            if want is not None and a.shape != want:
                raise ValueError(
                    f"{where}: {name} has shape {a.shape}, expected {want} (a command returns "
                    f"{'(3,) vectors' if want == (3,) else want})"
                )
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{where} is not finite: {name} = {a}")
        if hasattr(ref, "Rd"):
            Rd = np.asarray(ref.Rd, np.float64)
            orth = np.linalg.norm(Rd.T @ Rd - np.eye(3))
            det = np.linalg.det(Rd)
            tol = max(rotation_tol(np.asarray(ref.Rd).dtype), 1e-5)
            if orth > tol or abs(det - 1.0) > tol:
                raise ValueError(
                    f"{where}: R_d is not a rotation matrix (||R_d^T R_d - I|| = {orth:.3g}, "
                    f"det = {det:.6g}); build it with so3.exp or so3.project_to_so3"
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
    check_every: int | str | None = None,
) -> Trajectory:
    """Simulate the closed loop of one vehicle from ``s0`` under ``maneuver``.

    Args:
      s0: initial State (one vehicle; batches go through :func:`~geoquad_jax.simulate_batch`).
      maneuver: a :class:`Maneuver`, a :class:`Segment` or a single command (default controller).
      params, gains: :class:`QuadParams`, :class:`Gains` (cast to the dtype of ``s0.x``);
        ``params`` may be a :class:`~geoquad_jax.Plant`: the vehicle flown apart from the
        controller's model (mismatch, rotor lag, mixer, disturbances, noise; docs/plant.md).
      dt: step size (> 0);  t_final: horizon, a whole number of steps.
      integrator: a key of ``INTEGRATORS`` (``"rk4"``, ``"rkmk4"``, ``"euler"``).
      save_every: keep every ``save_every``-th sample (must divide the number of steps).
      motor_limit: if given, each rotor thrust of eq. (1) is clipped to ``[0, motor_limit]``.
      check_every: the finiteness / SO(3)-drift checks and the freeze run once per block of
        this many steps (default 1: at every step, a non-finite sample then held at its last
        finite state; ``"auto"``: :func:`geoquad_jax._rollout.check_block`'s choice; blocks
        can change a sample's last bits with the batch width: docs/equations.md).

    Returns a :class:`Trajectory` with ``n_steps // save_every + 1`` samples.  A trajectory
    larger than half the physical memory (``$GEOQUAD_MAX_OUTPUT_BYTES`` to change) is refused
    before anything is allocated.  Jit-compiled; differentiable in ``s0``, params and gains.
    """
    maneuver = as_maneuver(maneuver)
    validate_state(s0, "s0")
    validate_params(params)  # types, shapes and dtypes (and values as given) ...
    validate_gains(gains)
    # ... then cast (outside the jit: Python floats and other dtypes would retrace) and check the
    # values again as the rollout will see them (1e-60 is 0 in float32)
    dtype = jnp.result_type(s0.x)
    s0, params, gains = cast_tree(s0, dtype), cast_params(params, dtype), cast_tree(gains, dtype)
    validate_state(s0, "s0")  # (float64 1e300 is inf in float32)
    validate_params(params)
    validate_gains(gains)
    n_steps = validate_time(dt, t_final)
    motor_limit = validate_options(integrator, save_every, n_steps, motor_limit)
    save_every = int(save_every)  # (a numpy integer is fine)
    validate_output_size(n_steps // save_every + 1, 1, dtype, "simulate")
    check_every = check_block(n_steps, save_every, check_every)
    check_commands(maneuver)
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
        check_every=check_every,
    )
