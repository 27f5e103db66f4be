"""Hat/vee, Appendix A identities (A.1)-(A.5), exp/log, Psi (eq. 6), eq. (10)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import so3
from geoquad_jax.controllers import attitude_errors

rng = np.random.default_rng(0)

# jitted batched maps: one compilation each instead of one per primitive of an eager vmap
VEXP = jax.jit(jax.vmap(so3.exp))
VLOG = jax.jit(jax.vmap(so3.log))
VANGLE = jax.jit(jax.vmap(so3.rotation_angle))
VPSI = jax.jit(jax.vmap(so3.psi))


def rand_rot(n):
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    return jax.jit(jax.vmap(so3.random_rotation))(keys)


def near_pi_rots(n):
    """Rotations within 1e-7..1e-3 rad of pi about random axes."""
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ang = np.pi - 10.0 ** rng.uniform(-7, -3, size=n)
    return VEXP(jnp.asarray(ax * ang[:, None])), ax, ang


def test_hat_vee_and_A1_A2():
    for _ in range(20):
        x, y = rng.normal(size=3), rng.normal(size=3)
        X = np.asarray(so3.hat(x))
        np.testing.assert_allclose(X, -X.T)
        np.testing.assert_allclose(so3.vee(X), x)
        np.testing.assert_allclose(X @ y, np.cross(x, y), atol=1e-14)  # (A.1)
        np.testing.assert_allclose(X @ y, -np.asarray(so3.hat(y)) @ x, atol=1e-14)  # (A.1)
        np.testing.assert_allclose(-0.5 * np.trace(X @ np.asarray(so3.hat(y))), x @ y, atol=1e-13)  # (A.2)


def test_A3_A4_A5():
    Rs = rand_rot(10)
    for i in range(10):
        x = rng.normal(size=3)
        A = rng.normal(size=(3, 3))
        X = np.asarray(so3.hat(x))
        lhs = np.trace(A @ X)
        np.testing.assert_allclose(lhs, 0.5 * np.trace(X @ (A - A.T)), atol=1e-12)  # (A.3)
        va = np.array([(A - A.T)[2, 1], (A - A.T)[0, 2], (A - A.T)[1, 0]])
        np.testing.assert_allclose(lhs, -x @ va, atol=1e-12)  # (A.3)
        lhs4 = X @ A + A.T @ X
        u = (np.trace(A) * np.eye(3) - A) @ x
        np.testing.assert_allclose(lhs4, np.asarray(so3.hat(u)), atol=1e-12)  # (A.4)
        R = np.asarray(Rs[i])
        np.testing.assert_allclose(R @ X @ R.T, np.asarray(so3.hat(R @ x)), atol=1e-12)  # (A.5)


def test_matrix_helpers():
    A, B, x = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=3)
    np.testing.assert_allclose(so3.mm(A, B), A @ B, atol=1e-14)
    np.testing.assert_allclose(so3.mv(A, x), A @ x, atol=1e-14)
    np.testing.assert_allclose(so3.mtv(A, x), A.T @ x, atol=1e-14)


def test_random_rotation_is_rotation():
    Rs = np.asarray(rand_rot(100))
    err = np.linalg.norm(np.einsum("nji,njk->nik", Rs, Rs) - np.eye(3), axis=(1, 2))
    assert err.max() < 1e-13
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-13)


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-2, 1.0, 2.5])
def test_exp_log_roundtrip(scale):
    w = rng.normal(size=(50, 3))
    w = w / np.linalg.norm(w, axis=1, keepdims=True) * scale
    R = VEXP(jnp.asarray(w))
    np.testing.assert_allclose(VLOG(R), w, atol=1e-12, rtol=1e-9)
    # exp is orthogonal and matches the angle
    np.testing.assert_allclose(VANGLE(R), scale, rtol=1e-9, atol=1e-12)


def test_log_near_pi_and_uniform():
    R, ax, ang = near_pi_rots(50)
    w = np.asarray(VLOG(R))
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), ang, atol=1e-9)
    np.testing.assert_allclose(np.asarray(VEXP(jnp.asarray(w))), np.asarray(R), atol=1e-9)
    Ru = rand_rot(200)
    wu = VLOG(Ru)
    np.testing.assert_allclose(np.asarray(VEXP(wu)), np.asarray(Ru), atol=1e-10)


def test_exp_derivatives_finite_at_zero():
    # Taylor-mode derivatives of exp(t w) at t = 0: hat(w), hat(w)^2 (exact)
    w = jnp.asarray([0.3, -0.2, 0.5])
    d = jax.jit(lambda t0: gq.taylor(lambda t: so3.exp(t * w), t0, 3))(0.0)
    W = np.asarray(so3.hat(w))
    np.testing.assert_allclose(d[1], W, atol=1e-12)
    np.testing.assert_allclose(d[2], W @ W, atol=1e-12)
    np.testing.assert_allclose(d[3], W @ W @ W, atol=1e-12)
    g = jax.jit(jax.grad(lambda a: jnp.sum(so3.exp(a * w))))(0.0)
    assert np.isfinite(g)
    gl = jax.jit(jax.grad(lambda a: jnp.sum(so3.log(so3.exp(a * w)))))(1e-12)
    assert np.isfinite(gl)


def test_psi_properties():
    Rs = rand_rot(100)
    Rd = rand_rot(101)[1:]
    P = np.asarray(VPSI(Rs, Rd))
    assert P.min() >= 0 and P.max() <= 2
    # Psi = 1 - cos(angle of Rd^T R)
    rel = jnp.einsum("nji,njk->nik", Rd, Rs)
    ang = np.asarray(VANGLE(rel))
    np.testing.assert_allclose(P, 1 - np.cos(ang), atol=1e-12)
    # left invariance Psi(Q R, Q Rd) = Psi(R, Rd), zero at R = Rd, 2 at rotations by pi
    Q = Rs[0]
    np.testing.assert_allclose(so3.psi(Q @ Rs[1], Q @ Rd[1]), so3.psi(Rs[1], Rd[1]), atol=1e-12)
    assert abs(float(so3.psi(Rs[3], Rs[3]))) < 1e-12
    Rpi, _, _ = near_pi_rots(5)
    np.testing.assert_allclose(VPSI(Rpi, jnp.broadcast_to(jnp.eye(3), Rpi.shape)), 2.0, atol=1e-6)


def test_eR_is_gradient_of_psi_eq7():
    # D_R Psi . R hat(eta) = eR . eta  (eq. 7) via a directional derivative
    R, Rd = rand_rot(2)
    eta = jnp.asarray(rng.normal(size=3))
    dpsi = jax.jvp(lambda s: so3.psi(R @ so3.exp(s * eta), Rd), (0.0,), (1.0,))[1]
    eR, _, _ = attitude_errors(R, jnp.zeros(3), Rd, jnp.zeros(3))
    np.testing.assert_allclose(dpsi, eR @ eta, atol=1e-12)


def test_eq10_relative_kinematics():
    R, Rd = rand_rot(2)
    Om, Omd = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
    # d/dt (Rd^T R) along R' = R hat(Om), Rd' = Rd hat(Omd)
    lhs = jax.jvp(lambda s: (Rd @ so3.exp(s * Omd)).T @ (R @ so3.exp(s * Om)), (0.0,), (1.0,))[1]
    eOm = Om - R.T @ Rd @ Omd  # eq. (9)
    np.testing.assert_allclose(lhs, Rd.T @ R @ so3.hat(eOm), atol=1e-12)  # eq. (10)


def test_project_to_so3():
    R = rand_rot(1)[0]
    P = R + 1e-4 * jnp.asarray(rng.normal(size=(3, 3)))
    Q = so3.project_to_so3(P)
    assert float(so3.orthogonality_error(Q)) < 1e-7
    Q2 = so3.project_to_so3(P, iterations=3)
    assert float(so3.orthogonality_error(Q2)) < 1e-14
