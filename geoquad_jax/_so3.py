"""SO(3) utilities: hat/vee (Appendix A), exp/log, the attitude error function Psi (eq. 6).

All functions act on one vehicle: vectors have shape ``(3,)`` and matrices ``(3, 3)``.
Batching is by ``jax.vmap``.  The small products are written as broadcast-multiply-sum
(not ``dot_general``) so that, once vmapped with the batch as the last axis, XLA sees
flat element-wise arrays over the batch (the struct-of-arrays layout; docs/equations.md).

Every division by a norm that can vanish uses the double-``where`` form, so ``jax.grad``
and ``jax.jvp`` (to any order used here) are finite where the value is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "hat",
    "vee",
    "mm",
    "mv",
    "mtv",
    "cross",
    "dot",
    "exp",
    "log",
    "psi",
    "rotation_angle",
    "project_to_so3",
    "orthogonality_error",
    "quat_to_rotation",
    "random_rotation",
    "skew_part",
    "safe_norm",
]


def hat(x):
    """Hat map R^3 -> so(3) (Appendix A): ``hat(x) @ y == cross(x, y)``. ``(3,) -> (3, 3)``."""
    x1, x2, x3 = x[0], x[1], x[2]
    z = jnp.zeros_like(x1)
    return jnp.stack(
        [
            jnp.stack([z, -x3, x2]),
            jnp.stack([x3, z, -x1]),
            jnp.stack([-x2, x1, z]),
        ]
    )


def vee(S):
    """Vee map so(3) -> R^3, the inverse of :func:`hat`. ``(3, 3) -> (3,)``.

    For a matrix that is not exactly skew this returns the vee of its skew part.
    """
    return 0.5 * jnp.stack([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def skew_part(A):
    """``(A - A^T) / 2``."""
    return 0.5 * (A - A.T)


def mhat(R, w):
    """``R @ hat(w)`` (eq. 4: dR/dt = R hat(Omega)): row i is ``R_i x w``.  ``(3, 3), (3,) -> (3, 3)``."""
    return jnp.stack([cross(R[0], w), cross(R[1], w), cross(R[2], w)])


def mm(A, B):
    """Matrix product of two ``(3, 3)`` matrices, element-wise form."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def mv(A, x):
    """``A @ x`` for ``A (3, 3)``, ``x (3,)``."""
    return jnp.sum(A * x[None, :], axis=1)


def mtv(A, x):
    """``A.T @ x`` for ``A (3, 3)``, ``x (3,)``."""
    return jnp.sum(A * x[:, None], axis=0)


def dot(a, b):
    """Inner product of two ``(3,)`` vectors."""
    return jnp.sum(a * b)


def cross(a, b):
    """Cross product of two ``(3,)`` vectors (eq. A.1: ``hat(a) b``)."""
    return jnp.stack(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def safe_norm(x, eps=None):
    """Euclidean norm whose gradient is finite (zero) at ``x = 0`` (double-``where``)."""
    sq = jnp.sum(x * x)
    tiny = jnp.finfo(sq.dtype).tiny if eps is None else eps
    ok = sq > tiny
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_divisor_norm(x):
    """``||x||``, or 1 where ``||x||^2`` is below the smallest normal number: a divisor for
    ``x / ||x||`` that is never 0, with one select.  Equal, in value and gradient, to
    ``where(safe_norm(x) > 0, safe_norm(x), 1)`` (zero gradient where the 1 is taken)."""
    sq = jnp.sum(x * x)
    return jnp.sqrt(jnp.where(sq > jnp.finfo(sq.dtype).tiny, sq, 1.0))


def _sinc_terms(th2):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3 as functions of t^2, safe at 0.

    Below ``t^2 < 1e-4`` a Taylor series through t^6 is used; its derivatives of all
    orders used here (Taylor-mode commands) are exact at t = 0.
    """
    small = th2 < 1e-4
    t2 = jnp.where(small, 1.0, th2)
    t = jnp.sqrt(t2)
    a_big = jnp.sin(t) / t
    b_big = (1.0 - jnp.cos(t)) / t2
    c_big = (t - jnp.sin(t)) / (t2 * t)
    s = th2
    a_small = 1.0 - s / 6.0 + s * s / 120.0 - s * s * s / 5040.0
    b_small = 0.5 - s / 24.0 + s * s / 720.0 - s * s * s / 40320.0
    c_small = 1.0 / 6.0 - s / 120.0 + s * s / 5040.0 - s * s * s / 362880.0
    return (
        jnp.where(small, a_small, a_big),
        jnp.where(small, b_small, b_big),
        jnp.where(small, c_small, c_big),
    )


def exp(w):
    """Exponential map so(3) -> SO(3) by Rodrigues' formula: ``exp(hat(w))``. ``(3,) -> (3, 3)``."""
    th2 = jnp.sum(w * w)
    a, b, _ = _sinc_terms(th2)
    W = hat(w)
    return jnp.eye(3, dtype=W.dtype) + a * W + b * mm(W, W)


def rotation_angle(R):
    """Rotation angle in [0, pi] of ``R`` (robust near 0 and pi via atan2)."""
    c = 0.5 * (jnp.trace(R) - 1.0)
    # vee(R) = vee of the skew part = sin(theta) n
    s = safe_norm(vee(R))
    return jnp.arctan2(s, c)


def log(R):
    """Logarithm SO(3) -> R^3 with ``exp(log(R)) == R``; angle in [0, pi]. ``(3, 3) -> (3,)``.

    Uses the skew part away from pi and the symmetric part near pi (where the skew part
    vanishes), so the round trip holds near 0 and near pi.
    """
    theta = rotation_angle(R)
    w_skew = 2.0 * vee(R)  # = 2 sin(theta) n
    th2 = theta * theta
    a, _, _ = _sinc_terms(th2)  # sin(theta)/theta
    near_pi = theta > 3.0
    a_safe = jnp.where(near_pi, 1.0, a)
    w_generic = 0.5 * w_skew / a_safe
    # near pi: (R + R^T)/2 - cos(theta) I = (1 - cos theta) n n^T
    c = jnp.cos(theta)
    B = 0.5 * (R + R.T) - c * jnp.eye(3, dtype=R.dtype)
    diag = jnp.diagonal(B)
    i = jnp.argmax(diag)
    col = B[:, i]
    arg = jnp.where(near_pi, jnp.maximum(diag[i], jnp.finfo(R.dtype).tiny) * (1.0 - c), 1.0)
    denom = jnp.sqrt(arg)  # double-where: finite gradients away from pi
    n = col / denom
    # fix the sign of n from the skew part (sin(theta) n)
    sgn = jnp.where(jnp.dot(n, w_skew) < 0.0, -1.0, 1.0)
    w_pi = theta * sgn * n
    return jnp.where(near_pi, w_pi, w_generic)


def psi(R, Rd):
    """Attitude error function, eq. (6): ``Psi = tr(I - Rd^T R) / 2`` in [0, 2].

    Evaluated as ``||R - Rd||_F^2 / 4``, which equals eq. (6) for rotations and has no
    cancellation near ``R = Rd`` (non-negative and accurate in float32 too).
    """
    D = R - Rd
    return 0.25 * jnp.sum(D * D)


def orthogonality_error(R):
    """Frobenius norm of ``R^T R - I``."""
    E = mm(R.T, R) - jnp.eye(3, dtype=R.dtype)
    return jnp.sqrt(jnp.sum(E * E))


def project_to_so3(R, iterations: int = 1):
    """Pull a near-rotation back to SO(3) by Newton-Schulz polar iterations.

    ``R <- R (3 I - R^T R) / 2`` converges quadratically to the orthogonal polar factor
    when ``||R^T R - I|| < 1``; one iteration turns an error ``e`` into ``O(e^2)``.
    """
    eye = jnp.eye(3, dtype=R.dtype)
    for _ in range(iterations):
        R = 0.5 * mm(R, 3.0 * eye - mm(R.T, R))
    return R


def quat_to_rotation(q):
    """Unit quaternion ``(w, x, y, z)`` to a rotation matrix. ``(4,) -> (3, 3)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def random_rotation(key, dtype=None):
    """One rotation uniform under the Haar measure (Shoemake's method). ``-> (3, 3)``."""
    dtype = dtype or jnp.result_type(float)
    u1, u2, u3 = jax.random.uniform(key, (3,), dtype=dtype)
    a = jnp.sqrt(1.0 - u1)
    b = jnp.sqrt(u1)
    q = jnp.stack(
        [
            a * jnp.sin(2 * jnp.pi * u2),
            a * jnp.cos(2 * jnp.pi * u2),
            b * jnp.sin(2 * jnp.pi * u3),
            b * jnp.cos(2 * jnp.pi * u3),
        ]
    )
    return quat_to_rotation(q)
