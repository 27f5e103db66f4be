"""simulate: Section 7, Proposition 1, recovery from 178 deg, vmap/grad, validation, float32."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _shared import HOVER, HOVER_DT, HOVER_T

import geoquad_jax as gq
from geoquad_jax import so3
from geoquad_jax.plots import segment_end_table

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
MAN7 = gq.maneuvers.paper_section7()  # the default: "waypoint" thrust in (b), (d), bare eq. (36)
DT7 = 1e-3


@pytest.fixture(scope="module")
def section7():
    """THE one Section 7 simulation of this file (float64, dt = 1e-3), shared by the tests below."""
    return gq.simulate(gq.State.hover(), MAN7, P, K, dt=DT7, t_final=12.0)


def _at(tr, t):
    return int(round(t / DT7))


# Reference values at the switch times from the same run at dt = 2.5e-4 (float64, rk4).  Convergence:
# between dt = 1e-3 and 5e-4 these states differ by at most X = 7e-11, between 5e-4 and 2.5e-4 by
# 3e-12 (= X/16: 4th order), so the dt = 1e-3 run is within 16/15 X of the limit; the tolerance below
# (5e-10, ~7 X) leaves room for rounding only.
REF7 = {
    4.0: (
        [7.51850223123, -0.074815978775, -0.424237801787],
        [2.999999543996, -1.282067062744e-07, -1.000000243685e-01],
    ),
    6.0: ([8.253862139526, 0.231464801097, 0.648895690704], [0.696646831107, 0.15222488204, -0.169693626027]),
    8.0: (
        [5.996745673596, -8.005821751561e-04, 2.282548909612e-03],
        [-0.9803576966401, 6.231415353297e-03, 3.068552096225e-06],
    ),
    9.0: ([5.013645695849, -0.290548883938, 0.725390280885], [-0.980896385945, -1.285276123203, 0.21464497125]),
    12.0: (
        [1.409444895798e-04, -2.273438055802e-04, -5.186426950273e-05],
        [-1.667027042121, 1.154760285372e-03, -5.085339604638e-04],
    ),
}
REF7_TOL = 5e-10
# altitude lost in (b): max of x3 (down) over (b) minus x3(4), the max refined by the parabola through the
# three samples around it (the raw sampled max sits below the true one by up to x3'' (dt/2)^2 / 2 = 1.7e-6
# at dt = 1e-3).  dt = 1e-3 vs 5e-4: X = 1.3e-10; vs the dt = 2.5e-4 value below: 1.6e-10.
REF7_LOST = 1.151017379666
REF7_LOST_TOL = 1e-9


def test_section7_states_converge_to_the_fine_reference(section7):
    x, v = np.asarray(section7.state.x), np.asarray(section7.state.v)
    for t, (xr, vr) in REF7.items():
        n = _at(section7, t)
        assert float(section7.t[n]) == pytest.approx(t, abs=1e-12)
        np.testing.assert_allclose(x[n], xr, rtol=0, atol=REF7_TOL, err_msg=f"x({t})")
        np.testing.assert_allclose(v[n], vr, rtol=0, atol=REF7_TOL, err_msg=f"v({t})")


def test_section7_segment_end_errors(section7):
    """Thresholds, from the propositions' exponential rates:

    (a) velocity (Prop. 6): 4 s of decay at the linear rate kv/m = 5.6 1/s from |ev| ~ 1 m/s leaves
        ~1e-10; the attitude transient's coupling leaves more (5e-7 here): |ev| < 1e-5, Psi < 1e-12.
    (b), (d) attitude (Prop. 1): Psi at the switch, against R_d(6) = R_d(9) = I, after 2 s / 1 s of
        decay at rate 8/s (twice the slowest linearized root of J s^2 + kOmega s + kR) while tracking a
        2 pi rad/s spin: Psi(6) < 1e-7, Psi(9) < 1e-4 (8.2e-9 and 1.3e-5 here).
    (c) position (Props. 3-4): the waypoint thrust of (b) holds the vehicle within 1 m of x_c = x_d(6);
        after 2 s at the linear rate 2.8 1/s (roots of s^2 + 5.6 s + 16) |ex| < 0.05 |ex(6)|.
    (e) position, 3 s from |ex(9)| ~ 1.3 m at rate 2.8 1/s: 1.3 e^{-8.4} ~ 3e-4, so |ex| < 1e-3 and
        |ev| < 5e-3 (|ev| ~ |s| |ex| with |s| = 4), Psi < 1e-9.
    """
    rows = {r["segment"]: r for r in segment_end_table(section7, MAN7)}
    assert rows["a"]["ev"] < 1e-5 and rows["a"]["Psi"] < 1e-12
    R = section7.state.R
    psi6 = float(so3.psi(R[_at(section7, 6.0)], jnp.eye(3)))  # R_d(6) = exp(4 pi hat(e2)) = I
    psi9 = float(so3.psi(R[_at(section7, 9.0)], jnp.eye(3)))  # R_d(9) = exp(2 pi hat(e1)) = I
    assert psi6 < 1e-7 and rows["b"]["Psi"] < 1e-6
    assert psi9 < 1e-4 and rows["d"]["Psi"] < 1e-3
    ex6 = float(np.linalg.norm(section7.ex[_at(section7, 6.0)]))
    assert 0.1 < ex6 < 1.0  # (the "projected" thrust of the old reproduction left it ~5 m off)
    assert rows["c"]["ex"] < 0.05 * ex6
    assert rows["e"]["ex"] < 1e-3 and rows["e"]["ev"] < 5e-3 and rows["e"]["Psi"] < 1e-9
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree_util.tree_leaves(section7))
    # the mode schedule (a)-(e)
    np.testing.assert_array_equal(np.asarray(section7.mode)[[0, 4000, 6000, 8000, 9000, 12000]], [2, 0, 1, 0, 1, 1])
    # (e): b1d = e2 and x_d'' = 0, so by Prop. 5 the first body axis converges to e2
    np.testing.assert_allclose(np.asarray(section7.state.R[-1])[:, 0], [0, 1, 0], atol=1e-3)


def test_section7_waypoint_thrust_in_the_attitude_segments(section7):
    """In (b) and (d) the thrust is eq. (19) toward the frozen waypoints [8, 0, 0] and [6, 0, 0]."""
    x, v, R = (np.asarray(a) for a in (section7.state.x, section7.state.v, section7.state.R))
    for t0, t1, xc in ((4.0, 6.0, [8.0, 0, 0]), (8.0, 9.0, [6.0, 0, 0])):
        n = np.arange(_at(section7, t0), _at(section7, t1), 97)
        f = np.einsum(
            "ni,ni->n", 16 * 4.34 * (x[n] - xc) + 5.6 * 4.34 * v[n] + 4.34 * 9.81 * np.array([0, 0, 1.0]), R[n][:, :, 2]
        )
        np.testing.assert_allclose(np.asarray(section7.f)[n], f, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(np.asarray(section7.ex)[n], x[n] - xc, atol=1e-12)


def test_section7_altitude_loss_in_b(section7):
    x3 = np.asarray(section7.state.x[:, 2])
    seg = np.asarray(section7.segment)
    ib = np.nonzero(seg == 1)[0]
    j = ib[np.argmax(x3[ib])]
    y0, y1, y2 = x3[j - 1], x3[j], x3[j + 1]
    peak = y1 - (y2 - y0) ** 2 / (8 * (y2 - 2 * y1 + y0))  # vertex of the parabola through the 3 samples
    lost = peak - x3[ib[0]]
    assert abs(lost - REF7_LOST) < REF7_LOST_TOL, lost
    # the raw sampled max lies below the true one by at most max|x3''| (dt/2)^2 / 2 (|x3''| < 14 m/s^2)
    raw = x3[ib].max() - x3[ib[0]]
    assert REF7_LOST - 14 * (DT7 / 2) ** 2 / 2 <= raw <= REF7_LOST + REF7_LOST_TOL
    # the paper: "the quadrotor altitude decreases by about 1 meter" in (b); 1.15 m is "about 1 meter"
    # (within 25 %), while the old "projected" reading of the unprinted thrust law gives 0.80 m
    assert 0.75 < lost < 1.25


def test_section7_default_has_no_heading_degeneracy(section7):
    # the bare eq. (36) (heading_tol=None) with the waypoint thrust never comes near b3c || b1d
    fl = np.asarray(section7.flags)
    assert not np.any(fl & (gq.FLAG_HEADING_DEGENERATE | gq.FLAG_HEADING_NEAR_DEGENERATE))
    assert int(fl[-1]) == 0, gq.describe_flags(int(fl[-1]))
    # directly: sin(b3c, b1d) stays well above the near-degenerate threshold 0.05 in (a), (c), (e)
    b3c = np.asarray(section7.Rc)[:, :, 2]
    seg = np.asarray(section7.segment)
    b1d = np.where((seg == 4)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])  # e2 in (e), e1 in (a), (c)
    mode = np.asarray(section7.mode)
    sin = np.linalg.norm(np.cross(b3c, b1d), axis=1)
    assert sin[mode != 0].min() > 0.2


@pytest.mark.slow
def test_section7_projected_variant_reports_the_heading_singularity():
    # the old reproduction ("projected" thrust, heading_tol 0.1): (c) starts ~5 m ahead of x_d(6) and
    # drives b3c through b1d = e1 at t ~ 6.08 s: the run must say so
    man = gq.maneuvers.paper_section7("projected", 0.1)
    tr = gq.simulate(gq.State.hover(), man, P, K, dt=2e-3, t_final=6.2)
    fl = np.asarray(tr.flags)
    assert float(np.linalg.norm(tr.ex[3000])) > 3.0
    assert int(fl[-1]) & gq.FLAG_HEADING_DEGENERATE
    assert not int(fl[2999]) & gq.FLAG_HEADING_DEGENERATE
    assert np.all(np.isfinite(np.asarray(tr.state.x)))


def _attitude_run(R0, Om0, T=6.0):
    def Rd(t):
        return so3.exp(jnp.stack([0.2 * jnp.sin(t), 0.3 * t, 0.0 * t]))

    seg = gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd), gq.AttitudeControl(thrust="hover"))
    s0 = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=R0, omega=Om0)
    return gq.simulate(s0, seg, P, K, dt=2e-3, t_final=T), Rd


def test_proposition1_exponential_decay_and_lyapunov():
    """Prop. 1 from (12)-(13): Psi decays exponentially, Psi(t) <= min{2, alpha e^{-beta t}} (14), and the
    Lyapunov function of the proof, V = eOmega.J eOmega / 2 + kR Psi, never increases.

    The rate: with (11) the error dynamics are J eOmega' = -kR eR - kOmega eOmega, eR' -> eOmega near
    R = R_d, so per body axis J_i s^2 + kOmega s + kR = 0; the slowest root is lam = -3.98 1/s (axis 1)
    and Psi ~ |eR|^2 / 2 decays at 2 lam."""
    Rd0 = np.eye(3)
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    R0 = so3.exp(jnp.asarray(axis * np.deg2rad(170)))
    Jd = np.diag(np.asarray(P.J))
    lam_max = Jd.max()
    # eOmega(0) inside the bound (13): |eOmega|^2 < 2/lam_max kR (2 - Psi)
    psi0 = float(so3.psi(R0, jnp.asarray(Rd0)))
    bound = 2 / lam_max * 8.81 * (2 - psi0)
    tr, _ = _attitude_run(R0, jnp.zeros(3))
    eO0 = float(np.linalg.norm(tr.eOmega[0]))
    assert psi0 < 2 and eO0**2 < bound  # (12), (13)
    Psi = np.asarray(tr.Psi)
    t = np.asarray(tr.t)
    assert Psi[0] > 1.9  # a large initial error: 170 deg
    # the converged part (Psi < 1e-3), above rounding (Psi > 1e-14): log Psi is a line of slope 2 lam
    roots = [np.roots([j, 2.54, 8.81]) for j in Jd]
    assert all(np.all(np.isreal(r)) for r in roots)
    slow = max(float(np.max(np.real(r))) for r in roots)  # -3.98
    conv = (Psi < 1e-3) & (Psi > 1e-14)
    assert conv.sum() > 500
    rate, _ = np.polyfit(t[conv], np.log(Psi[conv]), 1)
    assert 1.05 * 2 * slow < rate < 0.95 * 2 * slow, (rate, 2 * slow)  # negative, ~ -8 1/s
    # (14) as a prediction: alpha, beta from the first half, checked on the second half
    half = t <= 3.0
    c1 = conv & half
    beta = -0.95 * np.polyfit(t[c1], np.log(Psi[c1]), 1)[0]
    alpha = float(np.max(Psi[half] * np.exp(beta * t[half])))
    assert beta > 0 and alpha < 1e4
    late = ~half
    env = np.minimum(2.0, alpha * np.exp(-beta * t[late]))
    assert np.all(Psi[late] <= env), np.max(Psi[late] / env)
    assert np.all(Psi < 2.0)
    eO = np.asarray(tr.eOmega)
    V = 0.5 * np.einsum("ni,ij,nj->n", eO, np.asarray(P.J), eO) + 8.81 * Psi
    assert np.all(np.diff(V) <= 1e-9 * V[0])
    assert V[-1] < 1e-12 * V[0]


@pytest.mark.slow  # a 6 s horizon; the slow tier's certified-sample studies cover position mode too
def test_position_mode_recovers_from_178_degrees():
    R0 = so3.exp(jnp.asarray([0.0, 1.0, 1.0]) / np.sqrt(2) * np.deg2rad(178))
    s0 = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=R0, omega=jnp.zeros(3))
    tr = gq.simulate(s0, gq.maneuvers.hover(), P, K, dt=2e-3, t_final=6.0)
    assert float(tr.Psi[0]) > 1.99
    assert float(jnp.linalg.norm(tr.ex[-1])) < 1e-2 and float(tr.Psi[-1]) < 1e-6


# ---- vmap and gradients --------------------------------------------------------------


def _loss(kvec, R, m, s0):
    k = gq.Gains(kx=kvec[0], kv=kvec[1], kR=kvec[2], kOmega=kvec[3])
    # Euler: forward-mode vs central differences does not depend on the integrator (the tuner's
    # tests do the same; RK4's gradient runs in the README and in the slow tier's remat test)
    tr = gq.simulate(s0.replace(R=R), HOVER, P.replace(m=m), k, dt=HOVER_DT, t_final=HOVER_T, integrator="euler")
    return jnp.mean(jnp.sum(tr.ex**2, axis=1)) + jnp.mean(tr.Psi)


def _loss_and_jac(kvec, R, m, s0):
    """(loss, its forward-mode Jacobian in the 4 gains, R and m): one program for the value (the
    central differences below) and the derivative."""
    both = lambda kv, r, mm: (_loss(kv, r, mm, s0),) * 2  # noqa: E731  (the value, and the same as aux)
    jac, val = jax.jacfwd(both, argnums=(0, 1, 2), has_aux=True)(kvec, R, m)
    return val, jac


# compiled once for the two tests below
LOSS_JAC = jax.jit(_loss_and_jac)


def LOSS(*args):
    return LOSS_JAC(*args)[0]


def JAC(*args):
    return LOSS_JAC(*args)[1]


S_TILT = gq.State(
    x=jnp.zeros(3), v=jnp.asarray([0.2, 0.0, 0.0]), R=so3.exp(jnp.asarray([0.9, -0.4, 0.2])), omega=jnp.zeros(3)
)
K0 = jnp.asarray([16 * 4.34, 5.6 * 4.34, 8.81, 2.54])
M0 = jnp.asarray(4.34)


def test_grad_matches_central_differences():
    # forward mode (4 gains, and the mass); reverse mode is checked against it in the tuner's tests
    g, _, gm = JAC(K0, S_TILT.R, M0, S_TILT)
    for i in range(4):
        h = 1e-5 * K0[i]
        e = jnp.zeros(4).at[i].set(h)
        fd = (LOSS(K0 + e, S_TILT.R, M0, S_TILT) - LOSS(K0 - e, S_TILT.R, M0, S_TILT)) / (2 * h)
        assert abs(float(g[i] - fd)) <= 1e-6 * max(abs(float(fd)), 1e-8) + 1e-10, (i, g[i], fd)
    h = 1e-5 * M0
    fd = (LOSS(K0, S_TILT.R, M0 + h, S_TILT) - LOSS(K0, S_TILT.R, M0 - h, S_TILT)) / (2 * h)
    assert abs(float(gm - fd)) <= 1e-6 * max(abs(float(fd)), 1e-8) + 1e-10, (gm, fd)


def test_grad_wrt_state_and_params_finite_from_near_pi():
    s = S_TILT.replace(R=so3.exp(jnp.asarray([0.0, 0.0, np.pi - 1e-3])))
    gk, gR, gm = JAC(K0, s.R, M0, s)
    assert np.all(np.isfinite(np.asarray(gR))) and np.isfinite(float(gm)) and np.all(np.isfinite(np.asarray(gk)))
    assert float(jnp.abs(gm)) > 0


@pytest.mark.slow
def test_simulate_inside_a_user_jit_matches_top_level():
    # compiler options apply only at top level; nested (constant or traced arguments) must work too
    top = gq.simulate(S_TILT, HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T)
    const = jax.jit(lambda: gq.simulate(S_TILT, HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T).state.x)()
    traced = jax.jit(lambda s: gq.simulate(s, HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T).state.x)(S_TILT)
    np.testing.assert_allclose(const, top.state.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traced, top.state.x, rtol=0, atol=1e-12)


def test_no_recompilation_when_states_gains_params_change():
    import dataclasses

    from geoquad_jax._parallel import compile_count

    # the first call compiles the simulation and the eager casts of Python floats (weak types)
    gq.simulate(
        S_TILT,
        HOVER,
        dataclasses.replace(P, m=4.0),
        dataclasses.replace(K, kR=8.0, kOmega=jnp.asarray(2.5)),
        dt=5e-3,
        t_final=1.0,
    )
    s1 = S_TILT.replace(x=S_TILT.x + 1.0, omega=jnp.asarray([0.3, -0.2, 0.1]))
    p1 = dataclasses.replace(P, m=5.0, J=P.J * 1.1)  # Python float: cast before the jit
    k1 = dataclasses.replace(K, kR=9.5, kOmega=jnp.asarray(3.0))
    n = compile_count()  # (after building the inputs: their eager ops compile too)
    tr = gq.simulate(s1, HOVER, p1, k1, dt=HOVER_DT, t_final=HOVER_T)
    assert compile_count() == n
    assert float(tr.state.x[0, 0]) == pytest.approx(1.0)


@pytest.mark.slow
def test_vmap_over_states_gains_params_with_flags():
    """One vmapped call over states, gains and params together; the last sample has a bad
    mass and a non-rotation R, which inside a batch are flagged, not raised."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    Rs = jnp.concatenate([jax.vmap(so3.random_rotation)(keys), 1.1 * jnp.eye(3)[None]])
    s0 = gq.State(x=jnp.zeros((4, 3)), v=jnp.zeros((4, 3)), R=Rs, omega=jnp.zeros((4, 3)))
    kR = jnp.asarray([8.81, 6.0, 10.0, 8.81])
    ms = jnp.asarray([4.34, 3.5, 5.0, -1.0])
    sim = lambda s, kr, m: gq.simulate(s, HOVER, P.replace(m=m), K.replace(kR=kr), dt=HOVER_DT, t_final=HOVER_T)  # noqa: E731
    trb = jax.vmap(sim)(s0, kR, ms)
    assert trb.state.x.shape == (4, 201, 3)
    one = lambda a: a[0]  # noqa: E731
    tr0 = gq.simulate(jax.tree_util.tree_map(one, s0), HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T)
    np.testing.assert_allclose(trb.state.x[0], tr0.state.x, atol=1e-12)
    assert np.all(np.isfinite(np.asarray(trb.state.x[:3])))
    assert [int(f) & (gq.FLAG_BAD_PARAMS | gq.FLAG_BAD_INITIAL_R) for f in trb.flags[:3, -1]] == [0, 0, 0]
    assert int(trb.flags[3, -1]) & gq.FLAG_BAD_PARAMS and int(trb.flags[3, -1]) & gq.FLAG_BAD_INITIAL_R


def test_float32_runs_and_matches_float64():
    p32 = gq.QuadParams.paper(jnp.float32)
    k32 = gq.Gains.paper(p32, dtype=jnp.float32)
    s32 = S_TILT.astype(jnp.float32)
    tr32 = gq.simulate(s32, HOVER, p32, k32, dt=HOVER_DT, t_final=HOVER_T)
    tr64 = gq.simulate(S_TILT, HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T)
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
        gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3)), gq.AttitudeControl(thrust="eq15"))
    with pytest.raises(TypeError):
        gq.AttitudeCommand(Rd=np.eye(3), thrust="eq15")  # the thrust law is the controller's, not the command's


def test_nan_command_raises():
    cmd = gq.PositionCommand(xd=lambda t: jnp.stack([t, jnp.nan * t, 0.0 * t]))
    with pytest.raises(ValueError, match="not finite"):
        gq.simulate(gq.State.hover(), cmd, P, K, dt=1e-3, t_final=0.01)


def test_mixer_roundtrip_and_determinant():
    M4 = np.asarray(gq.mixer_matrix(P))
    np.testing.assert_allclose(np.linalg.det(M4), 8 * 8.004e-3 * 0.315**2, rtol=1e-12)  # eq. (1)
    fi = jnp.asarray([10.0, 11.0, 9.5, 12.0])
    f, M = gq.wrench_from_thrusts(fi, P)
    np.testing.assert_allclose(M4 @ np.asarray(fi), np.concatenate([[f], M]), atol=1e-12)
    np.testing.assert_allclose(gq.thrusts_from_wrench(f, M, P), fi, atol=1e-12)
    f2, M2, sat = gq.saturate_wrench(f, M, P, 11.0)
    assert bool(sat)
    np.testing.assert_allclose(gq.thrusts_from_wrench(f2, M2, P), np.clip(np.asarray(fi), 0, 11.0), atol=1e-12)


@pytest.mark.slow  # compiles the whole five-mode maneuver; the CLI's error paths run in the default tier
def test_cli_maneuver_paper_writes_figure_and_json(tmp_path):
    """The README's first command, `geoquad maneuver paper`, on a short horizon (defaults otherwise)."""
    import json

    from geoquad_jax.cli import main

    out = tmp_path / "m"
    assert main(["maneuver", "paper", "--t-final", "0.5", "--out", str(out)]) == 0
    png = out / "maneuver_paper.png"
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "maneuver_paper.json").read_text())
    assert [r["segment"] for r in res["segments"]] == ["a"]  # 0.5 s: segment (a) only
    r = res["segments"][0]
    assert r["mode"] == "velocity" and all(math.isfinite(r[k]) for k in ("ev", "Psi", "eOmega"))
    assert res["flags"] == 0 and res["dt"] == 1e-3
