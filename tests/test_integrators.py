"""Integrators: RK4 and RKMK4 orders, SO(3) preservation of the Lie-group method, free rigid-body energy."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import so3

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)


def _xd(t):
    return jnp.stack([jnp.sin(t), jnp.cos(0.5 * t) - 1.0, -0.2 * t])


CMD = gq.PositionCommand(xd=_xd)
S0 = gq.State(
    x=jnp.asarray([0.2, -0.1, 0.1]),
    v=jnp.zeros(3),
    R=so3.exp(jnp.asarray([0.8, 0.3, -0.5])),
    omega=jnp.asarray([0.3, 0.2, -0.4]),
)


@functools.partial(jax.jit, static_argnames="integrator")
def _run(dt, n, integrator):
    """n steps of the integrator on the closed-loop vector field from S0, t = i dt; dt and n traced,
    so one compilation per integrator serves every step size."""
    F = gq.closed_loop(gq.Maneuver([gq.Segment(0.0, CMD)]), P, K, 0)  # the vector field simulate integrates
    method = gq.INTEGRATORS[integrator]
    return jax.lax.fori_loop(0, n, lambda i, s: method(F, s, i * dt, dt)[0], S0)


@functools.cache
def _final(integrator, dt, T=1.0):
    n = int(round(T / dt))
    s = _run(jnp.asarray(dt), jnp.asarray(n, jnp.int32), integrator)
    return jax.tree_util.tree_map(np.asarray, s)


@pytest.mark.slow  # two rkmk4 compiles; the orders of every integrator are in the default tier
def test_traced_step_size_loop_equals_simulate():
    tr = gq.simulate(S0, CMD, P, K, dt=1 / 80, t_final=1.0, integrator="rkmk4", save_every=80)
    got = _final("rkmk4", 1 / 80)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(tr.state)):
        np.testing.assert_allclose(a, np.asarray(b)[-1], rtol=0, atol=1e-12)


def _err(a, b):
    return np.sqrt(
        np.sum((a.x - b.x) ** 2)
        + np.sum((a.v - b.v) ** 2)
        + np.sum((a.R - b.R) ** 2)
        + np.sum((a.omega - b.omega) ** 2)
    )


def _orders(integrator):
    """Errors at dt, dt/2, dt/4 against a fine reference of the same method (float64) and the
    observed orders log2(e(dt) / e(dt/2)), log2(e(dt/2) / e(dt/4))."""
    ref = _final(integrator, 1 / 2560)
    dts = [1 / 80, 1 / 160, 1 / 320]
    errs = [_err(_final(integrator, dt), ref) for dt in dts]
    return [np.log2(errs[0] / errs[1]), np.log2(errs[1] / errs[2])], errs


def test_rk4_is_fourth_order():
    orders, errs = _orders("rk4")
    assert all(abs(q - 4) < 0.3 for q in orders), (orders, errs)
    assert errs[-1] < 1e-7  # (the reference's own error, (1/8)^4 of e(dt/4), is below 1e-3 of it)


def test_rkmk4_is_fourth_order():
    orders, errs = _orders("rkmk4")
    assert all(abs(q - 4) < 0.3 for q in orders), (orders, errs)
    assert errs[-1] < 1e-7


def test_rkmk4_agrees_with_rk4():
    # two 4th-order methods: their difference at dt is O(dt^4), far below either's error at 1/80
    assert _err(_final("rkmk4", 1 / 2560), _final("rk4", 1 / 2560)) < 1e-10
    assert _err(_final("rkmk4", 1 / 80), _final("rk4", 1 / 80)) > 1e-12  # (they are different methods)


def test_euler_is_first_order():
    ref = _final("rk4", 1 / 2560)
    e = [_err(_final("euler", dt), ref) for dt in (1 / 160, 1 / 320)]
    assert abs(np.log2(e[0] / e[1]) - 1) < 0.2, e


def _free_body(s, t):
    """Free rigid body with gravity: f = 0, M = 0 (the controller output is unused)."""
    return gq.dynamics(s, jnp.zeros(()), jnp.zeros(3), P), None


@functools.partial(jax.jit, static_argnames=("method", "n"))
def _run_free(s, dt, method, n):
    step = gq.INTEGRATORS[method]

    def body(s, i):
        s2, _ = step(_free_body, s, i * dt, dt)
        E = 0.5 * s2.omega @ (P.J @ s2.omega)
        return s2, (so3.orthogonality_error(s2.R), E)

    return jax.lax.scan(body, s, jnp.arange(n))


FREE0 = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.asarray([4.0, 0.05, 1.0]))


def test_rkmk4_stays_on_so3_without_projection():
    _, (orth, _) = _run_free(FREE0, 1e-3, "rkmk4", 100_000)
    assert float(jnp.max(orth)) < 1e-12


def test_free_rigid_body_energy():
    E0 = 0.5 * FREE0.omega @ (P.J @ FREE0.omega)
    drifts = []
    for dt in (4e-3, 2e-3):
        _, (_, E) = _run_free(FREE0, dt, "rk4", int(round(10 / dt)))
        drifts.append(float(jnp.max(jnp.abs(E - E0)) / E0))
    # RK4 does not conserve energy exactly, but its drift is tiny and shrinks as dt^4
    assert drifts[0] < 1e-7
    assert 8 < drifts[0] / drifts[1] < 40, drifts
    # Lie-Euler (first order) drifts far more: the test would notice an integrator swap
    _, (_, E1) = _run_free(FREE0, 2e-3, "euler", 5000)
    assert float(jnp.max(jnp.abs(E1 - E0)) / E0) > 100 * drifts[1]


def test_free_body_translation_is_free_fall():
    sN, _ = _run_free(FREE0.replace(v=jnp.asarray([1.0, 0.0, 0.0])), 1e-3, "rkmk4", 1000)
    np.testing.assert_allclose(sN.x, [1.0, 0.0, 0.5 * 9.81], rtol=1e-10)
