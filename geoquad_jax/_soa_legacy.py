"""Struct-of-arrays batching: a jaxpr transformation of the single-vehicle code.

``soa_vmap(fun)`` batches a single-vehicle function the way ``jax.vmap`` does, with the
batch as the LAST axis of every batched input and output, but it also guarantees the
struct-of-arrays layout inside: the function is traced once for one vehicle, and every
equation whose inputs depend on the batch is rewritten component by component, so a
``(3, 3)`` matrix becomes nine flat ``(B,)`` arrays and ``A @ x`` becomes nine multiplies
and six adds on them.  Equations that do not depend on the batch (the reference sample of
the command, the segment switch, constants) are bound unchanged, once for the batch.

Why not ``jax.vmap``: its batching rules move the batch axis to the front of ``stack``,
``concatenate`` and ``reduce`` results, so XLA:CPU sees ``f32[B, 3]`` arrays with the
batch as the MAJOR dimension, reductions over a minor axis of length 3 and hundreds of
transposes (benchmarks/NOTES.md).  The equations are still the readable single-vehicle
code of ``controllers/``, ``_dynamics.py`` and ``_integrators.py``: nothing here knows
about quadrotors.

Supported: element-wise ``lax`` primitives, the structural ones (broadcast, reshape,
squeeze, slice, concatenate, stack, transpose, rev), reductions, ``dot_general``, nested
``jit`` / custom-derivative calls (inlined: differentiating the result differentiates
the primal code) and ``cond`` / ``switch`` with an index that does not depend on the
batch.  Anything else raises :class:`Unsupported` (a ``NotImplementedError``);
``simulate_batch`` then falls back to ``jax.vmap`` with a warning.

``simulate_batch`` (below) is the public batched entry point built on it: chunks of the
batch scanned over time one after the other, sharded over local devices.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax import lax








__all__ = ["simulate_batch", "BatchFinal", "soa_vmap", "soa_batch", "Unsupported", "COMPILER_OPTIONS"]


class Unsupported(NotImplementedError):
    """A primitive the component-wise transformation does not handle."""


_ELEMENTWISE = {
    "add", "sub", "mul", "div", "neg", "max", "min", "abs", "sign", "sqrt", "rsqrt", "cbrt",
    "exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "asin", "acos", "atan",
    "atan2", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "logistic", "pow",
    "integer_pow", "square", "select_n", "eq", "ne", "lt", "le", "gt", "ge", "and", "or",
    "not", "xor", "convert_element_type", "floor", "ceil", "round", "is_finite", "rem",
    "clamp", "copy", "copy_p", "reduce_precision", "erf", "erfc", "erf_inv", "lgamma",
    "digamma", "nextafter", "imag", "real", "conj", "stop_gradient", "optimization_barrier",
}


class _Ctx:
    def __init__(self, batch: int):
        self.B = batch

    def full(self, e):
        """An element as a ``(B,)`` array."""
        if jnp.ndim(e) == 1:
            return e
        return jnp.broadcast_to(e, (self.B,))


def _is_b(v) -> bool:
    return isinstance(v, np.ndarray) and v.dtype == object


def _to_obj(x) -> np.ndarray:
    """An unbatched array as an object array of its scalar elements."""
    x = jnp.asarray(x)
    out = np.empty(x.shape, dtype=object)
    if x.ndim == 0:
        out[()] = x
        return out
    flat = jnp.reshape(x, (-1,))
    for i, idx in enumerate(np.ndindex(x.shape)):
        out[idx] = flat[i]
    return out


def _wrap0(e) -> np.ndarray:
    out = np.empty((), dtype=object)
    out[()] = e
    return out


def _ew(ctx, prim, params, args):
    objs = [a if _is_b(a) else _to_obj(a) for a in args]
    shape = np.broadcast_shapes(*[o.shape for o in objs])
    objs = [np.broadcast_to(o, shape) for o in objs]
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(shape):
        es = [o[idx] for o in objs]
        if any(jnp.ndim(e) == 1 for e in es):
            es = [ctx.full(e) for e in es]
        r = prim.bind(*es, **params)
        out[idx] = r[0] if prim.multiple_results else r
    return out


def _reduce(a, axes, fn):
    axes = tuple(sorted(axes))
    keep = [d for d in range(a.ndim) if d not in axes]
    t = a.transpose(keep + list(axes))
    kshape = tuple(a.shape[d] for d in keep)
    t = t.reshape(kshape + (-1,))
    out = np.empty(kshape, dtype=object)
    for idx in np.ndindex(kshape):
        out[idx] = functools.reduce(fn, list(t[idx]))
    return out


def _bcast_in_dim(a, shape, bdims):
    inter = [1] * len(shape)
    for i, d in enumerate(bdims):
        inter[d] = a.shape[i]
    return np.broadcast_to(a.reshape(inter), tuple(shape))


def _dot_general(ctx, a, b, params):
    (ca, cb), (ba, bb) = params["dimension_numbers"]
    a = a if _is_b(a) else _to_obj(a)
    b = b if _is_b(b) else _to_obj(b)
    fa = [d for d in range(a.ndim) if d not in ca and d not in ba]
    fb = [d for d in range(b.ndim) if d not in cb and d not in bb]
    at = a.transpose(list(ba) + fa + list(ca))
    bt = b.transpose(list(bb) + fb + list(cb))
    bshape = tuple(a.shape[d] for d in ba)
    fas = tuple(a.shape[d] for d in fa)
    fbs = tuple(b.shape[d] for d in fb)
    nc = int(np.prod([a.shape[d] for d in ca], dtype=int))
    at = at.reshape(bshape + fas + (nc,))
    bt = bt.reshape(bshape + fbs + (nc,))
    out = np.empty(bshape + fas + fbs, dtype=object)
    for bi in np.ndindex(bshape):
        for i in np.ndindex(fas):
            for j in np.ndindex(fbs):
                terms = [at[bi + i + (c,)] * bt[bi + j + (c,)] for c in range(nc)]
                out[bi + i + j] = functools.reduce(lambda x, y: x + y, terms) if terms else 0.0
    return out


def _eval(ctx, jaxpr, consts, args):
    env = {}

    def read(v):
        if isinstance(v, jex.core.Literal):
            return v.val
        return env[v]

    def write(v, val):
        if not isinstance(v, jex.core.DropVar):
            env[v] = val

    for v, c in zip(jaxpr.constvars, consts):
        write(v, c)
    for v, a in zip(jaxpr.invars, args):
        write(v, a)
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        outs = _eval_eqn(ctx, eqn, ins)
        if not eqn.primitive.multiple_results:
            outs = [outs]
        for v, o in zip(eqn.outvars, outs):
            write(v, o)
    return [read(v) for v in jaxpr.outvars]


def _eval_eqn(ctx, eqn, ins):
    prim = eqn.primitive
    name = prim.name
    params = eqn.params
    if not any(_is_b(a) for a in ins):
        return prim.bind(*ins, **params)
    if name in ("jit", "pjit", "closed_call", "core_call", "remat", "checkpoint"):
        j = params.get("jaxpr", params.get("call_jaxpr"))
        if isinstance(j, jex.core.ClosedJaxpr):
            return _eval(ctx, j.jaxpr, j.consts, ins)
        return _eval(ctx, j, (), ins)
    if name in ("custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr"):
        j = params.get("call_jaxpr", params.get("fun_jaxpr"))
        return _eval(ctx, j.jaxpr, j.consts, ins)
    if name in _ELEMENTWISE:
        if name == "optimization_barrier":
            flat, tree = _flatten_vals(ctx, ins)
            flat = list(lax.optimization_barrier(tuple(flat)))
            return _unflatten_vals(tree, flat)
        return _ew(ctx, prim, params, ins)
    a = ins[0]
    if not _is_b(a) and name not in ("concatenate", "stack", "dot_general", "cond", "select_n"):
        a = _to_obj(a)
    if name == "broadcast_in_dim":
        return _bcast_in_dim(a, params["shape"], params["broadcast_dimensions"])
    if name == "reshape":
        if params.get("dimensions") not in (None, ()):
            raise Unsupported("reshape with dimensions")
        return a.reshape(params["new_sizes"])
    if name == "squeeze":
        return np.squeeze(a, axis=tuple(params["dimensions"])) if params["dimensions"] else a
    if name == "expand_dims":
        return np.expand_dims(a, tuple(params["dimensions"]))
    if name == "transpose":
        return a.transpose(params["permutation"])
    if name == "rev":
        return np.flip(a, axis=tuple(params["dimensions"]))
    if name == "slice":
        st = params["strides"] or (1,) * a.ndim
        sl = tuple(slice(s, e, k) for s, e, k in zip(params["start_indices"], params["limit_indices"], st))
        return a[sl].copy()
    if name == "concatenate":
        objs = [x if _is_b(x) else _to_obj(x) for x in ins]
        return np.concatenate(objs, axis=params["dimension"])
    if name == "stack":
        objs = [x if _is_b(x) else _to_obj(x) for x in ins]
        return np.stack(objs, axis=params.get("axis", params.get("dimension", 0)))
    if name in ("reduce_sum", "reduce_max", "reduce_min", "reduce_and", "reduce_or", "reduce_prod"):
        fn = {
            "reduce_sum": lambda x, y: x + y,
            "reduce_prod": lambda x, y: x * y,
            "reduce_max": jnp.maximum,
            "reduce_min": jnp.minimum,
            "reduce_and": jnp.logical_and,
            "reduce_or": jnp.logical_or,
        }[name]
        return _reduce(a, params["axes"], fn)
    if name == "dot_general":
        return _dot_general(ctx, ins[0], ins[1], params)
    if name == "cond":
        return _cond(ctx, ins, params)
    raise Unsupported(f"soa_vmap: primitive {name!r} on batched operands")


def _flatten_vals(ctx, vals):
    """Object arrays -> flat list of (B,) arrays, with a structure to rebuild them."""
    flat, tree = [], []
    for v in vals:
        if _is_b(v):
            tree.append(("b", v.shape, len(flat)))
            flat.extend(ctx.full(e) for e in v.reshape(-1))
        else:
            tree.append(("u", None, len(flat)))
            flat.append(v)
    return flat, tree


def _unflatten_vals(tree, flat):
    out = []
    for kind, shape, i in tree:
        if kind == "u":
            out.append(flat[i])
        else:
            n = math.prod(shape)
            o = np.empty((n,), dtype=object)
            for j in range(n):
                o[j] = flat[i + j]
            out.append(o.reshape(shape))
    return out


def _cond(ctx, ins, params):
    index, ops = ins[0], ins[1:]
    if _is_b(index):
        raise Unsupported("cond/switch with a batched index")
    flat, tree = _flatten_vals(ctx, ops)
    branches = params["branches"]
    out_avals = branches[0].out_avals

    def make(br):
        def f(*fl):
            vals = _unflatten_vals(tree, list(fl))
            outs = _eval(ctx, br.jaxpr, br.consts, vals)
            res = []
            for o, av in zip(outs, out_avals):
                o = o if _is_b(o) else _to_obj(jnp.broadcast_to(jnp.asarray(o, av.dtype), av.shape))
                res.extend(ctx.full(jnp.asarray(e, av.dtype)) for e in o.reshape(-1))
            return tuple(res)

        return f

    res = lax.switch(index, [make(b) for b in branches], *flat)
    outs, i = [], 0
    for av in out_avals:
        n = math.prod(av.shape)
        o = np.empty((n,), dtype=object)
        for j in range(n):
            o[j] = res[i + j]
        i += n
        outs.append(o.reshape(av.shape))
    return outs


def _split_in(ctx, x):
    """A batched input (batch last) -> object array of (B,) slices."""
    x = jnp.asarray(x)
    shape = x.shape[:-1]
    out = np.empty(shape, dtype=object)
    flat = jnp.reshape(x, (-1, x.shape[-1]))
    for i, idx in enumerate(np.ndindex(shape)):
        out[idx] = flat[i]
    return out


def _join_out(ctx, o, aval):
    if not _is_b(o):
        o = jnp.asarray(o, aval.dtype)
        return jnp.broadcast_to(o[..., None], aval.shape + (ctx.B,))
    elems = [ctx.full(jnp.asarray(e, aval.dtype)) for e in o.reshape(-1)]
    if not elems:
        return jnp.zeros(aval.shape + (ctx.B,), aval.dtype)
    return jnp.reshape(jnp.stack(elems), aval.shape + (ctx.B,))


def soa_vmap(fun, in_batched):
    """``jax.vmap(fun, in_axes=-1, out_axes=-1)`` in struct-of-arrays form.

    ``in_batched``: a tuple of bools, one per positional argument (each a pytree): True
    where that argument carries the batch as the last axis of every leaf, False where
    it is shared by the batch.  Every output leaf gets the batch as its last axis.
    Raises :class:`Unsupported` for primitives outside the supported set.
    """

    def wrapped(*args):
        if len(args) != len(in_batched):
            raise TypeError(f"expected {len(in_batched)} arguments, got {len(args)}")
        sizes = set()
        singles = []
        for a, b in zip(args, in_batched):
            if b:
                leaves = jax.tree_util.tree_leaves(a)
                for leaf in leaves:
                    if jnp.ndim(leaf) < 1:
                        raise ValueError("a batched argument's leaves need the batch as their last axis")
                    sizes.add(jnp.shape(leaf)[-1])
                singles.append(
                    jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x)[:-1], jnp.result_type(x)), a)
                )
            else:
                singles.append(jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), a))
        if len(sizes) != 1:
            raise ValueError(f"batched arguments must share one batch size (last axis), got {sorted(sizes)}")
        ctx = _Ctx(sizes.pop())
        closed, out_shape = jax.make_jaxpr(fun, return_shape=True)(*singles)
        flat_in = []
        for a, b in zip(args, in_batched):
            for leaf in jax.tree_util.tree_leaves(a):
                flat_in.append(_split_in(ctx, leaf) if b else jnp.asarray(leaf))
        outs = _eval(ctx, closed.jaxpr, closed.consts, flat_in)
        out_avals = closed.out_avals
        joined = [_join_out(ctx, o, av) for o, av in zip(outs, out_avals)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), joined)

    return wrapped


def _live_eqns(jaxpr):
    """Indices of the equations that an output depends on (dead-code elimination)."""
    live = {v for v in jaxpr.outvars if not isinstance(v, jex.core.Literal)}
    keep = []
    for i in range(len(jaxpr.eqns) - 1, -1, -1):
        eqn = jaxpr.eqns[i]
        if eqn.effects or any((not isinstance(v, jex.core.DropVar)) and v in live for v in eqn.outvars):
            keep.append(i)
            live.update(v for v in eqn.invars if not isinstance(v, jex.core.Literal))
    return keep[::-1]


def _eval_barriered(jaxpr, consts, args, min_fanout, batch):
    """Evaluate a flat jaxpr (ops on ``(B,)`` arrays), wrapping every floating ``(B,)``
    value that at least ``min_fanout`` equations use in ``lax.optimization_barrier``.

    XLA:CPU otherwise duplicates cheap shared producers into each consumer fusion (the
    compiled step did ~10x the written FLOPs); a barrier makes the value a fusion output,
    computed once.  It only acts if XLA's ``cse_barrier_expander`` pass is disabled (see
    :data:`COMPILER_OPTIONS`): by default XLA:CPU deletes barriers before fusion.
    """
    keep = _live_eqns(jaxpr)
    eqns = [jaxpr.eqns[i] for i in keep]
    uses = {}
    for eqn in eqns:
        for v in eqn.invars:
            if not isinstance(v, jex.core.Literal):
                uses[v] = uses.get(v, 0) + 1
    env = {}

    def read(v):
        return v.val if isinstance(v, jex.core.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name == "cond":
            params = dict(eqn.params)
            params["branches"] = tuple(
                jax.make_jaxpr(functools.partial(_closed_barriered, br, min_fanout, batch))(*ins[1:])
                for br in eqn.params["branches"]
            )
            outs = eqn.primitive.bind(*ins, **params)
        else:
            outs = eqn.primitive.bind(*ins, **eqn.params)
        if not eqn.primitive.multiple_results:
            outs = [outs]
        for v, o in zip(eqn.outvars, outs):
            if isinstance(v, jex.core.DropVar):
                continue
            av = v.aval
            if (
                min_fanout
                and uses.get(v, 0) >= min_fanout
                and getattr(av, "shape", None) == (batch,)
                and jnp.issubdtype(av.dtype, jnp.floating)
                and name not in ("slice", "squeeze", "reshape", "optimization_barrier", "broadcast_in_dim")
            ):
                o = lax.optimization_barrier(o)
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _closed_barriered(closed, min_fanout, batch, *args):
    return _eval_barriered(closed.jaxpr, closed.consts, args, min_fanout, batch)


def barriered(fun, min_fanout: int, batch: int):
    """``fun`` (already in ``(B,)``-component form) re-emitted with its shared intermediates
    materialized once (see :func:`_eval_barriered`)."""

    def wrapped(*args):
        closed, out_shape = jax.make_jaxpr(fun, return_shape=True)(*args)
        flat = jax.tree_util.tree_leaves(args)
        outs = _eval_barriered(closed.jaxpr, closed.consts, flat, min_fanout, batch)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), outs)

    return wrapped


def soa_batch(fun, in_batched, min_fanout: int | None = None):
    """:func:`soa_vmap` plus the materialization pass: the fast batched form of a
    single-vehicle ``fun`` (e.g. the ``step`` of ``make_step``) for your own ``lax.scan``.

    Jit the caller with ``jax.jit(..., compiler_options=COMPILER_OPTIONS)``; without those
    options XLA:CPU deletes the barriers and uses its slow fusion emitters (NOTES.md).
    """
    mf = DEFAULT_MIN_FANOUT if min_fanout is None else min_fanout
    f = soa_vmap(fun, in_batched)

    def wrapped(*args):
        sizes = {jnp.shape(leaf)[-1] for a, b in zip(args, in_batched) if b for leaf in jax.tree_util.tree_leaves(a)}
        if len(sizes) != 1:
            raise ValueError(f"batched arguments must share one batch size (last axis), got {sorted(sizes)}")
        return barriered(f, mf, sizes.pop())(*args) if mf else f(*args)

    return wrapped


DEFAULT_MIN_FANOUT = 2
