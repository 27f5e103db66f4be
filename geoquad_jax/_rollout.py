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

One policy for non-finite values, here and only here: when a step gives a non-finite
state, the sample is **frozen** (its state is held at the last finite value for the rest
of the horizon) and ``FLAG_NONFINITE`` is set in its flags from the next sample on; a
summary's ``stop`` freezes it the same way.  Nothing non-finite reaches a summary's
statistics or a saved trajectory.

Batching is applied to the single-vehicle step from outside, at one place
(:func:`batched`): ``jax.vmap`` or the struct-of-arrays transformation of ``_soa.py``,
both with the batch as the LAST axis.  Chunking and devices are ``_parallel.py``'s.
"""

from __future__ import annotations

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
    "make_body",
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
    ``stop(S) -> bool`` (freeze the sample from the next step on)."""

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
):
    """Scan ``make_step(maneuver, dt, integrator, motor_limit)`` over ``n_steps`` steps from
    ``s0`` and return ``summary.finalize(...)`` (see the module docstring).

    Single vehicle when ``batch`` is None; otherwise the batch is the last axis (see
    :class:`Batch`).  ``remat`` checkpoints the step (reverse-mode gradients then store one
    carry per step).  Pure and traceable: jit, grad, jvp and vmap it from outside.
    """
    vbody, vfinal, vinit, vflags0, vfinish = make_body(
        summary, dt=dt, n_steps=n_steps, integrator=integrator, motor_limit=motor_limit, batch=batch
    )

    def scan_step(carry, n):
        s, fl, ss = carry
        s, fl, ss, rec = vbody(s, fl, ss, n, maneuver, params, gains)
        return (s, fl, ss), rec

    if remat:
        scan_step = jax.checkpoint(scan_step)
    s0 = initial_rotors(s0, params, motor_limit)  # a Plant with rotor dynamics: rotors at hover
    carry = (s0, vflags0(s0, params, gains).astype(jnp.int32), vinit(s0))
    if summary.record is None or save_every == 1:
        carry, recs = lax.scan(scan_step, carry, jnp.arange(n_steps, dtype=jnp.int32))
    else:

        def block(c, n0):
            c, rs = lax.scan(scan_step, c, n0 + jnp.arange(save_every, dtype=jnp.int32))
            return c, jax.tree_util.tree_map(lambda a: a[0], rs)

        carry, recs = lax.scan(block, carry, jnp.arange(n_steps // save_every, dtype=jnp.int32) * save_every)
    sN, flN, ssN = carry
    return vfinish(ssN, vfinal(sN, flN, maneuver, params, gains), recs)


def make_body(
    summary: Summary, *, dt: float, n_steps: int, integrator: str = "rk4", motor_limit=None, batch: Batch | None = None
):
    """The pieces :func:`rollout` scans, batched as ``batch`` says: ``(body, final, init,
    flags0, finish)`` with ``body(s, flags, summary_state, n, maneuver, p, k) -> (s, flags,
    summary_state, record)`` one step with the freeze policy.  (Benchmarks compile ``body``
    alone to measure one step.)"""
    b = batch
    mb, pb, kb = (b.maneuver, b.params, b.gains) if b is not None else (False, False, False)

    def body(s, fl, ss, n, man, p, k):
        step = make_step(man, dt, integrator, motor_limit)
        s_next, out, idx, mode = step(s, n, p, k)
        fl = fl | out.flags
        ok = finite_state(s_next)
        info = StepInfo(n=n, state=s, out=out.replace(flags=fl), segment=idx, mode=mode, finite=ok, params=p, gains=k)
        ss = summary.update(ss, info)
        # what the step did to the state shows from the next sample on
        drift = orthogonality_error(s_next.R) > ROTATION_DRIFT_TOL
        fl = (
            fl
            | jnp.where(ok, 0, FLAG_NONFINITE).astype(jnp.int32)
            | jnp.where(drift, FLAG_R_NOT_ROTATION, 0).astype(jnp.int32)
        )
        frozen = (fl & FLAG_NONFINITE) != 0
        if summary.stop is not None:
            frozen = frozen | summary.stop(ss)
        rec = summary.record(info) if summary.record is not None else None
        return _tree_where(frozen, s, s_next), fl, ss, rec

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

    def finish(ss, fin, recs):
        return summary.finalize(ss, fin, recs)

    if b is None:
        vbody, vfinal, vinit, vflags0, vfinish = body, final, summary.init, flags0, finish
    else:
        on = (True, True, True, False, mb, pb, kb)
        vbody = batched(body, on, b.layout, b.min_fanout, b.dup_cost)
        # the once-per-rollout pieces in the same layout (no materialization pass): element-wise
        # over the batch, so a sample's result does not depend on the batch size or chunking
        one = lambda f, ax: batched(f, ax, b.layout, 0)  # noqa: E731
        vfinal = one(final, (True, True, mb, pb, kb))
        vinit = one(summary.init, (True,))
        vflags0 = one(flags0, (True, pb, kb))

        def vfinish(ss, fin, recs):  # the summary's finalize is single-vehicle too
            if recs is None:
                return one(lambda a, f: summary.finalize(a, f, None), (True, True))(ss, fin)
            # stored records (time first): concatenation only, so jax.vmap (the struct-of-arrays
            # form would split every sample of every component into its own array)
            return jax.vmap(summary.finalize, in_axes=-1, out_axes=-1)(ss, fin, recs)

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
