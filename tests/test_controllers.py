"""Controllers against hand derivations, and the exact Omega_c / Omega_c_dot against
central finite differences of R_c along simulated closed-loop trajectories."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import so3

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
m, g = 4.34, 9.81
J = np.diag([0.0820, 0.0845, 0.1377])
E3 = np.array([0.0, 0.0, 1.0])


def pref(xd=(0, 0, 0), xd_dot=(0, 0, 0), xd_ddot=(0, 0, 0), b1d=(1, 0, 0)):
    z = jnp.zeros(3)
    return gq.PositionRef(
        xd=jnp.asarray(xd, float), xd_dot=jnp.asarray(xd_dot, float), xd_ddot=jnp.asarray(xd_ddot, float),
        xd_dddot=z, xd_ddddot=z, b1d=jnp.asarray(b1d, float), b1d_dot=z, b1d_ddot=z,
    )


def test_position_hover_equilibrium():
    out = gq.position_control(gq.State.hover(), pref(), P, K)
    np.testing.assert_allclose(out.f, m * g, rtol=1e-12)  # eq. (19): f = m g e3 . e3
    np.testing.assert_allclose(out.M, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.Rc, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out.Omegac, 0.0, atol=1e-12)
    assert int(out.flags) == 0


def test_position_control_hand_derivation():
    # at rest at x = (1, 0, 0), R = I: A = -kx ex - m g e3 (eq. 23)
    s = gq.State.hover(x=(1.0, 0.0, 0.0))
    out = gq.position_control(s, pref(), P, K)
    kx = 16 * m
    A = -kx * np.array([1.0, 0, 0]) - m * g * E3
    b3c = -A / np.linalg.norm(A)
    np.testing.assert_allclose(out.f, -A @ E3, rtol=1e-12)  # eq. (19) with R e3 = e3
    np.testing.assert_allclose(out.Rc[:, 2], b3c, atol=1e-12)
    b1c = -np.cross(b3c, np.cross(b3c, [1.0, 0, 0]))
    b1c /= np.linalg.norm(b1c)  # eq. (36)
    np.testing.assert_allclose(out.Rc[:, 0], b1c, atol=1e-12)
    np.testing.assert_allclose(out.Rc[:, 1], np.cross(b3c, b1c), atol=1e-12)
    Rc = np.asarray(out.Rc)
    D = Rc.T - Rc  # eq. (21) with R = I: eR = (Rc^T - Rc)^vee / 2
    np.testing.assert_allclose(out.eR, 0.5 * np.array([D[2, 1], D[0, 2], D[1, 0]]), atol=1e-12)
    # at rest, A' = -kv v' with v' = g e3 - f/m e3 = (kx ex . e3 ...) -> purely vertical here: v' = 0
    # since f = m g; so A' = 0 and Omega_c = 0, but A'' = -kv * (-(f' e3)/m) with f' = 0 -> 0.
    np.testing.assert_allclose(out.Omegac, 0.0, atol=1e-10)
    # the moment (20) with Omega = 0, Omega_c = 0: M = -kR eR - J(0 - Rc... ) Omegac_dot terms
    Ocd = np.asarray(out.Omegac_dot)
    M = -8.81 * np.asarray(out.eR) + J @ (Rc @ Ocd)
    np.testing.assert_allclose(out.M, M, atol=1e-10)


def test_attitude_control_hand_derivation():
    th = 0.7
    R = so3.exp(jnp.asarray([0.0, 0.0, th]))
    Om = jnp.asarray([0.1, -0.2, 0.3])
    s = gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=R, omega=Om)
    ref = gq.AttitudeRef(Rd=jnp.eye(3), Omegad=jnp.zeros(3), Omegad_dot=jnp.zeros(3), x3d=0.0)
    out = gq.attitude_control(s, ref, P, K, thrust="eq15")
    np.testing.assert_allclose(out.eR, [0, 0, np.sin(th)], atol=1e-12)  # eq. (8)
    np.testing.assert_allclose(out.eOmega, Om, atol=1e-12)  # eq. (9)
    M = -8.81 * np.array([0, 0, np.sin(th)]) - 2.54 * np.asarray(Om) + np.cross(Om, J @ np.asarray(Om))
    np.testing.assert_allclose(out.M, M, atol=1e-12)  # eq. (11)
    np.testing.assert_allclose(out.f, m * g, rtol=1e-12)  # eq. (15) with e3.Re3 = 1, no altitude error
    np.testing.assert_allclose(out.Psi, 1 - np.cos(th), atol=1e-12)


def test_attitude_thrust_laws():
    R = so3.exp(jnp.asarray([0.0, 1.2, 0.0]))  # e3.Re3 = cos(1.2)
    c = np.cos(1.2)
    s = gq.State(x=jnp.asarray([0.0, 0.0, 0.5]), v=jnp.asarray([0.0, 0.0, -0.2]), R=R, omega=jnp.zeros(3))
    ref = gq.AttitudeRef(Rd=jnp.eye(3), Omegad=jnp.zeros(3), Omegad_dot=jnp.zeros(3), x3d=0.1, x3d_dot=0.0, x3d_ddot=0.3)
    num = 16 * m * 0.4 + 5.6 * m * (-0.2) + m * g - m * 0.3
    np.testing.assert_allclose(gq.attitude_control(s, ref, P, K, "eq15").f, num / c, rtol=1e-12)  # (15)
    np.testing.assert_allclose(gq.attitude_control(s, ref, P, K, "projected").f, num * c, rtol=1e-12)
    np.testing.assert_allclose(gq.attitude_control(s, ref, P, K, "hover").f, m * g, rtol=1e-12)
    np.testing.assert_allclose(gq.attitude_control(s, ref, P, K, 12.5).f, 12.5, rtol=1e-12)
    # guard of (16): at e3.Re3 = 0 the thrust is finite and flagged
    s90 = s.replace(R=so3.exp(jnp.asarray([0.0, np.pi / 2, 0.0])))
    out = gq.attitude_control(s90, ref, P, K, gq.AttitudeThrust("eq15", c_min=0.2))
    np.testing.assert_allclose(out.f, num / 0.2, rtol=1e-9)
    assert int(out.flags) & gq.FLAG_ATTITUDE_THRUST_GUARD


def test_velocity_control_hand_derivation():
    s = gq.State.hover()
    z = jnp.zeros(3)
    vd = jnp.asarray([0.5, 0.0, 0.0])
    ref = gq.VelocityRef(vd=vd, vd_dot=z, vd_ddot=z, vd_dddot=z, b1d=jnp.asarray([1.0, 0, 0]), b1d_dot=z, b1d_ddot=z)
    out = gq.velocity_control(s, ref, P, K)
    A = -5.6 * m * (-np.asarray(vd)) - m * g * E3  # eq. (42)
    np.testing.assert_allclose(out.f, -A @ E3, rtol=1e-12)  # eq. (38)
    np.testing.assert_allclose(out.Rc[:, 2], -A / np.linalg.norm(A), atol=1e-12)
    np.testing.assert_allclose(out.ev, -np.asarray(vd), atol=1e-12)


def test_heading_degenerate_is_flagged_not_nan():
    # b1d = e3 is parallel to b3c = e3 at hover: eq. (36) undefined
    out = gq.position_control(gq.State.hover(), pref(b1d=(0, 0, 1)), P, K)
    assert int(out.flags) & gq.FLAG_HEADING_DEGENERATE
    assert np.all(np.isfinite(np.asarray(out.M))) and np.all(np.isfinite(np.asarray(out.Rc)))
    np.testing.assert_allclose(np.asarray(out.Rc).T @ np.asarray(out.Rc), np.eye(3), atol=1e-12)
    # and its gradient with respect to the state is finite
    gr = jax.grad(lambda x: gq.position_control(gq.State.hover().replace(x=x), pref(b1d=(0, 0, 1)), P, K).M.sum())(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(gr)))


def test_thrust_degenerate_is_flagged_not_nan():
    # commanded acceleration xd'' = g e3 (free fall) at zero error: A = 0, eq. (24) violated
    out = gq.position_control(gq.State.hover(), pref(xd_ddot=(0, 0, g)), P, K)
    assert int(out.flags) & gq.FLAG_THRUST_DEGENERATE
    assert np.all(np.isfinite(np.asarray(out.M)))


# ---- exact feed-forward against finite differences along closed-loop trajectories ----

def _circle(t):
    return jnp.stack([jnp.cos(1.5 * t), jnp.sin(1.5 * t), -0.3 * t])


def _b1d(t):
    return jnp.stack([jnp.cos(0.4 * t), jnp.sin(0.4 * t), 0.0 * t])


def _vd(t):
    return jnp.stack([1 + 0.5 * t, 0.2 * jnp.sin(2 * jnp.pi * t), -0.1 + 0.0 * t])


def _Rd(t):
    return so3.exp(jnp.stack([0.3 * jnp.sin(t), 2.0 * t, 0.1 * t * t]))


def _rich_fd(Y, h, i):
    """Central difference with one Richardson step (error O(h^4))."""
    d1 = (Y[i + 1] - Y[i - 1]) / (2 * h)
    d2 = (Y[i + 2] - Y[i - 2]) / (4 * h)
    return (4 * d1 - d2) / 3


@pytest.mark.parametrize(
    "cmd",
    [
        gq.PositionCommand(xd=_circle, b1d=_b1d),
        gq.VelocityCommand(vd=_vd, b1d=_b1d),
        gq.AttitudeCommand(Rd=_Rd, thrust="hover"),
    ],
    ids=["position", "velocity", "attitude"],
)
def test_feedforward_matches_finite_differences(cmd):
    h = 1e-4
    s0 = gq.State(x=jnp.asarray([0.3, -0.2, 0.1]), v=jnp.asarray([0.5, 0.0, -0.3]),
                  R=so3.exp(jnp.asarray([0.6, -0.4, 0.9])), omega=jnp.asarray([0.5, -1.0, 0.3]))
    tr = gq.simulate(s0, cmd, P, K, dt=h, t_final=0.2)
    Rc, Oc, Ocd = np.asarray(tr.Rc), np.asarray(tr.Omegac), np.asarray(tr.Omegac_dot)
    assert np.linalg.norm(Oc, axis=1).max() > 0.5  # a non-trivial feed-forward
    for i in (100, 500, 1500):
        Rc_dot = _rich_fd(Rc, h, i)
        Oc_fd = np.asarray(so3.vee(jnp.asarray(Rc[i].T @ Rc_dot)))
        rel = np.linalg.norm(Oc_fd - Oc[i]) / np.linalg.norm(Oc[i])
        assert rel < 1e-6, (i, rel, Oc_fd, Oc[i])
        Ocd_fd = _rich_fd(Oc, h, i)
        rel2 = np.linalg.norm(Ocd_fd - Ocd[i]) / np.linalg.norm(Ocd[i])
        assert rel2 < 1e-6, (i, rel2, Ocd_fd, Ocd[i])


def test_rc_chain_rule_equals_taylor_mode_ad():
    from jax.experimental.jet import jet

    from geoquad_jax.controllers import rc_from_force
    from geoquad_jax.controllers._computed_attitude import rc_jet

    r = np.random.default_rng(3)
    for _ in range(5):
        A, A1, A2, b, b1, b2 = (jnp.asarray(r.normal(size=3)) for _ in range(6))
        R0, (R1, R2) = jet(rc_from_force, (A, b), ((A1, A2), (b1, b2)))
        Q0, Q1, Q2 = rc_jet(A, A1, A2, b, b1, b2)
        np.testing.assert_allclose(Q0, R0, atol=1e-12)
        np.testing.assert_allclose(Q1, R1, atol=1e-11)
        np.testing.assert_allclose(Q2, R2, atol=1e-10)
