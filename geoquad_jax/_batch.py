"""``simulate_batch``: many vehicles at once, the batch as the LAST axis of every leaf.

The same rollout as :func:`~geoquad_jax.simulate` (``_rollout.py``, the one time loop), with
the single-vehicle step batched from outside (struct-of-arrays by default, ``_soa.py``) and
the batch cut into chunks and spread over local devices (``_parallel.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._commands import cast_tree
from ._maneuver import as_maneuver
from ._parallel import DEFAULT_CHUNK, run_batched
from ._plant import Plant, cast_params
from ._rollout import LAYOUTS, Batch, check_block, final_summary, rollout, trajectory_summary
from ._simulate import check_commands, trajectory_from
from ._soa import DEFAULT_DUP_COST, DEFAULT_MIN_FANOUT
from ._types import ControlOutput, Gains, QuadParams, State
from ._types import _pytree as _pytree_dc
from ._validate import (
    check_float_dtypes,
    check_no_lists,
    validate_gains,
    validate_gains_batch,
    validate_options,
    validate_output_size,
    validate_params,
    validate_params_batch,
    validate_state_batch,
    validate_time,
)

__all__ = ["simulate_batch", "BatchFinal", "DEFAULT_CHUNK"]


@_pytree_dc
class BatchFinal:
    """The end of a batch of rollouts (every leaf has the batch as its LAST axis).

    state: State at ``t_final`` (x, v, omega ``(3, B)``, R ``(3, 3, B)``);
    out: ControlOutput at ``t_final`` (f ``(B,)``, M ``(3, B)``, ...);
    flags: ``(B,)`` int32, every flag raised at any step (as ``Trajectory.flags[-1]``).
    """

    state: State
    out: ControlOutput
    flags: object


def _chunk_fn(dt, n_steps, integrator, save_every, motor_limit, outputs, batch: Batch, check_every=None):
    """The single-device, batch-last function of one chunk: ``(s0, [p], [k], maneuver, [p], [k]) -> result``."""

    def fn(*args):
        s0, rest = args[0], list(args[1:])
        p = rest.pop(0) if batch.params else None
        k = rest.pop(0) if batch.gains else None
        man = rest.pop(0)
        p = rest.pop(0) if p is None else p
        k = rest.pop(0) if k is None else k
        summ = final_summary() if outputs == "final" else trajectory_summary()
        res = rollout(
            man,
            s0,
            p,
            k,
            summ,
            dt=dt,
            n_steps=n_steps,
            integrator=integrator,
            motor_limit=motor_limit,
            save_every=save_every,
            batch=batch,
            check_every=check_every,
        )
        if outputs == "final":
            return BatchFinal(state=res.state, out=res.out, flags=res.out.flags)
        return trajectory_from(res, dt, s0.x.dtype)

    return fn


def _check_batched_tree(tree, name, single_check, B=None):
    """Shapes of a batched (batch last) State/QuadParams/Gains; returns B.  ``single_check``
    validates every vehicle's values (where they are concrete)."""
    check_no_lists(tree, name)
    leaves = jax.tree_util.tree_leaves(tree)
    sizes = {np.shape(a)[-1] if np.ndim(a) else None for a in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(
            f"every leaf of batched {name} needs the batch as its LAST axis, of one common size; "
            f"got shapes {[np.shape(a) for a in leaves]}"
        )
    b = sizes.pop()
    if B is not None and b != B:
        raise ValueError(f"batched {name} has batch size {b}, but s0 has {B}")
    single_check(jax.tree_util.tree_map(lambda a: a[..., 0], tree))  # shapes, from vehicle 0
    return b


def simulate_batch(
    s0: State,
    maneuver,
    params: QuadParams,
    gains: Gains,
    dt: float = 1e-3,
    t_final: float = 10.0,
    integrator: str = "rk4",
    *,
    outputs: str = "final",
    save_every: int = 1,
    motor_limit: float | None = None,
    params_batched: bool = False,
    gains_batched: bool = False,
    chunk_size: int | None = None,
    devices=None,
    layout: str = "soa",
    min_fanout: int = DEFAULT_MIN_FANOUT,
    dup_cost: int = DEFAULT_DUP_COST,
    check_every: int | str | None = None,
):
    """Simulate a batch of vehicles at once: ``simulate`` with the batch as the LAST axis.

    Same closed loop, integrators and flags as :func:`~geoquad_jax.simulate` (eqs. 2-5 with
    the controllers of eqs. 11, 19-23, 38-42): the single-vehicle step of ``make_step`` is
    batched by a transformation (``layout="soa"``: component-wise struct-of-arrays;
    ``"vmap"``: plain ``jax.vmap``), never rewritten.

    Args:
      s0: State with the batch last: x, v, omega ``(3, B)``, R ``(3, 3, B)``.
      maneuver: a Maneuver, a Segment or a command (shared by the batch).
      params, gains: shared (single-vehicle shapes), or per vehicle with the batch last
        when ``params_batched`` / ``gains_batched`` is True (e.g. m ``(B,)``, J ``(3, 3, B)``,
        kx ``(B,)`` or ``(3, B)``).  ``params`` may be a :class:`~geoquad_jax.Plant` (one for the
        batch, or one per vehicle with ``params_batched``: every leaf with the batch last).
      dt, t_final, integrator, save_every, motor_limit: as for ``simulate``.
      outputs: ``"final"`` -> :class:`BatchFinal` (state, control and flags at ``t_final``;
        memory independent of the horizon) or ``"trajectory"`` -> ``Trajectory`` whose leaves
        have time first and the batch last (t, mode, segment ``(N, B)``); refused, before
        anything is allocated, above half the physical memory (``$GEOQUAD_MAX_OUTPUT_BYTES``).
      chunk_size: vehicles per chunk per device (default :data:`DEFAULT_CHUNK`, rounded up
        to a multiple of 64); the scan over time runs chunk after chunk so each chunk stays
        in cache.  Results do not depend on it, nor on the number of devices.
      devices: None (all local devices of the default backend), an int (the first n) or a
        sequence of devices.  On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
        (set before importing jax) gives N host devices, one per core.
      layout: ``"soa"`` (default) or ``"vmap"``.
      min_fanout, dup_cost: (``"soa"``) materialize intermediates used at least
        ``min_fanout`` times whose recomputation in each consumer would cost at least
        ``dup_cost`` operations (``min_fanout=0`` disables); speed knobs, not numerical ones.
      check_every: as for ``simulate`` (the block length of the finiteness / drift checks and
        the freeze; the values of a sample that stays finite do not depend on it).

    Recompiles only when a static argument (maneuver structure, dt, t_final, integrator,
    outputs, shapes, dtypes, chunking, devices) changes; new states, gains or params reuse
    the compiled executable.  Under an enclosing ``jax.jit``/``grad`` it runs inline on one
    device.
    """
    maneuver = as_maneuver(maneuver)
    if not isinstance(s0, State):
        raise TypeError(f"s0 must be a geoquad_jax.State (batched, batch last), got {type(s0).__name__}")
    if not isinstance(params, (QuadParams, Plant)):
        raise TypeError(f"params must be a geoquad_jax.QuadParams or a geoquad_jax.Plant, got {type(params).__name__}")
    if not isinstance(gains, Gains):
        raise TypeError(f"gains must be a geoquad_jax.Gains, got {type(gains).__name__}")
    shapes = {f: tuple(np.shape(getattr(s0, f))) for f in ("x", "v", "R", "omega")}
    for fld, want in (("x", (3,)), ("v", (3,)), ("R", (3, 3)), ("omega", (3,))):
        got = shapes[fld]
        if len(got) != len(want) + 1 or got[:-1] != want:
            raise ValueError(
                f"s0.{fld} must have shape {want + ('B',)} (batch LAST), got {got}; for one vehicle use simulate"
            )
    B = shapes["x"][-1]
    if B < 1 or any(sh[-1] != B for sh in shapes.values()):
        raise ValueError(f"s0 needs one common batch size B >= 1 on the last axis, got shapes {shapes}")
    # dtypes and shapes as given, then values as the rollout will see them (1e-60 is 0 in float32,
    # 1e300 is inf)
    check_float_dtypes(s0, "s0")
    for tree, name, single, batched in (
        (params, "params", validate_params, params_batched),
        (gains, "gains", validate_gains, gains_batched),
    ):
        if batched:
            _check_batched_tree(tree, name, single, B)
        else:
            single(tree)
    dtype = jnp.result_type(s0.x)
    s0, params, gains = cast_tree(s0, dtype), cast_params(params, dtype), cast_tree(gains, dtype)
    validate_state_batch(s0)
    if params_batched:
        _check_batched_tree(params, "params", validate_params, B)  # shapes (vehicle 0)
        validate_params_batch(params)  # values (every vehicle)
    else:
        validate_params(params)
    if gains_batched:
        _check_batched_tree(gains, "gains", validate_gains, B)
        validate_gains_batch(gains)
    else:
        validate_gains(gains)
    n_steps = validate_time(dt, t_final)
    motor_limit = validate_options(integrator, save_every, n_steps, motor_limit)
    save_every = int(save_every)  # (a numpy integer is fine)
    if outputs not in ("final", "trajectory"):
        raise ValueError(f"outputs must be 'final' or 'trajectory', got {outputs!r}")
    if outputs == "trajectory":
        validate_output_size(n_steps // save_every + 1, B, dtype, "simulate_batch(outputs='trajectory')")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    batch = Batch(
        layout=layout, params=bool(params_batched), gains=bool(gains_batched), min_fanout=min_fanout, dup_cost=dup_cost
    )
    check_every = check_block(n_steps, save_every if outputs == "trajectory" else 1, check_every)
    check_commands(maneuver)
    fn = _chunk_fn(float(dt), n_steps, integrator, save_every, motor_limit, outputs, batch, check_every)
    key = ("simulate_batch", float(dt), n_steps, integrator, save_every, motor_limit, outputs, batch, check_every)
    bargs = (s0,) + ((params,) if batch.params else ()) + ((gains,) if batch.gains else ())
    sargs = (maneuver,) + (() if batch.params else (params,)) + (() if batch.gains else (gains,))
    return run_batched(fn, key, bargs, sargs, chunk=chunk_size, devices=devices)
