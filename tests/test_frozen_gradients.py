"""Derivatives through a rollout when a sample of the batch freezes (goes non-finite).

The value of such a rollout is finite (the frozen sample holds its last finite block-boundary
state), so ``jax.grad`` must be finite too.  Before the block's derivative rule
(``geoquad_jax._rollout._drop_frozen``) reverse mode multiplied the frozen sample's zero
cotangent by the non-finite partial derivatives of its discarded trajectory, and 0 x inf =
NaN reached the shared gains: one frozen sample made the whole batch's gradient NaN.  The
rule: a frozen sample gets no derivative through the steps of the block where it froze and
of every later block; its state's derivative is that of the held state.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import so3

P = gq.QuadParams.paper()
K0 = jnp.asarray([16 * 4.34, 5.6 * 4.34, 8.81, 2.54])
MAN = gq.maneuvers.hover((0.5, -0.5, -1.0))
DT, N = 5e-3, 24

#: a sample that overflows at its first step: ||Omega|| = 1e200 (Omega x J Omega = inf)
BAD = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.asarray([1e200, 0.0, 0.0]))
GOOD = gq.State(
    x=jnp.asarray([0.1, 0.0, 0.0]),
    v=jnp.asarray([0.2, 0.0, 0.0]),
    R=so3.exp(jnp.asarray([0.6, -0.3, 0.2])),
    omega=jnp.asarray([0.1, -0.2, 0.3]),
)


def _summary():
    """Integrates ||e_x||^2 + Psi (a summary with a derivative of its own)."""
    return gq.Summary(
        init=lambda s: jnp.zeros((), s.x.dtype),
        update=lambda a, info: a + DT * (jnp.sum(info.out.ex**2) + info.out.Psi),
        finalize=lambda a, fin, recs: (a, fin.state.x, fin.out.flags),
    )


def _loss(kvec, s0, batch, check_every, remat=False):
    k = gq.Gains(kx=kvec[0], kv=kvec[1], kR=kvec[2], kOmega=kvec[3])
    acc, xN, flags = gq.rollout(
        MAN,
        s0,
        P,
        k,
        _summary(),
        dt=DT,
        n_steps=N,
        integrator="euler",
        batch=batch,
        check_every=check_every,
        remat=remat,
    )
    return jnp.mean(acc + jnp.sum(xN**2, axis=0)), flags


def _stack(*states):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a, -1), *states)


@pytest.fixture(scope="module")
def soa_grad():
    batch = gq.Batch(layout="soa")
    return jax.jit(jax.value_and_grad(lambda k, s: _loss(k, s, batch, 4), has_aux=True))


def test_a_frozen_sample_does_not_make_the_batch_gradient_nan(soa_grad):
    """[good, bad] against [good, good]: the bad sample is frozen at the first block (its
    held state is the initial one, independent of the gains), so the mean's gradient is
    half the good sample's, and finite."""
    (v_bad, fl), g_bad = soa_grad(K0, _stack(GOOD, BAD))
    (v_ok, fl_ok), g_ok = soa_grad(K0, _stack(GOOD, GOOD))
    fl = np.asarray(fl)
    assert (
        fl[1] & gq.FLAG_NONFINITE
        and not fl[0] & gq.FLAG_NONFINITE
        and not np.any(np.asarray(fl_ok) & gq.FLAG_NONFINITE)
    )
    assert np.isfinite(float(v_bad))
    g_bad, g_ok = np.asarray(g_bad), np.asarray(g_ok)
    assert np.all(np.isfinite(g_bad)) and np.all(np.abs(g_ok) > 0)
    np.testing.assert_allclose(g_bad, 0.5 * g_ok, rtol=1e-10, atol=1e-14)


def test_single_vehicle_frozen_gradient_is_zero_and_forward_mode_agrees():
    """A single vehicle frozen at its first block: value finite, gradient exactly 0 in
    reverse (remat) and in forward mode (nothing it holds depends on the gains), checks per
    step."""
    f = lambda k: _loss(k, BAD, None, 1, True)[0]  # noqa: E731
    v, g = jax.jit(jax.value_and_grad(f))(K0)
    assert np.isfinite(float(v))
    np.testing.assert_array_equal(np.asarray(g), np.zeros(4))
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.jacfwd(f))(K0)), np.zeros(4))


@pytest.mark.slow
def test_reverse_equals_forward_mode_when_a_sample_freezes_mid_horizon():
    """A sample that goes non-finite in the middle of the horizon (30 m from the waypoint:
    the thrust direction near the heading, Omega_c ~ 1/sin grows; frozen at a block boundary
    inside the horizon; RK4, float64, struct-of-arrays): grad (with and without remat)
    equals jacfwd to 1e-9, all finite, and the sample is flagged non-finite.  (The vmap
    layout runs the same rule; the default-tier tests cover the single vehicle.)"""
    rng = np.random.default_rng(3)
    good = [
        gq.State(
            x=jnp.asarray(rng.normal(size=3) * 0.3),
            v=jnp.zeros(3),
            R=so3.exp(jnp.asarray(rng.normal(size=3))),
            omega=jnp.zeros(3),
        )
        for _ in range(2)
    ]
    bad = gq.State(x=jnp.asarray([30.0, 0.0, -1.0]), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    s0 = _stack(good[0], bad, good[1])
    batch = gq.Batch(layout="soa")

    def loss(k, remat):
        kk = gq.Gains(kx=k[0], kv=k[1], kR=k[2], kOmega=k[3])
        acc, xN, flags = gq.rollout(
            MAN, s0, P, kk, _summary(), dt=DT, n_steps=40, batch=batch, check_every=8, remat=remat
        )
        return jnp.mean(acc + jnp.sum(xN**2, axis=0)), flags

    (v, fl), g = jax.jit(jax.value_and_grad(lambda k: loss(k, False), has_aux=True))(K0)
    g_remat = jax.jit(jax.grad(lambda k: loss(k, True)[0]))(K0)
    jf = jax.jit(jax.jacfwd(lambda k: loss(k, False)[0]))(K0)
    assert np.asarray(fl)[1] & gq.FLAG_NONFINITE and not np.asarray(fl)[0] & gq.FLAG_NONFINITE
    assert np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(g), np.asarray(jf), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(g_remat), np.asarray(jf), rtol=1e-9)
