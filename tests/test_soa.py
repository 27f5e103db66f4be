"""The struct-of-arrays transformation (geoquad_jax._soa) against jax.vmap(in_axes=-1, out_axes=-1).

Every rule of ``RULES`` is exercised on batched operands (asserted by counting the rule's
calls), values in float32 and float64 to a few ulp, derivatives in float64 to 1e-12,
custom derivative rules preserved, unsupported primitives rejected by name, the library's
RK4 step in each flight mode, and the struct-of-arrays layout of the emitted code.
"""

import zlib

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import geoquad_jax as gq
from geoquad_jax import _soa
from geoquad_jax._soa import RULES, Unsupported, barriered, is_soa_compatible, soa_batch, soa_vmap

B = 5
_P = jex.core.primitives

#: XLA:CPU options for the test programs: compile time dominates this file, and the
#: classic emitters without LLVM optimization compile several times faster (the same
#: options for the struct-of-arrays and the jax.vmap programs that are compared).
FAST_COMPILE = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0}

# ----------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------

_CPLX = {jnp.float32: jnp.complex64, jnp.float64: jnp.complex128}


def _draw(rng, kind, shape, dtype):
    """Random values of a kind (a domain) and shape; float kinds in ``dtype``."""
    if kind == "r":
        v = rng.normal(size=shape) * 1.5
    elif kind == "p":
        v = rng.uniform(0.5, 2.0, shape)
    elif kind == "u":
        v = rng.uniform(-0.9, 0.9, shape)
    elif kind == "g1":
        v = rng.uniform(1.1, 3.0, shape)
    elif kind == "o":
        v = rng.uniform(0.05, 0.95, shape)
    elif kind == "z":
        v = rng.uniform(1.5, 4.0, shape)
    elif kind == "m":
        return jnp.asarray(rng.integers(0, 3, shape), dtype)
    elif kind == "c":
        return jnp.asarray(rng.normal(size=shape) + 1j * rng.normal(size=shape), _CPLX[dtype])
    elif kind == "i":
        return jnp.asarray(rng.integers(-40, 40, shape), jnp.int32)
    elif kind == "sh":
        return jnp.asarray(rng.integers(0, 9, shape), jnp.int32)
    elif kind == "idx":
        return jnp.asarray(rng.integers(0, 3, shape), jnp.int32)
    elif kind == "b":
        return jnp.asarray(rng.uniform(size=shape) > 0.5)
    else:
        raise ValueError(kind)
    return jnp.asarray(v, dtype)


def _args(specs, dtype, seed=0):
    """specs: (batched, single-vehicle shape, kind) per argument; batched ones get (B,) last."""
    rng = np.random.default_rng(seed)
    return [_draw(rng, kind, tuple(shape) + ((B,) if b else ()), dtype) for b, shape, kind in specs]


def _vmap(fun, flags):
    return jax.vmap(fun, in_axes=tuple(-1 if b else None for b in flags), out_axes=-1)


def _assert_close(got, ref, ulp=4, rtol=None):
    """Same tree, shapes and dtypes; integers and booleans equal; floating leaves within
    ``rtol`` (default ``ulp`` machine epsilons) relative, and absolute on the leaf's scale
    max(1, max|ref|) (special functions near their zeros, sums in another order)."""
    lg, lr = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)
    assert len(lg) == len(lr)
    for g, r in zip(lg, lr):
        g, r = np.asarray(g), np.asarray(r)
        assert g.shape == r.shape and g.dtype == r.dtype, (g.shape, g.dtype, r.shape, r.dtype)
        if np.issubdtype(r.dtype, np.inexact):
            tol = rtol if rtol is not None else ulp * np.finfo(r.dtype).eps
            scale = max(1.0, float(np.max(np.abs(r)))) if r.size else 1.0
            np.testing.assert_allclose(g, r, rtol=tol, atol=tol * scale)
        else:
            np.testing.assert_array_equal(g, r)


# ----------------------------------------------------------------------------------------
# One case per rule: (function of single-vehicle values, argument specs)
# ----------------------------------------------------------------------------------------

XB, MB, CU, SU = (True, (3,), "r"), (True, (3, 3), "r"), (False, (3,), "r"), (False, (), "r")


def _unary(op, kind="r"):
    """op on a batched vector, a block of a batched matrix and a partly batched vector."""

    def f(x, M, c):
        return op(x), op(M[1:, 1:]), op(jnp.concatenate([x[:1], c]))

    return f, [(True, (3,), kind), (True, (3, 3), kind), (False, (2,), kind)]


def _binary(op, k1="r", k2="r"):
    """op between batched, unbatched and partly batched operands, scalars and vectors."""

    def f(x, M, c, s):
        part = jnp.concatenate([x[:1], c[1:]])
        return op(x, c), op(s, x[0]), op(M[0], x), op(part, c)

    return f, [(True, (3,), k1), (True, (3, 3), k1), (False, (3,), k2), (False, (), k2)]


def _scalar(op, k1="p", k2="p", k3=None):
    """Costly special functions (large XLA expansions): on a batched and a shared scalar."""
    if k3 is None:
        return (lambda s, u: (op(s, u), op(u, s))), [(True, (), k1), (False, (), k2)]
    return (lambda s, u, w: (op(s, u, w), op(u, s, w))), [(True, (), k1), (False, (), k2), (True, (), k3)]


def _int_bool(op, unary=False):
    """op on int32 and on bool operands, batched and not."""
    if unary:

        def f(i, j, p, q):
            return op(i), op(j), op(p), op(q)
    else:

        def f(i, j, p, q):
            return op(i, j), op(j[0], i), op(p, q), op(q, p)

    return f, [(True, (3,), "i"), (False, (3,), "i"), (True, (3,), "b"), (False, (3,), "b")]


def _custom_jvp_fn():
    @jax.custom_jvp
    def g(x, a, n):
        return jnp.sin(x) * a + n

    @g.defjvp
    def g_jvp(primals, tangents):
        (x, a, n), (dx, da, _) = primals, tangents
        return g(x, a, n), 2.0 * dx + 3.0 * da * x

    def f(x, M, a):
        return jax.nn.relu(x), g(M @ x, a, 2), jax.nn.softplus(M)

    return f, [XB, MB, SU]


def _custom_vjp_fn():
    @jax.custom_vjp
    def h(x, a):
        return x * a

    h.defvjp(lambda x, a: (h(x, a), (x, a)), lambda r, ct: (3.0 * ct * r[1], jnp.sum(ct * r[0])))

    def f(x, M, a):
        return h(x, a), h(M @ x, a)

    return f, [XB, MB, SU]


def _closed_call_fn():
    def f(x, M):
        cj = jax.make_jaxpr(lambda a, b: (jnp.sin(a) * b[0], a @ b))(x, M)
        return _P.closed_call_p.bind(x, M, **_P.closed_call_p.get_bind_params({"call_jaxpr": cj}))

    return f, [XB, MB]


def _cond_fn():
    def f(x, M, c, s, i):
        a = lax.cond(s > 0, lambda u, v: u @ v, lambda u, v: u[0] * v, M, x)
        b = lax.switch(i, [lambda u, w: u + w, lambda u, w: jnp.sin(u) * w, lambda u, w: u * 0.0 + 1.0], x, c)
        return a, b

    return f, [XB, MB, CU, SU, (False, (), "idx")]


def _dot_fn():
    def f(x, M, c, Mi, xi):
        ein = jnp.einsum("ij,ij->i", M, M)  # batch dimensions
        pet = lax.dot_general(Mi, xi, (((1,), (0,)), ((), ())), preferred_element_type=x.dtype)
        return M @ x, M @ M.T, c @ M, x @ c, ein, pet

    return f, [XB, MB, CU, (True, (3, 3), "i"), (False, (3,), "i")]


def _pad_fn():
    def f(x, M, s, c):
        return lax.pad(x, s, [(1, 2, 1)]), lax.pad(c, s, [(1, 0, 0)]), lax.pad(M, c[0], [(-1, 1, 0), (0, 0, 1)])

    return f, [XB, MB, (True, (), "r"), CU]


def _select_fn():
    def f(x, M, c, s, p, i):
        return (
            lax.select_n(p, x, c),
            lax.select_n(M[0] > 0, M[1], x),
            lax.select_n(s > 0, x, c),
            lax.select_n(i, x, c, M[2]),
        )

    return f, [XB, MB, CU, SU, (True, (3,), "b"), (True, (3,), "idx")]


def _clamp_fn():
    def f(x, M, c, s):
        s = jnp.abs(s)
        return lax.clamp(c - 1.0, x, c + 1.0), lax.clamp(-s, M, s), lax.clamp(x - 1.0, c, x + 1.0)

    return f, [XB, MB, CU, SU]


CASES = {
    # element-wise, float
    "add": _binary(lax.add),
    "sub": _binary(lax.sub),
    "mul": _binary(lax.mul),
    "div": _binary(lax.div, "r", "p"),
    "rem": _binary(lax.rem, "r", "p"),
    "pow": _binary(lax.pow, "p", "p"),
    "max": _binary(lax.max),
    "min": _binary(lax.min),
    "nextafter": _binary(lax.nextafter),
    "atan2": _binary(lax.atan2),
    "igamma": _scalar(lax.igamma),
    "igammac": _scalar(lax.igammac),
    "igamma_grad_a": _scalar(lax.igamma_grad_a),
    "zeta": _scalar(lax.zeta, "z", "z"),
    "polygamma": (
        lambda m, x: (lax.polygamma(m, x), lax.polygamma(jnp.ones_like(x), x)),
        [(False, (), "m"), (True, (), "p")],
    ),
    "regularized_incomplete_beta": _scalar(lax.betainc, "p", "p", "o"),
    "eq": _binary(lax.eq),
    "ne": _binary(lax.ne),
    "lt": _binary(lax.lt),
    "le": _binary(lax.le),
    "gt": _binary(lax.gt),
    "ge": _binary(lax.ge),
    "neg": _unary(lax.neg),
    "sign": _unary(lax.sign),
    "abs": _unary(lax.abs),
    "floor": _unary(lax.floor),
    "ceil": _unary(lax.ceil),
    "round": _unary(lambda v: (lax.round(v), lax.round(v, lax.RoundingMethod.TO_NEAREST_EVEN))),
    "is_finite": _unary(lambda v: lax.is_finite(v / (v - v))),
    "sqrt": _unary(lax.sqrt, "p"),
    "rsqrt": _unary(lax.rsqrt, "p"),
    "cbrt": _unary(lax.cbrt),
    "square": _unary(lax.square),
    "integer_pow": _unary(lambda v: (lax.integer_pow(v, 3), lax.integer_pow(v, -2)), "p"),
    "exp": _unary(lax.exp),
    "exp2": _unary(lax.exp2),
    "log": _unary(lax.log, "p"),
    "log1p": _unary(lax.log1p, "p"),
    "expm1": _unary(lax.expm1),
    "logistic": _unary(lax.logistic),
    "sin": _unary(lax.sin),
    "cos": _unary(lax.cos),
    "tan": _unary(lax.tan, "u"),
    "asin": _unary(lax.asin, "u"),
    "acos": _unary(lax.acos, "u"),
    "atan": _unary(lax.atan),
    "sinh": _unary(lax.sinh),
    "cosh": _unary(lax.cosh),
    "tanh": _unary(lax.tanh),
    "asinh": _unary(lax.asinh),
    "acosh": _unary(lax.acosh, "g1"),
    "atanh": _unary(lax.atanh, "u"),
    "erf": _unary(lax.erf),
    "erfc": _unary(lax.erfc),
    "erf_inv": _unary(lax.erf_inv, "u"),
    "lgamma": _unary(lax.lgamma, "p"),
    "digamma": _unary(lax.digamma, "p"),
    "bessel_i0e": _scalar(lambda a, b: lax.bessel_i0e(a * b), "r", "r"),
    "bessel_i1e": _scalar(lambda a, b: lax.bessel_i1e(a * b), "r", "r"),
    "convert_element_type": _unary(lambda v: (v.astype(jnp.int32), v.astype(jnp.float32), (v > 0).astype(v.dtype))),
    "reduce_precision": _unary(lambda v: lax.reduce_precision(v, 5, 10)),
    "copy": _unary(lambda v: lax.copy_p.bind(v)),
    "stop_gradient": _unary(lax.stop_gradient),
    "select_n": _select_fn(),
    "clamp": _clamp_fn(),
    # complex
    "complex": (lambda x, M, c: (lax.complex(x, c), lax.complex(M, M)), [XB, MB, CU]),
    "real": _unary(lax.real, "c"),
    "imag": _unary(lax.imag, "c"),
    "conj": _unary(lax.conj, "c"),
    # integer and boolean
    "and": _int_bool(lax.bitwise_and),
    "or": _int_bool(lax.bitwise_or),
    "xor": _int_bool(lax.bitwise_xor),
    "not": _int_bool(lax.bitwise_not, unary=True),
    "shift_left": _binary(lax.shift_left, "sh", "sh"),
    "shift_right_arithmetic": _binary(lax.shift_right_arithmetic, "i", "sh"),
    "shift_right_logical": _binary(lax.shift_right_logical, "i", "sh"),
    "population_count": _unary(lax.population_count, "i"),
    "clz": _unary(lax.clz, "i"),
    # structural
    "broadcast_in_dim": (
        lambda x, s, c: (jnp.broadcast_to(x, (2, 3)), x[:, None] + c[None, :], jnp.broadcast_to(s, (3,))),
        [XB, (True, (), "r"), CU],
    ),
    "reshape": (lambda x, M: (M.reshape(9), M.reshape(1, 3, 3), x.reshape(3, 1)), [XB, MB]),
    "squeeze": (
        lambda x, M: (lax.squeeze(M[None], (0,)), lax.squeeze(M[:1], (0,)), lax.squeeze(x[None, :, None], (0, 2))),
        [XB, MB],
    ),
    "transpose": (lambda x, M: (M.T, jnp.transpose(M.reshape(3, 3, 1), (2, 0, 1))), [XB, MB]),
    "rev": (lambda x, M: (lax.rev(M, (0,)), lax.rev(M, (0, 1)), lax.rev(x, (0,))), [XB, MB]),
    "slice": (lambda x, M: (M[1:3, ::2], lax.slice(x, (0,), (3,), (2,)), M[2]), [XB, MB]),
    "concatenate": (lambda x, M, c: (jnp.concatenate([x, c]), jnp.concatenate([M, c[None]], axis=0)), [XB, MB, CU]),
    "stack": (lambda x, M, c: (jnp.stack([x, c], axis=1), jnp.stack([x, x]), jnp.stack([M, M], axis=2)), [XB, MB, CU]),
    "split": (lambda x, M: (jnp.split(M, 3, axis=1), lax.split(x, (1, 2))), [XB, MB]),
    "tile": (lambda x, M: (jnp.tile(x, 2), jnp.tile(M, (2, 1))), [XB, MB]),
    "pad": _pad_fn(),
    "reduce_sum": (lambda x, M, c: (M.sum(0), M.sum(), jnp.sum(jnp.concatenate([x, c]))), [XB, MB, CU]),
    "reduce_prod": (lambda x, M: (jnp.prod(M, 1), jnp.prod(x)), [XB, MB]),
    "reduce_max": (lambda x, M: (jnp.max(M, 0), jnp.max(x)), [XB, MB]),
    "reduce_min": (lambda x, M: (jnp.min(M, 1), jnp.min(x)), [XB, MB]),
    "reduce_and": (lambda x, M: (jnp.all(M > 0, 1), jnp.all(x > 0)), [XB, MB]),
    "reduce_or": (lambda x, M: (jnp.any(M > 0, 0), jnp.any(x > 0)), [XB, MB]),
    "reduce_xor": (lambda x, M: (jnp.bitwise_xor.reduce(M > 0, axis=0), jnp.bitwise_xor.reduce(x > 0)), [XB, MB]),
    "dot_general": _dot_fn(),
    # control flow, calls, custom derivatives
    "cond": _cond_fn(),
    "jit": (lambda x, M: jax.jit(lambda a, b: (a @ b, jnp.sin(b).sum()))(M, x), [XB, MB]),
    "closed_call": _closed_call_fn(),
    "remat2": (lambda x, M: jax.checkpoint(lambda a, b: jnp.sin(a) @ b)(M, x), [XB, MB]),
    "custom_jvp_call": _custom_jvp_fn(),
    "custom_vjp_call": _custom_vjp_fn(),
    "optimization_barrier": (lambda x, M, c: lax.optimization_barrier((x, M * 2.0, c)), [XB, MB, CU]),
}

RULE_NAMES = sorted(p.name for p in RULES)


def test_every_rule_has_a_case():
    """Each rule of the table is a parametrization of test_rule (and no case is stale)."""
    assert len(RULES) == len(RULE_NAMES), "two primitives share a name"
    assert set(RULE_NAMES) <= set(CASES), sorted(set(RULE_NAMES) - set(CASES))
    assert all(isinstance(p, jex.core.Primitive) for p in RULES)
    # cases only for primitives of this JAX version's table
    assert set(CASES) <= set(RULE_NAMES), sorted(set(CASES) - set(RULE_NAMES))


def _run_cases(dtype):
    """All cases in one jitted soa_vmap program and one jitted jax.vmap program (one compile
    each per dtype), counting, for each case, the applications of its primitive's rule."""
    inputs = {n: _args(CASES[n][1], dtype, seed=zlib.crc32(n.encode())) for n in RULE_NAMES}
    flags = {n: tuple(b for b, _, _ in CASES[n][1]) for n in RULE_NAMES}
    calls, errors, current = {n: 0 for n in RULE_NAMES}, {}, [None]

    def counting(prim, rule):
        def counted(ctx, eqn, ins):
            if prim.name == current[0]:
                calls[prim.name] += 1
            return rule(ctx, eqn, ins)

        return counted

    def soa_all(inputs):
        out = {}
        for n in RULE_NAMES:
            current[0] = n
            try:
                out[n] = soa_vmap(CASES[n][0], flags[n])(*inputs[n])
            except Exception as err:  # reported by that case's test
                errors[n] = err
        return out

    with pytest.MonkeyPatch.context() as mp:
        for p, r in list(RULES.items()):
            mp.setitem(_soa.RULES, p, counting(p, r))
        got = jax.jit(soa_all, compiler_options=FAST_COMPILE)(inputs)
    vmap_all = jax.jit(lambda i: {n: _vmap(CASES[n][0], flags[n])(*i[n]) for n in got}, compiler_options=FAST_COMPILE)
    ref = vmap_all(inputs)
    return dict(got=got, ref=ref, calls=calls, errors=errors)


@pytest.fixture(scope="module")
def case_runs():
    cache = {}

    def get(dtype):
        if dtype not in cache:
            cache[dtype] = _run_cases(dtype)
        return cache[dtype]

    return get


@pytest.mark.parametrize(
    "dtype",
    [pytest.param(jnp.float32, marks=pytest.mark.slow), jnp.float64],  # f32: a second compile of every case
    ids=["f32", "f64"],
)
@pytest.mark.parametrize("name", RULE_NAMES)
def test_rule(case_runs, name, dtype):
    """soa_vmap == jax.vmap on random inputs (exact or a few ulp), and the rule really ran."""
    run = case_runs(dtype)
    if name in run["errors"]:
        raise run["errors"][name]
    assert run["calls"][name] > 0, f"the {name} rule was never applied to batched operands"
    _assert_close(run["got"][name], run["ref"][name], ulp=4)


# ----------------------------------------------------------------------------------------
# Derivatives (float64)
# ----------------------------------------------------------------------------------------


def _geometric(x, R, w, g):
    """A little of everything the controllers use: products, so3.exp, norms, where, cross."""
    y = R @ x + w * g
    n = jnp.sqrt(jnp.sum(y * y))
    E = gq.so3.exp(y / (1.0 + n))
    z = jnp.where(n > 1.0, E @ y, jnp.cross(x, y))
    return z, jnp.tanh(n) * g, E.T @ R


GEO_FLAGS = (True, True, False, False)


def _loss(f, cot):
    def L(*args):
        outs = f(*args)
        return sum(jnp.sum(o * c) for o, c in zip(jax.tree_util.tree_leaves(outs), jax.tree_util.tree_leaves(cot)))

    return L


def _derivs(fun, argnums, args, cot, tan=None):
    """(value, grad of <cot, fun>, jvp along tan, vjp of cot), in one compiled program."""

    def all_(args, cot, tan):
        out = [fun(*args), jax.grad(_loss(fun, cot), argnums=argnums)(*args)]
        if tan is not None:
            out.append(jax.jvp(fun, args, tan))
            out.append(jax.vjp(fun, *args)[1](cot))
        return out

    return jax.jit(all_, compiler_options=FAST_COMPILE)(tuple(args), cot, tan)


def _random_like(rng, tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=jnp.shape(a))), tree)


@pytest.fixture(scope="module")
def geo():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(3, B)))
    R = jnp.stack([gq.so3.random_rotation(k) for k in jax.random.split(jax.random.PRNGKey(1), B)], -1)
    w = jnp.asarray(rng.normal(size=3))
    g = jnp.asarray(1.3)
    args = (x, R, w, g)
    ref = _vmap(_geometric, GEO_FLAGS)
    cot = _random_like(rng, jax.eval_shape(ref, *args))
    tan = _random_like(rng, args)
    return dict(args=args, cot=cot, tan=tan, ref=_derivs(ref, (0, 1, 2, 3), args, cot, tan))


@pytest.mark.parametrize("which", ["soa_vmap", "soa_batch", "barriered"])
def test_grad_jvp_vjp_equal_vmap(geo, which):
    fun = {
        "soa_vmap": soa_vmap(_geometric, GEO_FLAGS),
        "soa_batch": soa_batch(_geometric, GEO_FLAGS),
        "barriered": barriered(soa_vmap(_geometric, GEO_FLAGS), 1, B),
    }[which]
    got = _derivs(fun, (0, 1, 2, 3), geo["args"], geo["cot"], geo["tan"])
    _assert_close(got, geo["ref"], rtol=1e-12)


def _switchy(x, M, w, i, s):
    branches = [
        lambda a, b, c: (a @ b + c, jnp.sum(a)),
        lambda a, b, c: (jnp.sin(b) * c, a[0, 0] * a[1, 1] * a[2, 2]),
        lambda a, b, c: (b * 2.0, c[0] + 0.0 * a[0, 0]),
    ]
    u, v = lax.switch(i, branches, M, x, w)
    y = lax.cond(s > 0, lambda a: a * a, lambda a: -a, u)
    return y, v


SWITCH_FLAGS = (True, True, False, False, False)


@pytest.mark.parametrize("fun", ["soa_vmap", "soa_batch"])
def test_grad_through_cond_switch(fun):
    """Every branch (the index and the predicate are traced, shared by the batch)."""
    f = soa_vmap(_switchy, SWITCH_FLAGS) if fun == "soa_vmap" else soa_batch(_switchy, SWITCH_FLAGS, 1)
    ref = _vmap(_switchy, SWITCH_FLAGS)
    rng = np.random.default_rng(5)
    x, M, w = (jnp.asarray(rng.normal(size=sh)) for sh in [(3, B), (3, 3, B), (3,)])
    cot = _random_like(rng, jax.eval_shape(ref, x, M, w, jnp.int32(0), 0.0))

    def both(x, M, w, i, s):
        out = []
        for g in (f, ref):
            out.append((g(x, M, w, i, s), jax.grad(_loss(g, cot), argnums=(0, 1, 2))(x, M, w, i, s)))
        return out

    both = jax.jit(both, compiler_options=FAST_COMPILE)
    for index, s in [(0, 0.3), (1, -0.1), (2, 0.3)]:
        got, want = both(x, M, w, jnp.int32(index), jnp.asarray(s))
        _assert_close(got, want, rtol=1e-12)


def _body(carry, p):
    """A small rigid-body-like update: (x, R) -> (x', R')."""
    x, R = carry
    w = p * jnp.tanh(x)
    R = R @ gq.so3.exp(0.1 * w)
    x = x + 0.1 * (R @ jnp.cross(x, w))
    return x, R


def test_grad_through_scan_body():
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(3, B)))
    R = jnp.stack([gq.so3.random_rotation(k) for k in jax.random.split(jax.random.PRNGKey(2), B)], -1)
    p = jnp.asarray(rng.normal(size=3))
    flags = (True, False)

    def rollout(body):
        def loss(x, R, p):
            (xN, RN), _ = lax.scan(lambda c, _: (body(c, p), None), (x, R), None, length=6)
            return jnp.sum(xN**2) + jnp.sum(RN * RN[::-1])

        return loss

    def all_(x, R, p):
        out = []
        for body in (_vmap(_body, flags), soa_vmap(_body, flags), soa_batch(_body, flags)):
            out.append(jax.value_and_grad(rollout(body), argnums=(0, 1, 2))(x, R, p))
        return out

    ref, got_v, got_b = jax.jit(all_, compiler_options=FAST_COMPILE)(x, R, p)
    _assert_close(got_v, ref, rtol=1e-12)
    _assert_close(got_b, ref, rtol=1e-12)


# ----------------------------------------------------------------------------------------
# Custom derivative rules are preserved
# ----------------------------------------------------------------------------------------


def _make_twisted(symbolic_zeros):
    @jax.custom_jvp
    def twisted(x, a):
        return jnp.sin(x) * a

    def rule(primals, tangents):
        (x, a), (dx, da) = primals, tangents
        if symbolic_zeros:
            dx = jnp.zeros_like(x) if isinstance(dx, jax.custom_derivatives.SymbolicZero) else dx
            da = jnp.zeros_like(a) if isinstance(da, jax.custom_derivatives.SymbolicZero) else da
        return twisted(x, a), 2.0 * dx + 3.0 * da * x  # deliberately NOT the derivative

    twisted.defjvp(rule, symbolic_zeros=symbolic_zeros)
    return twisted


CUSTOM_FLAGS = (True, True, False)


def _custom_inputs(seed):
    rng = np.random.default_rng(seed)
    x, M = jnp.asarray(rng.normal(size=(3, B))), jnp.asarray(rng.normal(size=(3, 3, B)))
    return rng, x, M, jnp.asarray(0.7)


@pytest.mark.parametrize("symbolic_zeros", [False, True])
def test_custom_jvp_rule_is_used(symbolic_zeros):
    twisted = _make_twisted(symbolic_zeros)

    def fun(x, M, a):
        return twisted(M @ x, a), twisted(x, a) * x

    def true_fun(x, M, a):  # the same primal without the custom rule
        return jnp.sin(M @ x) * a, jnp.sin(x) * a * x

    rng, x, M, a = _custom_inputs(11)
    funs = [
        _vmap(fun, CUSTOM_FLAGS),
        soa_vmap(fun, CUSTOM_FLAGS),
        soa_batch(fun, CUSTOM_FLAGS),
        _vmap(true_fun, CUSTOM_FLAGS),
    ]
    cot = _random_like(rng, jax.eval_shape(funs[0], x, M, a))
    tan = (jnp.ones_like(x), jnp.zeros_like(M), jnp.asarray(0.5))  # a zero tangent for M

    def all_(x, M, a):
        return [
            (f(x, M, a), jax.grad(_loss(f, cot), argnums=(0, 1, 2))(x, M, a), jax.jvp(f, (x, M, a), tan)) for f in funs
        ]

    ref, got_v, got_b, true = jax.jit(all_, compiler_options=FAST_COMPILE)(x, M, a)
    _assert_close(got_v, ref, rtol=1e-12)
    _assert_close(got_b, ref, rtol=1e-12)
    assert not np.allclose(ref[1][0], true[1][0])  # the rule matters
    # the rule's value by hand: d/dx of <c0, twisted(M x, a)> + <c1, twisted(x, a) x>
    expect0 = jnp.einsum("ijb,ib->jb", M, 2.0 * cot[0]) + 2.0 * cot[1] * x + cot[1] * jnp.sin(x) * a
    _assert_close(ref[1][0], expect0, rtol=1e-12)


@pytest.mark.parametrize("symbolic_zeros", [False, True])
def test_custom_vjp_rule_is_used(symbolic_zeros):
    @jax.custom_vjp
    def h(x, a, n):
        return jnp.sin(x) * a + n

    def fwd(x, a, n):
        if symbolic_zeros:
            x, a, n = x.value, a.value, n.value
        return h(x, a, n), (x, a)  # residuals: forwarded inputs

    def bwd(res, ct):
        x, a = res
        return 3.0 * ct * a, jnp.sum(ct * x) * 5.0, None  # deliberately NOT the derivative

    h.defvjp(fwd, bwd, symbolic_zeros=symbolic_zeros)

    def fun(x, M, a):
        return h(M @ x, a, 1), h(x, a * a, 2) * x

    rng, x, M, a = _custom_inputs(12)
    funs = [_vmap(fun, CUSTOM_FLAGS), soa_vmap(fun, CUSTOM_FLAGS), soa_batch(fun, CUSTOM_FLAGS)]
    cot = _random_like(rng, jax.eval_shape(funs[0], x, M, a))

    def all_(x, M, a):
        out = []
        for f in funs:
            L = _loss(f, cot)
            out.append(
                (
                    f(x, M, a),
                    jax.grad(L, argnums=(0, 1, 2))(x, M, a),
                    jax.vjp(f, x, M, a)[1](cot),
                    # the shared input not perturbed: its cotangent is never asked for
                    jax.grad(lambda x_, M_: L(x_, M_, a), argnums=(0, 1))(x, M),
                )
            )
        return out

    ref, got_v, got_b = jax.jit(all_, compiler_options=FAST_COMPILE)(x, M, a)
    _assert_close(got_v, ref, rtol=1e-12)
    _assert_close(got_b, ref, rtol=1e-12)
    # by hand: the shared a gets the sum over the vehicles of the bwd rule's 5 <ct, x>
    Mx = jnp.einsum("ijb,jb->ib", M, x)
    ga_expect = 5.0 * jnp.sum(cot[0] * Mx) + 2 * a * 5.0 * jnp.sum(cot[1] * x * x)
    np.testing.assert_allclose(ref[1][2], ga_expect, rtol=1e-12)
    _assert_close(
        ref[1][0],
        3.0 * a * a * cot[1] * x + h(x, a * a, 2) * cot[1] + jnp.einsum("ijb,ib->jb", M, 3.0 * a * cot[0]),
        rtol=1e-12,
    )


def _closing_over(z, kind):
    """A custom-derivative function whose rule closes over ``z``."""
    if kind == "custom_jvp":

        @jax.custom_jvp
        def f(a):
            return a * z

        f.defjvp(lambda p, t: (f(p[0]), 2.0 * t[0] * z))
        return f

    @jax.custom_vjp
    def h(a):
        return a * z

    h.defvjp(lambda a: (h(a), None), lambda r, ct: (2.0 * ct * z,))
    return h


@pytest.mark.parametrize("kind", ["custom_jvp", "custom_vjp"])
def test_rule_closing_over_an_inner_traced_value_is_rejected(kind):
    """A rule that closes over a value computed inside the function cannot be re-emitted:
    Unsupported at trace time, not a silently dropped rule."""

    def fun(x, y):
        return _closing_over(jnp.sin(y), kind)(x)

    x = jnp.ones((3, B))
    with pytest.raises(Unsupported, match=f"{kind}_call.*closes over a traced value"):
        soa_vmap(fun, (True, True))(x, x)
    ok, msg = is_soa_compatible(fun, (True, True), x, x)
    assert not ok and f"{kind}_call" in msg


@pytest.mark.parametrize("kind", ["custom_jvp", "custom_vjp"])
def test_rule_closing_over_an_enclosing_tracer_is_preserved(kind):
    """Closing over a value of an enclosing transformation (soa_vmap under jit) is fine."""
    x = jnp.asarray(np.random.default_rng(4).normal(size=(3, B)))

    def loss(batch):
        def L(x, y):
            f = _closing_over(jnp.sin(y), kind)
            return jnp.sum(batch(lambda a: f(a) * a, (True,))(x))

        return L

    vm = lambda g, flags: _vmap(g, flags)  # noqa: E731
    run = jax.jit(
        lambda x, y: [jax.value_and_grad(loss(b))(x, y) for b in (vm, soa_vmap, soa_batch)],
        compiler_options=FAST_COMPILE,
    )
    ref, got_v, got_b = run(x, jnp.asarray(0.3))
    _assert_close(got_v, ref, rtol=1e-12)
    _assert_close(got_b, ref, rtol=1e-12)
    # the rule's derivative: d/dx sum(f(x) x) = 2 sin(y) x + f(x) = 3 sin(y) x
    _assert_close(ref[1], 3.0 * jnp.sin(0.3) * x, rtol=1e-12)


# ----------------------------------------------------------------------------------------
# Unsupported primitives
# ----------------------------------------------------------------------------------------

UNSUPPORTED = {
    "sort": (lambda x, i: jnp.sort(x), "sort"),
    "cumsum": (lambda x, i: jnp.cumsum(x), "cumsum"),
    "while": (lambda x, i: lax.while_loop(lambda c: c[0] < 10.0, lambda c: c * 2.0 + 1.0, x), "while"),
    "batched cond index": (lambda x, i: lax.cond(x[0] > 0, jnp.sin, jnp.cos, x), "cond"),
    "dynamic_slice": (lambda x, i: x[i], "dynamic_slice"),
}


@pytest.mark.parametrize("case", sorted(UNSUPPORTED))
def test_unsupported_names_primitive_and_equation(case):
    fun, prim = UNSUPPORTED[case]
    x, i = jnp.ones((3, B)), jnp.int32(1)
    with pytest.raises(Unsupported) as info:
        soa_batch(fun, (True, False))(x, i)
    msg = str(info.value)
    assert isinstance(info.value, NotImplementedError)
    assert f"primitive {prim!r}" in msg and "in equation:" in msg
    assert prim in msg.split("in equation:")[1]  # the equation text itself
    assert len(msg) < 500
    if case == "batched cond index":
        assert "index" in msg and "batch" in msg
    ok, why = is_soa_compatible(fun, (True, False), x, i)
    assert (ok, why) == (False, msg)


def test_unbatched_unsupported_primitives_are_bound_as_is():
    """Equations that do not depend on the batch (a sort of shared data) are fine."""

    def fun(x, c):
        return x * jnp.sort(c)[0] + jnp.cumsum(c)[-1]

    x, c = jnp.asarray(np.random.default_rng(0).normal(size=(3, B))), jnp.asarray([3.0, 1.0, 2.0])
    _assert_close(soa_vmap(fun, (True, False))(x, c), _vmap(fun, (True, False))(x, c), ulp=0)
    assert is_soa_compatible(fun, (True, False), x, c) == (True, None)


# ----------------------------------------------------------------------------------------
# The library's RK4 step, each flight mode
# ----------------------------------------------------------------------------------------

STEP_FLAGS = (True, False, False, False)


def _commands():
    return {
        "position": gq.PositionCommand(xd=lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), 0 * t])),
        "velocity": gq.VelocityCommand(vd=(1.0, 0.0, 0.0)),
        "attitude": _hover_attitude(lambda t: gq.so3.exp(jnp.stack([0 * t, t, 0 * t]))),
    }


def _hover_attitude(Rd):
    """An attitude command with the hover thrust law (a controller option, or on older
    versions of the library a command option)."""
    if hasattr(gq, "AttitudeControl"):
        return gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd), gq.AttitudeControl(thrust="hover"))
    return gq.AttitudeCommand(Rd=Rd, thrust="hover")


def _states(nb, seed):
    rng = np.random.default_rng(seed)
    R = jnp.stack([gq.so3.random_rotation(k) for k in jax.random.split(jax.random.PRNGKey(seed), nb)], -1)
    f = lambda *s: jnp.asarray(rng.normal(size=s))  # noqa: E731
    return gq.State(x=f(3, nb), v=f(3, nb), R=R, omega=f(3, nb))


@pytest.fixture(scope="module")
def steps():
    p = gq.QuadParams.paper()
    k = gq.Gains.paper()
    return {name: gq.make_step(cmd, 1e-3, "rk4") for name, cmd in _commands().items()}, p, k


@pytest.mark.slow  # two compiles of a whole step per mode; test_batch.py compares simulate_batch with vmap(simulate)
@pytest.mark.parametrize("mode", ["position", "velocity", "attitude"])
def test_rk4_step_equals_vmap(steps, mode):
    table, p, k = steps
    step = table[mode]
    s, n = _states(4, 1), jnp.int32(17)
    got = jax.jit(soa_batch(step, STEP_FLAGS), compiler_options=FAST_COMPILE)(s, n, p, k)
    ref = jax.jit(_vmap(step, STEP_FLAGS), compiler_options=FAST_COMPILE)(s, n, p, k)
    _assert_close(got, ref, rtol=1e-12)
    assert is_soa_compatible(step, STEP_FLAGS, s, n, p, k) == (True, None)


def _all_eqns(jaxpr):
    for eqn in jaxpr.eqns:
        yield eqn
        for v in eqn.params.values():
            for j in v if isinstance(v, (tuple, list)) else (v,):
                if isinstance(j, jex.core.ClosedJaxpr):
                    yield from _all_eqns(j.jaxpr)
                elif isinstance(j, jex.core.Jaxpr):
                    yield from _all_eqns(j)


def test_fast_path_is_struct_of_arrays(steps):
    """Every computing equation of soa_batch(step) for B = 8 acts on (B,) arrays: no (3, B) or
    (3, 3, B) values outside the input split / output join, and no dot_general."""
    table, p, k = steps
    nb = 8
    s = _states(nb, 2)
    closed = jax.make_jaxpr(soa_batch(table["position"], STEP_FLAGS))(s, jnp.int32(3), p, k)
    layout = {lax.reshape_p, lax.slice_p, lax.squeeze_p, lax.stack_p, lax.broadcast_in_dim_p, lax.concatenate_p}
    boundary, computing = 0, 0
    for eqn in _all_eqns(closed.jaxpr):
        assert eqn.primitive is not lax.dot_general_p
        avals = [v.aval for v in (*eqn.invars, *eqn.outvars) if hasattr(v.aval, "shape")]
        wide = [a.shape for a in avals if len(a.shape) >= 2 and a.shape[-1] == nb]
        if wide:
            assert eqn.primitive in layout, f"{eqn.primitive} on batched arrays of shapes {wide}"
            boundary += 1
        elif any(a.shape == (nb,) for a in avals):
            computing += 1
    # the split of each batched input (reshape, then a slice and a squeeze per component)
    # and the join of each output (stack, reshape or broadcast)
    n_out = len(jax.tree_util.tree_leaves(closed.out_avals))
    limit = sum(1 + 2 * int(np.prod(leaf.shape[:-1])) for leaf in jax.tree_util.tree_leaves(s)) + 3 * n_out
    assert boundary <= limit, (boundary, limit)
    assert computing > 1000  # the step itself, component-wise


def _n_barriers(fun, *args):
    return sum(e.primitive is lax.optimization_barrier_p for e in jax.make_jaxpr(fun)(*args).jaxpr.eqns)


def _chain(a, n):
    for _ in range(n):
        a = a * 1.0001 + 0.5  # two costed operations per link
    return a


def test_materialization_follows_the_duplication_cost():
    """A value is materialized iff (ops in its un-materialized cone) x (uses - 1) reaches
    dup_cost; a shared sub-expression counts once in a cone (a set, not a sum of paths)."""
    x = jnp.linspace(0.0, 1.0, B)

    def f(x):
        a = _chain(x, 35)  # cone 70 ops, 2 uses: 70 >= 64 -> materialized
        b = x + 1.0  # cone 1 op, 3 uses: 2 < 64 -> recomputed
        return a * 2.0, a * 3.0, b * 2.0, b * 3.0, b * 4.0

    def g(x):
        s = _chain(x, 20)  # 40 ops, used twice by one multiply: 40 < 64
        t = s * s  # cone 41 as a set (a sum over paths would say 81): 41 < 64
        return t * 2.0, t * 3.0

    assert _n_barriers(barriered(f, 2, B, 64), x) == 1
    assert _n_barriers(barriered(f, 2, B, 0), x) == 2  # dup_cost 0: every shared value (a, b)
    assert _n_barriers(barriered(f, 0, B, 0), x) == 0  # min_fanout 0: the pass is off
    assert _n_barriers(barriered(g, 2, B, 64), x) == 0
    assert _n_barriers(barriered(g, 2, B, 42), x) == 0
    assert _n_barriers(barriered(g, 2, B, 41), x) == 1  # t (41 x 1)
    assert _n_barriers(barriered(g, 2, B, 40), x) == 1  # s (40 x 1); t's cone then restarts: 1 op
    ref = jax.jit(f)(x)
    for mf, dc in ((2, 64), (2, 0), (0, 0)):  # barriers are identities (XLA may contract a*b+c
        got = jax.jit(barriered(f, mf, B, dc))(x)  # into an FMA on one side only: rounding)
        for u, v in zip(got, ref):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-14)
