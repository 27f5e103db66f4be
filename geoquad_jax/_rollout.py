"""The one time loop: ``rollout`` scans the one-step map of ``make_step`` and feeds each
step to a *summary*.

A :class:`Summary` is a triple of pure single-vehicle functions, in the style of optax's
``GradientTransformation``::

    state = init(s0)                       # the summary's carry, from the initial State
    state = update(state, info)            # once per step, info: a StepInfo
    result = finalize(state, info_final, records)

plus two optional parts: ``record(info)`` (what to keep of a sample; stored every
``save_every`` steps and handed to ``finalize`` stacked over time) and ``stop(state)`` (a
summary's own reason to freeze the sample, e.g. a basin study's divergence threshold).
The full trajectory (:func:`trajectory_summary`), the final state (:func:`final_summary`),
the basin study's per-sample summary and the tuner's loss integrand are summaries; none
of them has a loop of its own.

Checks per block
----------------
The steps are taken in **blocks of K steps** (``check_every``; default 1, the per-step
policy; ``"auto"``: :func:`check_block`'s largest divisor of ``n_steps`` up to
:data:`MAX_CHECK_EVERY` compatible with ``save_every``; K > 1 is opt-in because a sample's
last bits can then depend on the batch width, see :func:`check_block`).  Inside a block the step runs without checks; at each
block boundary, once:

* the state at the block end is tested for finiteness (x, v, R, Omega) and for drift of R
  from SO(3) (``orthogonality_error(R) > ROTATION_DRIFT_TOL`` raises FLAG_R_NOT_ROTATION);
  a non-finite state raises FLAG_NONFINITE;
* a sample whose flags hold FLAG_NONFINITE (raised by the test above or by the controller
  or mixer during the block) or whose summary says ``stop`` is **frozen**: its state is set
  back to the state at the start of the block (the last block boundary, a finite state)
  and held there for the rest of the horizon (a frozen sample stays frozen: inside later
  blocks its step result is discarded at every step, so every later sample repeats the
  held state exactly, with the control output recomputed there at each time);
* the summary state: where one of its floating leaves became non-finite during the block,
  it is set back to its value at the block start (so nothing non-finite reaches a
  summary's result); otherwise it keeps every update of the block;
* saved records (``save_every``) of a sample frozen in this block, at the samples after
  the block start, are replaced by the block-start sample: its state and control output
  (FLAG_NONFINITE added for a non-finite freeze), with their own n, segment and mode.

What differs from checks at every step (``check_every=1``, the exact per-step policy:
the state held at the last finite state, resp. at the sample where ``stop`` turned true),
only for a sample that goes non-finite or trips ``stop`` in the middle of a block:
the state is held at the block start (up to K - 1 steps earlier) instead; flags raised by
the block's steps after that point are kept; ``summary.update`` sees the steps of the
block after that point (states that may be non-finite, with ``info.finite`` False from the
failing step on; a summary that must ignore them freezes itself on ``info.finite`` or on its
own state, as the basin study's summary does: its class, ``last_bad``, maxima and
``stop_step`` are then those of per-step checks, only its final errors are taken at the
held state).  For samples that stay finite and never stop, every value is the same as
with ``check_every=1`` (bit for bit: the block end is materialized, so the step compiles to
the same code whatever K; under the library's compiler options ``_parallel.COMPILER_OPTIONS``,
to rounding under a plain ``jax.jit``; tests/test_blocks.py), and so are the flags, except
``FLAG_R_NOT_ROTATION`` for a drift of R that did not last to a block end (the RK4 step
projects R back at every step, so a transient drift above the tolerance can be repaired
within the block; blocks never raise a flag that per-step checks would not).
Non-finiteness that does not last until the block end (a NaN that becomes finite again
within K steps) is not seen; NaN and Inf propagate through the step.

Derivatives of frozen samples
-----------------------------
``jax.grad`` / ``jax.jvp`` of a rollout are finite wherever its value is, also when a sample
of the batch freezes: a sample frozen at a block's end gets **no derivative through the steps
of that block or of any later block** (its state's derivative is that of the held state; its
summary's derivative stays the one at the block start, though the summary's value keeps the
block's updates; its saved records of that block carry none).  Without this rule reverse mode
multiplies the zero cotangent of the discarded, non-finite trajectory by its non-finite
partial derivatives, and 0 x inf = NaN summed over the batch made the gradient of shared
gains NaN for the whole batch (one frozen sample in 4096 did, at 1000 steps).  The rule is a
``jax.custom_jvp`` on the block (:func:`_drop_frozen`): the primal program is unchanged; a
differentiated one runs each block once more (the freeze mask is known only after the block),
and shared params / gains / maneuver with a tangent enter the block's tangent pass one copy
per sample.  Forward and reverse mode give the same derivative
(tests/test_frozen_gradients.py).

Batching is applied to the single-vehicle step from outside, at one place
(:func:`batched`): ``jax.vmap`` or the struct-of-arrays transformation of ``_soa.py``,
both with the batch as the LAST axis.  Chunking and devices are ``_parallel.py``'s.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ._plant import initial_rotors
from ._so3 import orthogonality_error
from ._soa import DEFAULT_DUP_COST, DEFAULT_MIN_FANOUT
from ._step import make_step
from ._types import FLAG_NONFINITE, FLAG_R_NOT_ROTATION, ROTATION_DRIFT_TOL, ControlOutput, State
from ._validate import input_flags

__all__ = [
    "StepInfo",
    "Summary",
    "Batch",
    "SoAFallbackWarning",
    "rollout",
    "rollout_lanes",
    "lane_period",
    "make_body",
    "check_block",
    "MAX_CHECK_EVERY",
    "batched",
    "trajectory_summary",
    "final_summary",
    "finite_state",
    "LAYOUTS",
]

LAYOUTS = ("soa", "vmap")


class StepInfo(NamedTuple):
    """One sample of a rollout, as a summary sees it (single vehicle).

    n: int32 step index (the sample is at t = n dt);  state: the State there;  out: the
    ControlOutput there, ``out.flags`` = every flag raised up to this sample;  segment, mode:
    the active segment and its flight mode;  finite: the step from this sample gave a finite
    state (at the final sample: the control there is finite);  params, gains: the vehicle's.
    """

    n: Any
    state: State
    out: ControlOutput
    segment: Any
    mode: Any
    finite: Any
    params: Any
    gains: Any


class Summary(NamedTuple):
    """What a rollout keeps: ``init(s0) -> S``, ``update(S, StepInfo) -> S``,
    ``finalize(S, StepInfo_final, records) -> result``; optional ``record(StepInfo) -> Y``
    (stored every ``save_every`` steps; ``records`` is None without it) and
    ``stop(S) -> bool`` (freeze the sample at the next block boundary: module docstring)."""

    init: Callable
    update: Callable
    finalize: Callable
    record: Callable | None = None
    stop: Callable | None = None


@dataclass(frozen=True)
class Batch:
    """How a rollout is batched: the batch is the LAST axis of every leaf of the state and
    of each argument marked batched (``maneuver``: the commands' params; ``params``,
    ``gains``).  ``layout``: ``"soa"`` (struct-of-arrays, the fast form on a CPU) or
    ``"vmap"``; ``min_fanout``, ``dup_cost``: (soa) materialize intermediates used at least
    ``min_fanout`` times whose recomputation in each consumer would cost at least
    ``dup_cost`` operations (``_soa.barriered``; ``min_fanout=0``: none).  Speed knobs only:
    results agree to rounding whatever they are."""

    layout: str = "soa"
    maneuver: bool = False
    params: bool = False
    gains: bool = False
    min_fanout: int = DEFAULT_MIN_FANOUT
    dup_cost: int = DEFAULT_DUP_COST

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        for name in ("min_fanout", "dup_cost"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 0:
                raise ValueError(f"{name} must be an int >= 0, got {val!r}")


class SoAFallbackWarning(UserWarning):
    """The struct-of-arrays transformation met a primitive it cannot batch; ``jax.vmap`` is
    used instead (same results, slower on a CPU)."""


def finite_state(s: State):
    """All of x, v, R, Omega (and the rotor thrusts, where the state has them) finite (a scalar bool)."""
    ok = jnp.all(jnp.isfinite(s.x)) & jnp.all(jnp.isfinite(s.v))
    ok = ok & jnp.all(jnp.isfinite(s.R)) & jnp.all(jnp.isfinite(s.omega))
    return ok if s.rotor is None else ok & jnp.all(jnp.isfinite(s.rotor))


def batched(
    fun, in_batched, layout: str = "soa", min_fanout: int = DEFAULT_MIN_FANOUT, dup_cost: int = DEFAULT_DUP_COST
):
    """``fun`` batched over the LAST axis of the arguments marked in ``in_batched`` (every
    output gets the batch last): the one place where batching is applied.

    ``"soa"`` uses the struct-of-arrays transformation; if it meets a primitive it cannot
    batch, a :class:`SoAFallbackWarning` names it and ``jax.vmap`` is used (the one
    fallback policy of the library)."""
    vm = jax.vmap(fun, in_axes=tuple(-1 if b else None for b in in_batched), out_axes=-1)
    if layout == "vmap":
        return vm
    from ._soa import Unsupported, soa_batch

    soa = soa_batch(fun, tuple(in_batched), min_fanout=min_fanout, dup_cost=dup_cost)

    def call(*args):
        try:
            return soa(*args)
        except Unsupported as err:
            warnings.warn(
                f"struct-of-arrays batching unavailable ({err}); using jax.vmap", SoAFallbackWarning, stacklevel=2
            )
            return vm(*args)

    return call


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def _finite_tree(tree):
    """All floating leaves of ``tree`` finite (a scalar bool; True for a tree without any)."""
    ok = jnp.asarray(True)
    for leaf in jax.tree_util.tree_leaves(tree):
        if jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
            ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


#: the longest block of steps between two checks (:func:`check_block`)
MAX_CHECK_EVERY = 16


def check_block(n_steps: int, save_every: int = 1, check_every: int | str | None = None) -> int:
    """The block length K of a rollout: ``check_every`` if given (validated); ``None`` (the
    default): 1, the checks and the freeze at every step; ``"auto"``: the largest K <=
    :data:`MAX_CHECK_EVERY` that divides ``n_steps`` and is a multiple or a divisor of
    ``save_every`` (pass ``save_every=1`` for a summary without records).

    Blocks (K > 1) are opt-in: with them XLA:CPU compiles the inner scan so that a sample's
    last bits can depend on the batch (chunk) width (measured: float32, up to 4.4e-7
    relative between chunks of 64 and 4096), which would break the guarantee that a sample's
    results do not depend on the chunk size or device count; at K = 1 they do not."""

    def fits(k):
        return n_steps % k == 0 and (k % save_every == 0 or save_every % k == 0)

    if check_every is None:
        return 1
    if check_every == "auto":
        return max(k for k in range(1, min(MAX_CHECK_EVERY, n_steps) + 1) if fits(k))
    if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 1 or not fits(check_every):
        raise ValueError(
            f"check_every must be a positive int dividing n_steps = {n_steps} and a multiple or a divisor of "
            f"save_every = {save_every}, got {check_every!r}"
        )
    return check_every


def rollout(
    maneuver,
    s0: State,
    params,
    gains,
    summary: Summary,
    *,
    dt: float,
    n_steps: int,
    integrator: str = "rk4",
    motor_limit: float | None = None,
    save_every: int = 1,
    remat: bool = False,
    batch: Batch | None = None,
    check_every: int | str | None = None,
):
    """Scan ``make_step(maneuver, dt, integrator, motor_limit)`` over ``n_steps`` steps from
    ``s0`` and return ``summary.finalize(...)`` (see the module docstring).

    Single vehicle when ``batch`` is None; otherwise the batch is the last axis (see
    :class:`Batch`).  ``check_every``: the block length K of the finiteness / drift checks
    and the freeze (:func:`check_block`; 1: at every step).  ``remat`` checkpoints the step
    (reverse-mode gradients then store one carry per step).  Pure and traceable: jit, grad,
    jvp and vmap it from outside (a frozen sample's derivative: the module docstring,
    "Derivatives of frozen samples").
    """
    rec = summary.record is not None
    se = int(save_every) if rec else 1
    K = check_block(n_steps, se, check_every)
    fast, vboundary, vrecord, vfinal, vinit, vflags0, vfinish = _pieces(
        summary, dt=dt, n_steps=n_steps, integrator=integrator, motor_limit=motor_limit, batch=batch
    )

    have = (False, False, False) if batch is None else (batch.params, batch.gains, batch.maneuver)

    def refast(pb, kb, mb):  # the step with params / gains / maneuver per sample (the derivative rule)
        if batch is None:
            return None
        b = dataclasses.replace(batch, params=pb, gains=kb, maneuver=mb)
        return _pieces(summary, dt=dt, n_steps=n_steps, integrator=integrator, motor_limit=motor_limit, batch=b)[0]

    block_of = _block(fast, vboundary, K, maneuver, remat, refast, have)
    m = max(K // se, 1)  # saved samples per block

    def block(carry, n0):
        carry, (parts, fix, nonfin) = block_of(carry, n0, params, gains)
        if not rec:
            return carry, None
        recs = []
        for j in range(m):  # the block's saved samples (j * se steps after its start)
            st, out, idx, mode, ok = jax.tree_util.tree_map(lambda a, j=j: a[j * se], parts)
            if j:  # a sample frozen in this block repeats the block-start sample from there on
                st0, out0, _, _, ok0 = jax.tree_util.tree_map(lambda a: a[0], parts)
                out0 = out0.replace(flags=out0.flags | jnp.where(nonfin, FLAG_NONFINITE, 0).astype(jnp.int32))
                st, out = _tree_where(fix, (st0, out0), (st, out))
                ok = jnp.where(fix, ok0 & ~nonfin, ok)
            recs.append(vrecord(n0 + j * se, st, out, idx, mode, ok, params, gains))
        return carry, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *recs)

    params, gains = _as_values((params, gains))  # never folded into the loop (see _as_values)
    s0 = initial_rotors(s0, params, motor_limit)  # a Plant with rotor dynamics: rotors at hover
    fl0 = vflags0(s0, params, gains).astype(jnp.int32)
    carry = (s0, fl0, vinit(s0), (fl0 & FLAG_NONFINITE) != 0)
    if K % se == 0:  # m saved samples per block
        carry, recs = lax.scan(block, carry, jnp.arange(n_steps // K, dtype=jnp.int32) * K)
        if rec:
            recs = jax.tree_util.tree_map(lambda a: a.reshape((a.shape[0] * a.shape[1],) + a.shape[2:]), recs)
    else:  # K divides se: one saved sample per se // K blocks

        def group(c, n0):
            c, rs = lax.scan(block, c, n0 + jnp.arange(se // K, dtype=jnp.int32) * K)
            return c, jax.tree_util.tree_map(lambda a: a[0, 0], rs)

        carry, recs = lax.scan(group, carry, jnp.arange(n_steps // se, dtype=jnp.int32) * se)
    sN, flN, ssN, _ = carry
    return vfinish(ssN, vfinal(sN, flN, maneuver, params, gains), recs)


def _block(fast, vboundary, K: int, maneuver, remat: bool = False, refast=None, have=(False, False, False)):
    """``block(carry, n0, params, gains) -> (carry, (parts, fix, nonfin))``: K steps without
    checks, then the checks and the freeze at the block end (the module docstring).  ``n0``:
    the block's first step index, a scalar, or one per lane, or the pair (the step's, the
    summary's per lane) (:func:`rollout_lanes`).  The one block of both time loops.

    ``refast``: None (no derivative rule: :func:`rollout_lanes`), or ``refast(pb, kb, mb)``,
    the step batched with params / gains / maneuver per sample where True (``None`` as
    ``refast`` returns for a single vehicle); ``have``: those of the rollout's batch.  The block then has the derivative rule of
    :func:`_drop_frozen`: a sample frozen at the block end gets no derivative from the block's
    steps (reverse-mode gradients stay finite; "Derivatives of frozen samples")."""

    def make(fast_):
        def stepper(man):
            def inner(carry, n, p, k):  # one step, no checks (a held sample's step result is discarded)
                s, fl, ss, hold = carry
                s, fl, ss, parts = fast_(s, fl, ss, hold, *n[:1], man, p, k, *n[1:])
                return (s, fl, ss, hold), parts

            return jax.checkpoint(inner) if remat else inner

        def block(carry, n0, params, gains, man):
            inner = stepper(man)
            # the block's start and end materialized: the step never fuses with the boundary, so it
            # compiles to the same code whatever K (a sample's values do not depend on K)
            carry = lax.optimization_barrier(carry)
            s0b, _, ss0b, hold = carry
            n0s = tuple(jnp.asarray(a, jnp.int32) for a in (n0 if isinstance(n0, tuple) else (n0,)))
            ns = tuple(a + jnp.arange(K, dtype=jnp.int32).reshape((K,) + (1,) * a.ndim) for a in n0s)
            (s1, fl1, ss1, _), parts = lax.scan(lambda c, n: inner(c, n, params, gains), carry, ns)
            s1, fl1, ss1 = lax.optimization_barrier((s1, fl1, ss1))
            s, fl, ss, frozen, fix, nonfin = vboundary(s0b, s1, fl1, ss0b, ss1, hold)
            return (s, fl, ss, frozen), (parts, fix, nonfin)

        return block

    raw = make(fast)
    if refast is None:
        return lambda carry, n0, params, gains: raw(carry, n0, params, gains, maneuver)
    # the maneuver's array leaves are arguments of the derivative rule (differentiable); the
    # rest of it (callables, Python numbers) stays closed over
    leaves, tdef = jax.tree_util.tree_flatten(maneuver)
    at = [i for i, a in enumerate(leaves) if hasattr(a, "__array__")]

    def with_man(blk):
        def run(carry, n0, params, gains, arrays):
            full = list(leaves)
            for i, a in zip(at, arrays):
                full[i] = a
            return blk(carry, n0, params, gains, jax.tree_util.tree_unflatten(tdef, full))

        return run

    safe = _drop_frozen(with_man(raw), lambda flags: with_man(make(refast(*flags) or fast)), have)
    arrays = [leaves[i] for i in at]
    return lambda carry, n0, params, gains: safe(carry, n0, params, gains, arrays)


def _drop_frozen(raw, raw_for, have=(False, False, False)):
    """``raw(carry, n0, params, gains, maneuver)`` (a block) with a derivative rule that gives
    a sample frozen at the block end (``carry[3]`` of the result) no derivative through the
    block's steps: every input tangent of such a sample is zeroed before the steps (for reverse
    mode), and its output tangents are replaced after them (for forward mode): the state's and
    the summary's by their block-start tangents, the records' by 0.  Without it, reverse mode multiplies the zero cotangent of the discarded
    (non-finite) trajectory by its non-finite partial derivatives, and 0 x inf = NaN reaches
    the gains of the whole batch.  The zeroing needs the freeze mask, known only after the
    block ran, so the rule runs the block once more (forward and reverse mode alike; the
    primal program is unchanged).  ``raw_for((pb, kb, mb))``: the block with params / gains /
    maneuver batched per sample where True; ``have``: those batched in ``raw`` (a shared
    argument with a tangent is given one copy per sample, so that its tangent can be zeroed
    per sample)."""
    from jax.custom_derivatives import SymbolicZero

    blk = jax.custom_jvp(raw)
    is_zero = lambda t: isinstance(t, SymbolicZero)  # noqa: E731

    def rule(primals, tangents):
        carry, n0, params, gains, man = primals
        out = raw(*primals)
        drop = out[0][3]  # frozen at the block end: (B,) batched, () single vehicle
        per_sample = jnp.ndim(drop) > 0
        width = jnp.shape(drop)[-1] if per_sample else None
        args = [carry, params, gains, man]
        targs = [tangents[0], tangents[2], tangents[3], tangents[4]]
        flags = [bool(h) for h in have]
        for i in (1, 2, 3):
            has_t = any(not is_zero(t) for t in jax.tree_util.tree_leaves(targs[i], is_leaf=is_zero))
            if per_sample and has_t and not flags[i - 1]:
                bc = lambda a: jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (width,))  # noqa: E731
                args[i] = jax.tree_util.tree_map(bc, args[i])
                targs[i] = jax.tree_util.tree_map(lambda t: t if is_zero(t) else bc(t), targs[i], is_leaf=is_zero)
                flags[i - 1] = True
        leaves, tdef = jax.tree_util.tree_flatten(args)
        tleaves = jax.tree_util.tree_leaves(targs, is_leaf=is_zero)
        at = [j for j, t in enumerate(tleaves) if not is_zero(t)]
        kill = lambda t: jnp.where(drop, jnp.zeros((), t.dtype), t)  # noqa: E731  (per sample: the last axis)
        block_b = raw_for(tuple(flags)) if tuple(flags) != tuple(bool(h) for h in have) else raw

        def g(*vals):
            full = list(leaves)
            for j, v in zip(at, vals):
                full[j] = v
            c, p, k, m = jax.tree_util.tree_unflatten(tdef, full)
            return block_b(c, n0, p, k, m)

        if not at:
            return out, jax.tree_util.tree_map(SymbolicZero.from_primal_value, out)
        _, t_out = jax.jvp(g, tuple(leaves[j] for j in at), tuple(kill(tleaves[j]) for j in at))
        # a frozen sample leaves the block with its block-start state and (as far as derivatives
        # go) its block-start summary; its records of the block carry none.  (The selects on both
        # sides: forward mode needs this one, reverse mode the one on the inputs above.)
        (t_s, t_fl, t_ss, t_fr), (t_parts, t_fix, t_nf) = t_out
        keep = lambda new, old: jnp.where(drop, _dense(old, new), new)  # noqa: E731
        t_s = jax.tree_util.tree_map(keep, t_s, tangents[0][0], is_leaf=is_zero)
        t_ss = jax.tree_util.tree_map(keep, t_ss, tangents[0][2], is_leaf=is_zero)
        t_parts = jax.tree_util.tree_map(lambda t: t if t.dtype == jax.dtypes.float0 else kill(t), t_parts)
        return out, ((t_s, t_fl, t_ss, t_fr), (t_parts, t_fix, t_nf))

    blk.defjvp(rule, symbolic_zeros=True)
    return blk


def _dense(t, like):
    """The tangent ``t`` as an array shaped like ``like`` (a SymbolicZero: zeros)."""
    from jax.custom_derivatives import SymbolicZero

    if isinstance(t, SymbolicZero):
        return jnp.zeros(jnp.shape(like), like.dtype)
    return jnp.broadcast_to(t, jnp.shape(like))


#: the longest period (steps) between two lane decisions of :func:`rollout_lanes`
MAX_LANE_PERIOD = 128


def lane_period(n_steps: int, K: int = 1) -> int:
    """The period D of :func:`rollout_lanes`: the largest multiple of the block length ``K``
    that divides ``n_steps`` and is at most ``max(MAX_LANE_PERIOD, K)``."""
    top = max(MAX_LANE_PERIOD, K)
    return max(d for d in range(K, min(top, n_steps) + 1, K) if n_steps % d == 0)


def rollout_lanes(
    maneuver,
    s0: State,
    params,
    gains,
    summary: Summary,
    *,
    lanes: int,
    dt: float,
    n_steps: int,
    integrator: str = "rk4",
    motor_limit: float | None = None,
    batch: Batch,
    decide: Callable | None = None,
    decide_args: tuple = (),
    check_every: int | str | None = None,
    time_invariant: bool = False,
    valid=None,
):
    """The rollouts of C samples (``s0`` with the batch C LAST, as :func:`rollout` batched)
    on ``lanes`` lanes that refill: a lane whose sample is done takes the next sample of
    the C, with its own clock (step index per lane), so the work is the sum of the samples'
    decision times rather than C x ``n_steps``.  Returns ``(result, decided_step,
    steps_run)``: ``summary.finalize``'s result for the C samples (batch last), the step at
    which each was decided early as converged (-1: not decided early) and the steps each
    sample ran (int32; ``n_steps`` for one that ran the whole horizon).

    A sample is done at a decision time (every :func:`lane_period` steps, a multiple of the
    block length) when (a) it reached ``n_steps``; (b) ``summary.stop`` holds (terminal: the
    summary must not change after that, as the basin study's does not; the state is the one
    the full-horizon rollout holds); or (c) ``decide(state, out, summary_state, p, k,
    *decide_args)`` (single vehicle; ``out`` the ControlOutput at that sample) says the
    summary's result at ``n_steps`` is known already.  Its result is then
    ``summary.finalize`` of its summary state with the final sample (control recomputed at
    n = ``n_steps``) taken at its present state.  Inputs: the summary has no ``record``;
    ``batch.params`` / ``batch.gains``: one vehicle per sample (gathered per lane);
    ``batch.maneuver`` is not supported.  Every sample runs the steps of :func:`rollout`
    (the same block), so for a sample not decided early every value equals the
    full-horizon rollout's (tests/test_lanes.py compares them bit for bit).

    ``time_invariant``: the caller states that the maneuver's command does not depend on
    time (a constant command); the step is then given one common step index for all lanes
    (its result does not depend on it) and only the summary sees each lane's own, which
    keeps the step's program that of :func:`rollout` (a per-lane time made it ~20 % slower).

    ``valid``: None (every sample is run), or a boolean (C,) mask: the samples where it is
    False (a caller's padding) are never run and take no lane; their slots of the result hold
    zeros, ``decided_step`` -1 and ``steps_run`` 0.  The lanes take the valid samples in
    order.
    """
    if summary.record is not None:
        raise ValueError("rollout_lanes: a summary with records (save_every) cannot refill lanes")
    if batch is None or batch.maneuver:
        raise ValueError("rollout_lanes needs a Batch without a batched maneuver")
    K = check_block(n_steps, 1, check_every)
    D = lane_period(n_steps, K)
    pb, kb = batch.params, batch.gains
    fast, vboundary, _, vfinal, vinit, vflags0, vfinish = _pieces(
        summary,
        dt=dt,
        n_steps=n_steps,
        integrator=integrator,
        motor_limit=motor_limit,
        batch=batch,
        lane_clock="summary" if time_invariant else True,
    )
    block = _block(fast, vboundary, K, maneuver)
    one = lambda f, ax: batched(f, ax, batch.layout, 0)  # noqa: E731
    vstop = one(summary.stop, (True,)) if summary.stop is not None else None
    vdecide = None
    if decide is not None:

        def dec(s, ss, n, p, k, *a):
            out = make_step(maneuver, dt, integrator, motor_limit).sample(s, n, p, k)[0]
            return decide(s, out, ss, p, k, *a)

        vdecide = one(dec, (True, True, True, pb, kb) + (False,) * len(decide_args))

    C = jax.tree_util.tree_leaves(s0)[0].shape[-1]
    L = int(min(max(int(lanes), 1), C))
    params, gains = _as_values((params, gains))
    s0 = initial_rotors(s0, params, motor_limit)
    fl0 = vflags0(s0, params, gains).astype(jnp.int32)
    ss0 = vinit(s0)
    take = lambda t, i: jax.tree_util.tree_map(lambda a: jnp.take(a, i, axis=-1), t)  # noqa: E731
    if valid is None:  # the queue: positions 0 .. n_run - 1 of the C, in order
        n_run, slot = C, lambda q: q
    else:  # the valid samples first (in order); the rest are never taken
        valid = jnp.asarray(valid, bool)
        order = jnp.argsort(~valid, stable=True).astype(jnp.int32)
        n_run = jnp.sum(valid, dtype=jnp.int32)
        slot = lambda q: jnp.take(order, jnp.minimum(q, C - 1))  # noqa: E731

    def load(ids, fresh, lane):  # lanes where `fresh` take queue positions ids (>= n_run: idle, held)
        g = slot(jnp.minimum(ids, C - 1))
        new = (
            take(s0, g),
            take(fl0, g),
            take(ss0, g),
            take(params, g) if pb else params,
            take(gains, g) if kb else gains,
        )
        if lane is None:
            s, fl, ss, p, k = new
            n = jnp.zeros(L, jnp.int32)
        else:
            s, fl, ss, p, k, n = lane
            s, fl, ss = _tree_where(fresh, new[:3], (s, fl, ss))
            p = _tree_where(fresh, new[3], p) if pb else p
            k = _tree_where(fresh, new[4], k) if kb else k
            n = jnp.where(fresh, 0, n)
        return s, fl, ss, p, k, n

    sid = jnp.arange(L, dtype=jnp.int32)
    s, fl, ss, p, k, n = load(sid, None, None)
    sid = jnp.where(sid < n_run, sid, C)  # lanes without a sample (fewer valid samples than lanes)
    hold = ((fl & FLAG_NONFINITE) != 0) | (sid >= C)
    res_shape = jax.eval_shape(lambda: vfinish(ss, vfinal(s, fl, maneuver, p, k), None))
    buf = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape[:-1] + (C,), a.dtype), res_shape)
    # the carry holds the per-lane params / gains only where they are per sample (shared ones
    # stay closed over, as in rollout)
    pk = (p if pb else None, k if kb else None)
    bufs = (buf, jnp.full((C,), -1, jnp.int32), jnp.zeros((C,), jnp.int32))
    carry = ((s, fl, ss, hold), pk, n, sid, jnp.minimum(jnp.asarray(L, jnp.int32), n_run), bufs)

    def cond(c):
        return jnp.any(c[3] < C)

    def body(c):
        (s, fl, ss, hold), (pl, kl), n, sid, nxt, (buf, dstep, srun) = c
        p = pl if pb else params
        k = kl if kb else gains
        active = sid < C
        offs = jnp.arange(D // K, dtype=jnp.int32) * K
        xs = n[None, :] + offs[:, None]
        if time_invariant:  # the step's index: any common one; the summary's: the lane's
            xs = (offs, xs)
        (s, fl, ss, hold), _ = lax.scan(lambda cc, n0: block(cc, n0, p, k), (s, fl, ss, hold), xs)
        n = n + D
        finished = n >= n_steps
        terminal = vstop(ss) if vstop is not None else jnp.zeros(L, bool)
        early = jnp.zeros(L, bool) if vdecide is None else vdecide(s, ss, n, p, k, *decide_args)
        early = early & ~finished & ~terminal
        done = active & (finished | terminal | early)
        res = vfinish(ss, vfinal(s, fl, maneuver, p, k), None)
        at = jnp.where(done, slot(sid), C)  # C: out of bounds, dropped
        buf = jax.tree_util.tree_map(lambda b, r: b.at[..., at].set(r, mode="drop"), buf, res)
        dstep = dstep.at[at].set(jnp.where(early, n, -1), mode="drop")
        srun = srun.at[at].set(n, mode="drop")
        new = jnp.where(done, nxt + jnp.cumsum(done, dtype=jnp.int32) - 1, sid)
        new = jnp.where(new < n_run, new, C)
        nxt = nxt + jnp.sum(done, dtype=jnp.int32)
        s, fl, ss, p, k, n = load(new, done, (s, fl, ss, p, k, n))
        hold = jnp.where(done, (fl & FLAG_NONFINITE) != 0, hold) | (new >= C)
        return (s, fl, ss, hold), (p if pb else None, k if kb else None), n, new, nxt, (buf, dstep, srun)

    return lax.while_loop(cond, body, carry)[5]


def _as_values(tree):
    """``tree`` with every array leaf passed through ``lax.optimization_barrier``: the params and
    gains enter the time loop as values even when they are constants of the traced program (a
    ``jax.jit`` closing over them).  Folded into the loop as constants, they made XLA's CPU
    code for the struct-of-arrays layout about a thousand times slower (jax 0.10.2; the test
    ``test_closed_over_params_run_as_fast_as_arguments``); as values the program is the one
    ``simulate_batch`` compiles.  Python scalars are left as they are."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    at = [i for i, a in enumerate(leaves) if hasattr(a, "__array__")]  # jax and NumPy arrays, tracers
    if at:
        vals = lax.optimization_barrier([jnp.asarray(leaves[i]) for i in at])
        for i, v in zip(at, vals):
            leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _single_pieces(summary: Summary, dt, n_steps, integrator, motor_limit):
    """The single-vehicle pieces of a rollout: ``fast`` (one step, no checks), ``boundary``
    (the checks and the freeze at a block boundary), ``record_of``, ``final``, ``flags0``."""

    def fast(s, fl, ss, hold, n, man, p, k, *n_lane):
        # n_lane (rollout_lanes with a time-invariant command): the summary's clock, one per lane,
        # while the step itself is given n (its result does not depend on it)
        step = make_step(man, dt, integrator, motor_limit)
        s_next, out, idx, mode = step(s, n, p, k)
        fl = fl | out.flags
        ok = finite_state(s_next)  # for summaries that read info.finite (dead code otherwise)
        out = out.replace(flags=fl)
        ni = n_lane[0] if n_lane else n
        ss = summary.update(ss, StepInfo(n=ni, state=s, out=out, segment=idx, mode=mode, finite=ok, params=p, gains=k))
        parts = (s, out, idx, mode, ok) if summary.record is not None else None
        return _tree_where(hold, s, s_next), fl, ss, parts

    def boundary(s0b, s1, fl, ss0b, ss1, hold):
        ok = finite_state(s1)
        drift = orthogonality_error(s1.R) > ROTATION_DRIFT_TOL
        fl = (
            fl
            | jnp.where(ok, 0, FLAG_NONFINITE).astype(jnp.int32)
            | jnp.where(drift, FLAG_R_NOT_ROTATION, 0).astype(jnp.int32)
        )
        nonfin = (fl & FLAG_NONFINITE) != 0
        frozen = hold | nonfin
        if summary.stop is not None:
            frozen = frozen | summary.stop(ss1)
        ss = _tree_where(_finite_tree(ss1), ss1, ss0b)
        return _tree_where(frozen, s0b, s1), fl, ss, frozen, frozen & ~hold, nonfin

    def record_of(n, s, out, idx, mode, ok, p, k):
        return summary.record(StepInfo(n=n, state=s, out=out, segment=idx, mode=mode, finite=ok, params=p, gains=k))

    def final(s, fl, man, p, k):
        step = make_step(man, dt, integrator, motor_limit)
        out, idx, mode = step.sample(s, n_steps, p, k)
        fl = fl | out.flags
        ok = jnp.isfinite(out.f) & jnp.all(jnp.isfinite(out.M)) & jnp.isfinite(out.Psi)
        return StepInfo(
            n=jnp.asarray(n_steps, jnp.int32),
            state=s,
            out=out.replace(flags=fl),
            segment=idx,
            mode=mode,
            finite=ok,
            params=p,
            gains=k,
        )

    def flags0(s, p, k):
        return input_flags(s, p, k)

    return fast, boundary, record_of, final, flags0


def _pieces(
    summary: Summary,
    *,
    dt,
    n_steps,
    integrator="rk4",
    motor_limit=None,
    batch: Batch | None = None,
    lane_clock: bool = False,
):
    """The pieces :func:`rollout` scans, batched as ``batch`` says: ``(fast, boundary,
    record, final, init, flags0, finish)``.  ``lane_clock``: the step index is one per lane
    (batched), as :func:`rollout_lanes` needs."""
    fast, boundary, record_of, final, flags0 = _single_pieces(summary, dt, n_steps, integrator, motor_limit)

    def finish(ss, fin, recs):
        return summary.finalize(ss, fin, recs)

    b = batch
    if b is None:
        return fast, boundary, record_of, final, summary.init, flags0, finish
    mb, pb, kb = b.maneuver, b.params, b.gains
    if lane_clock == "summary":  # the step at a common n, the summary at each lane's own
        vfast = batched(fast, (True, True, True, True, False, mb, pb, kb, True), b.layout, b.min_fanout, b.dup_cost)
    else:
        vfast = batched(
            fast, (True, True, True, True, bool(lane_clock), mb, pb, kb), b.layout, b.min_fanout, b.dup_cost
        )
    # the once-per-block and once-per-rollout pieces in the same layout (no materialization
    # pass): element-wise over the batch, so a sample's result does not depend on the batch
    # size or chunking
    one = lambda f, ax: batched(f, ax, b.layout, 0)  # noqa: E731
    vboundary = one(boundary, (True,) * 6)
    vrecord = one(record_of, (False, True, True, True, True, True, pb, kb))
    vfinal = one(final, (True, True, mb, pb, kb))
    vinit = one(summary.init, (True,))
    vflags0 = one(flags0, (True, pb, kb))

    def vfinish(ss, fin, recs):  # the summary's finalize is single-vehicle too
        if recs is None:
            return one(lambda a, f: summary.finalize(a, f, None), (True, True))(ss, fin)
        # stored records (time first): concatenation only, so jax.vmap (the struct-of-arrays
        # form would split every sample of every component into its own array)
        return jax.vmap(summary.finalize, in_axes=-1, out_axes=-1)(ss, fin, recs)

    return vfast, vboundary, vrecord, vfinal, vinit, vflags0, vfinish


def make_body(
    summary: Summary, *, dt: float, n_steps: int, integrator: str = "rk4", motor_limit=None, batch: Batch | None = None
):
    """One step with the checks and the freeze of a block of one step (``check_every=1``),
    batched as ``batch`` says: ``(body, final, init, flags0, finish)`` with ``body(s, flags,
    summary_state, n, maneuver, p, k) -> (s, flags, summary_state, record)``.  (Benchmarks
    compile ``body`` alone to measure one step; :func:`rollout` scans the same pieces.)"""
    fast, boundary, record_of, final, flags0 = _single_pieces(summary, dt, n_steps, integrator, motor_limit)
    hold_of = lambda fl: (fl & FLAG_NONFINITE) != 0  # noqa: E731  (frozen before: FLAG_NONFINITE is sticky)

    def body(s, fl, ss, n, man, p, k):
        hold = hold_of(fl)
        s1, fl1, ss1, parts = fast(s, fl, ss, hold, n, man, p, k)
        s, fl, ss, _, _, _ = boundary(s, s1, fl1, ss, ss1, hold)
        rec = record_of(n, *parts, p, k) if parts is not None else None
        return s, fl, ss, rec

    _, _, _, vfinal, vinit, vflags0, vfinish = _pieces(
        summary, dt=dt, n_steps=n_steps, integrator=integrator, motor_limit=motor_limit, batch=batch
    )
    if batch is None:
        return body, vfinal, vinit, vflags0, vfinish
    b = batch
    vbody = batched(body, (True, True, True, False, b.maneuver, b.params, b.gains), b.layout, b.min_fanout, b.dup_cost)
    return vbody, vfinal, vinit, vflags0, vfinish


# --------------------------------------------------------------------------------------
# the two summaries of the simulator itself


def trajectory_summary() -> Summary:
    """Every ``save_every``-th sample and the final one: ``finalize`` returns
    ``(n, states, modes, segments, outs)`` with time first (then the batch last, when
    batched), which ``simulate`` / ``simulate_batch`` wrap in a ``Trajectory``."""

    def record(info: StepInfo):
        return info.state, info.out, info.segment, info.mode, info.n

    def finalize(_, fin: StepInfo, recs):  # single vehicle: records (N, ...) and the final sample
        ss, outs, idxs, modes, ns = recs

        def cat(a, b):
            return jnp.concatenate([a, jnp.asarray(b)[None]], axis=0)

        states = jax.tree_util.tree_map(cat, ss, fin.state)
        outs = jax.tree_util.tree_map(cat, outs, fin.out)
        n = cat(ns, fin.n)
        return n, states, cat(modes, fin.mode), cat(idxs, fin.segment), outs

    return Summary(init=lambda s0: (), update=lambda ss, info: ss, finalize=finalize, record=record)


def final_summary() -> Summary:
    """The state, control output and flags at ``t_final`` only (memory independent of the horizon)."""
    return Summary(init=lambda s0: (), update=lambda ss, info: ss, finalize=lambda ss, fin, recs: fin)
