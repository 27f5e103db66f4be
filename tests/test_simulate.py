"""simulate: Section 7, Proposition 1, recovery from 178 deg, vmap/grad, validation, float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import so3
from geoquad_jax.plots import segment_end_table

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
MAN7 = gq.maneuvers.paper_section7()


@pytest.fixture(scope="module")
def section7():
    return gq.simulate(gq.State.hover(), MAN7, P, K, dt=1e-3, t_final=12.0)


def test_section7_segment_end_errors(section7):
    """Thresholds, from the propositions' exponential rates:

    (a) velocity (Prop. 6): 4 s of exponential decay at the linear rate kv/m = 5.6 1/s from
        |ev(0)| ~ 1 m/s: |ev| < 1e-4, Psi < 1e-8.
    (b), (d) attitude (Prop. 1): Psi < 1e-6 after 2 s, < 1e-3 after 1 s (tracking a 2 pi rad/s spin).
    (c) position (Props. 3-4) starts ~5 m off x_d(6) with a tumbling vehicle: after 2 s the
        linear decay e^{-2.8 t} allows a 0.004 factor; we ask |ex| < 0.05 |ex(6)|.
    (e) position, 3 s from < 1 m: |ex|, |ev| < 1e-2, Psi < 1e-6.
    """
    rows = {r["segment"]: r for r in segment_end_table(section7, MAN7)}
    assert rows["a"]["ev"] < 1e-4 and rows["a"]["Psi"] < 1e-8
    assert rows["b"]["Psi"] < 1e-6
    ex6 = float(np.linalg.norm(section7.ex[6000]))
    assert ex6 > 3.0  # the printed x_d(t) = [14 - t, 0, 0] starts far behind the vehicle
    assert rows["c"]["ex"] < 0.05 * ex6
    assert rows["d"]["Psi"] < 1e-3
    assert rows["e"]["ex"] < 1e-2 and rows["e"]["ev"] < 1e-2 and rows["e"]["Psi"] < 1e-6
    assert np.all(np.isfinite(np.asarray(section7.state.x)))
    # the mode schedule (a)-(e)
    np.testing.assert_array_equal(np.asarray(section7.mode)[[0, 4000, 6000, 8000, 9000, 12000]], [2, 0, 1, 0, 1, 1])
    # (e): b1d = e2 and x_d'' = 0, so by Prop. 5 the first body axis converges to e2
    np.testing.assert_allclose(np.asarray(section7.state.R[-1])[:, 0], [0, 1, 0], atol=1e-3)


def test_section7_altitude_loss_in_b(section7):
    x3 = np.asarray(section7.state.x[4000:6000, 2])
    lost = x3.max() - x3[0]
    assert 0.3 < lost < 1.5  # the paper: "the quadrotor altitude decreases by 1 meter"


def test_section7_heading_singularity_is_reported(section7):
    # as printed, (c) drives b3c through b1d = e1: the run must say so
    assert int(section7.flags[-1]) & gq.FLAG_HEADING_DEGENERATE
    assert not int(section7.flags[5999]) & gq.FLAG_HEADING_DEGENERATE


def _attitude_run(R0, Om0, T=6.0):
    def Rd(t):
        return so3.exp(jnp.stack([0.2 * jnp.sin(t), 0.3 * t, 0.0 * t]))

    cmd = gq.AttitudeCommand(Rd=Rd, thrust="hover")
    s0 = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=R0, omega=Om0)
    return gq.simulate(s0, cmd, P, K, dt=2e-3, t_final=T), Rd


def test_proposition1_exponential_decay_and_lyapunov():
    """From (12)-(13): Psi decays exponentially, (14) holds, and the Lyapunov function of the
    proof, V = eOmega.J eOmega / 2 + kR Psi, never increases."""
    Rd0 = np.eye(3)
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    R0 = so3.exp(jnp.asarray(axis * np.deg2rad(170)))
    lam = 0.1377
    # eOmega(0) inside the bound (13): |eOmega|^2 < 2/lam_max kR (2 - Psi)
    psi0 = float(so3.psi(R0, jnp.asarray(Rd0)))
    bound = 2 / lam * 8.81 * (2 - psi0)
    tr, _ = _attitude_run(R0, jnp.zeros(3))
    eO0 = float(np.linalg.norm(tr.eOmega[0]))
    assert psi0 < 2 and eO0 ** 2 < bound  # (12), (13)
    Psi = np.asarray(tr.Psi)
    t = np.asarray(tr.t)
    assert Psi.max() <= 2.0  # (14): Psi <= min{2, ...}
    tail = t > 2.0
    rate = -np.polyfit(t[tail], np.log(Psi[tail]), 1)[0]
    assert rate > 1.0  # exponential decay with a fitted rate > 0 (here ~2/s or more)
    beta = rate / 2
    alpha = np.max(Psi * np.exp(beta * t))
    assert np.all(Psi <= alpha * np.exp(beta * t) + 1e-15) and alpha < 50  # (14)
    eO = np.asarray(tr.eOmega)
    V = 0.5 * np.einsum("ni,ij,nj->n", eO, np.asarray(P.J), eO) + 8.81 * Psi
    assert np.all(np.diff(V) <= 1e-9 * V[0])


def test_position_mode_recovers_from_178_degrees():
    R0 = so3.exp(jnp.asarray([0.0, 1.0, 1.0]) / np.sqrt(2) * np.deg2rad(178))
    s0 = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=R0, omega=jnp.zeros(3))
    tr = gq.simulate(s0, gq.maneuvers.hover(), P, K, dt=2e-3, t_final=6.0)
    assert float(tr.Psi[0]) > 1.99
    assert float(jnp.linalg.norm(tr.ex[-1])) < 1e-2 and float(tr.Psi[-1]) < 1e-6


# ---- vmap and gradients --------------------------------------------------------------

HOVER = gq.maneuvers.hover((0.5, -0.5, -1.0))


def _loss(kvec, s0):
    k = gq.Gains(kx=kvec[0], kv=kvec[1], kR=kvec[2], kOmega=kvec[3])
    tr = gq.simulate(s0, HOVER, P, k, dt=5e-3, t_final=1.0)
    return jnp.mean(jnp.sum(tr.ex ** 2, axis=1)) + jnp.mean(tr.Psi)


S_TILT = gq.State(x=jnp.zeros(3), v=jnp.asarray([0.2, 0.0, 0.0]), R=so3.exp(jnp.asarray([0.9, -0.4, 0.2])), omega=jnp.zeros(3))
K0 = jnp.asarray([16 * 4.34, 5.6 * 4.34, 8.81, 2.54])


def test_grad_matches_central_differences():
    # forward mode (4 gains); reverse mode is checked against it in the tuner's tests
    g = jax.jacfwd(_loss)(K0, S_TILT)
    f = jax.jit(_loss)
    for i in range(4):
        h = 1e-5 * K0[i]
        e = jnp.zeros(4).at[i].set(h)
        fd = (f(K0 + e, S_TILT) - f(K0 - e, S_TILT)) / (2 * h)
        assert abs(float(g[i] - fd)) <= 1e-6 * max(abs(float(fd)), 1e-8) + 1e-10, (i, g[i], fd)


def test_simulate_inside_a_user_jit_matches_top_level():
    # compiler options apply only at top level; nested (constant or traced arguments) must work too
    top = gq.simulate(S_TILT, HOVER, P, K, dt=5e-3, t_final=1.0)
    const = jax.jit(lambda: gq.simulate(S_TILT, HOVER, P, K, dt=5e-3, t_final=1.0).state.x)()
    traced = jax.jit(lambda s: gq.simulate(s, HOVER, P, K, dt=5e-3, t_final=1.0).state.x)(S_TILT)
    np.testing.assert_allclose(const, top.state.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traced, top.state.x, rtol=0, atol=1e-12)


def test_no_recompilation_when_states_gains_params_change():
    import dataclasses

    from geoquad_jax import _simulate as S

    gq.simulate(S_TILT, HOVER, P, K, dt=5e-3, t_final=1.0)
    n = S._simulate._cache_size()
    s1 = S_TILT.replace(x=S_TILT.x + 1.0, omega=jnp.asarray([0.3, -0.2, 0.1]))
    p1 = dataclasses.replace(P, m=5.0, J=P.J * 1.1)  # Python float: cast before the jit
    k1 = dataclasses.replace(K, kR=9.5, kOmega=jnp.asarray(3.0))
    tr = gq.simulate(s1, HOVER, p1, k1, dt=5e-3, t_final=1.0)
    assert S._simulate._cache_size() == n
    assert float(tr.state.x[0, 0]) == pytest.approx(1.0)


def test_grad_wrt_state_and_params_finite_from_near_pi():
    s = S_TILT.replace(R=so3.exp(jnp.asarray([0.0, 0.0, np.pi - 1e-3])))

    def lp(R, m):
        tr = gq.simulate(s.replace(R=R), HOVER, P.replace(m=m), K, dt=5e-3, t_final=1.0)
        return jnp.mean(jnp.sum(tr.ex ** 2, axis=1)) + jnp.mean(tr.Psi)

    gR, gm = jax.jacfwd(lp, argnums=(0, 1))(s.R, jnp.asarray(4.34))
    assert np.all(np.isfinite(np.asarray(gR))) and np.isfinite(float(gm))
    assert float(jnp.abs(gm)) > 0


def test_vmap_over_states_gains_params_with_flags():
    """One vmapped call over states, gains and params together; the last sample has a bad
    mass and a non-rotation R, which inside a batch are flagged, not raised."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    Rs = jnp.concatenate([jax.vmap(so3.random_rotation)(keys), 1.1 * jnp.eye(3)[None]])
    s0 = gq.State(x=jnp.zeros((4, 3)), v=jnp.zeros((4, 3)), R=Rs, omega=jnp.zeros((4, 3)))
    kR = jnp.asarray([8.81, 6.0, 10.0, 8.81])
    ms = jnp.asarray([4.34, 3.5, 5.0, -1.0])
    sim = lambda s, kr, m: gq.simulate(s, HOVER, P.replace(m=m), K.replace(kR=kr), dt=5e-3, t_final=1.0)  # noqa: E731
    trb = jax.vmap(sim)(s0, kR, ms)
    assert trb.state.x.shape == (4, 201, 3)
    one = lambda a: a[0]  # noqa: E731
    tr0 = gq.simulate(jax.tree_util.tree_map(one, s0), HOVER, P, K, dt=5e-3, t_final=1.0)
    np.testing.assert_allclose(trb.state.x[0], tr0.state.x, atol=1e-12)
    assert np.all(np.isfinite(np.asarray(trb.state.x[:3])))
    assert [int(f) & (gq.FLAG_BAD_PARAMS | gq.FLAG_BAD_INITIAL_R) for f in trb.flags[:3, -1]] == [0, 0, 0]
    assert int(trb.flags[3, -1]) & gq.FLAG_BAD_PARAMS and int(trb.flags[3, -1]) & gq.FLAG_BAD_INITIAL_R


def test_float32_runs_and_matches_float64():
    p32 = gq.QuadParams.paper(jnp.float32)
    k32 = gq.Gains.paper(p32, dtype=jnp.float32)
    s32 = S_TILT.astype(jnp.float32)
    tr32 = gq.simulate(s32, HOVER, p32, k32, dt=5e-3, t_final=1.0)
    tr64 = gq.simulate(S_TILT, HOVER, P, K, dt=5e-3, t_final=1.0)
    assert tr32.state.x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(tr32.state.x), np.asarray(tr64.state.x), atol=1e-4)


# ---- validation at the API boundary ---------------------------------------------------

@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(params=P.replace(m=jnp.asarray(0.0))), "mass"),
        (dict(params=P.replace(J=jnp.diag(jnp.asarray([0.1, -0.1, 0.1])))), "positive definite"),
        (dict(params=P.replace(J=jnp.asarray([[0.1, 0.05, 0], [0, 0.1, 0], [0, 0, 0.1]]))), "symmetric"),
        (dict(params=P.replace(d=jnp.asarray(0.0))), "singular"),
        (dict(params=P.replace(c_tf=jnp.asarray(0.0))), "singular"),
        (dict(s0=gq.State.hover(R=jnp.eye(3) * 1.01)), "not a rotation"),
        (dict(s0=gq.State.hover(R=-jnp.eye(3))), "not a rotation"),
        (dict(s0=gq.State(x=jnp.zeros((2, 3)), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))), "shape"),
        (dict(dt=0.0), "dt"),
        (dict(dt=-1e-3), "dt"),
        (dict(t_final=1e-4), "t_final"),
        (dict(t_final=0.0105), "whole number"),
        (dict(gains=K.replace(kR=jnp.asarray(-1.0))), "gains.kR"),
        (dict(integrator="rk45"), "unknown integrator"),
    ],
)
def test_bad_input_raises(kw, msg):
    args = dict(s0=gq.State.hover(), maneuver=HOVER, params=P, gains=K, dt=1e-3, t_final=0.01)
    args.update(kw)
    with pytest.raises((ValueError, TypeError), match=msg):
        gq.simulate(**args)


def test_bad_maneuvers_raise():
    c = gq.PositionCommand(xd=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="increase"):
        gq.Maneuver([gq.Segment(0.0, c), gq.Segment(2.0, c), gq.Segment(1.0, c)])
    with pytest.raises(ValueError, match="t = 0"):
        gq.Maneuver([gq.Segment(1.0, c)])
    with pytest.raises(TypeError):
        gq.Segment(0.0, "not a command")
    with pytest.raises(ValueError, match="x3d"):
        gq.AttitudeCommand(Rd=np.eye(3), thrust="eq15")


def test_nan_command_raises():
    cmd = gq.PositionCommand(xd=lambda t: jnp.stack([t, jnp.nan * t, 0.0 * t]))
    with pytest.raises(ValueError, match="not finite"):
        gq.simulate(gq.State.hover(), cmd, P, K, dt=1e-3, t_final=0.01)


def test_mixer_roundtrip_and_determinant():
    M4 = np.asarray(gq.mixer_matrix(P))
    np.testing.assert_allclose(np.linalg.det(M4), 8 * 8.004e-3 * 0.315 ** 2, rtol=1e-12)  # eq. (1)
    fi = jnp.asarray([10.0, 11.0, 9.5, 12.0])
    f, M = gq.wrench_from_thrusts(fi, P)
    np.testing.assert_allclose(M4 @ np.asarray(fi), np.concatenate([[f], M]), atol=1e-12)
    np.testing.assert_allclose(gq.thrusts_from_wrench(f, M, P), fi, atol=1e-12)
    f2, M2, sat = gq.saturate_wrench(f, M, P, 11.0)
    assert bool(sat)
    np.testing.assert_allclose(gq.thrusts_from_wrench(f2, M2, P), np.clip(np.asarray(fi), 0, 11.0), atol=1e-12)
