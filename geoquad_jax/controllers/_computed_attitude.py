"""The computed attitude R_c and its exact derivatives Omega_c, dOmega_c/dt.

Position mode (eqs. 22-23, 36) and velocity mode (eqs. 41-42, 52) both build
``R_c = [b1c, b3c x b1c, b3c]`` from a force vector

    A = -kx ex - kv ev - m g e3 + m xdd            (position, eq. 23)
    A = -kv ev - m g e3 + m vd_dot                  (velocity, eq. 42)

with ``b3c = -A / ||A||`` and ``b1c = Proj[b1d] = -(b3c x (b3c x b1d)) / ||b3c x b1d||``.
Given A, b1d and their first two time derivatives **along the closed-loop model flow**
(the callers compute dA/dt and d2A/dt2 from eq. (3) with the computed thrust and its own
derivative), the chain rule through the two normalizations and the cross products gives
dR_c/dt and d2R_c/dt2 exactly (:func:`unit_jet`; a test holds it equal to Taylor-mode AD,
``jax.experimental.jet``, of :func:`rc_from_force`), and

    Omega_c = (R_c^T dR_c/dt)^vee,     dOmega_c/dt = (R_c^T d2R_c/dt2)^vee          (eq. 22)

(the second identity holds because dR_c^T/dt dR_c/dt is symmetric).  No finite
differences, nothing dropped.
"""

from __future__ import annotations

import jax.numpy as jnp

from .. import _so3
from .._types import FLAG_HEADING_DEGENERATE, FLAG_HEADING_NEAR_DEGENERATE, FLAG_THRUST_DEGENERATE, HEADING_WARN_SIN

__all__ = ["computed_attitude", "rc_from_force", "rc_jet", "unit_jet"]


def _tol(dtype):
    return jnp.sqrt(jnp.finfo(dtype).eps)


def rc_from_force(A, b1d):
    """``R_c`` of eqs. (22)-(23), (36) (or (41)-(42), (52)) from the force vector ``A``
    and the desired heading ``b1d``.  ``(3,), (3,) -> (3, 3)``.

    Norms use the double-``where`` form; callers replace degenerate inputs first.
    """
    b3c = -A / _so3.safe_divisor_norm(A)
    C = _so3.cross(b3c, b1d)  # b3c x b1d; b2c = C / ||C||
    b2c = C / _so3.safe_divisor_norm(C)
    b1c = _so3.cross(b2c, b3c)  # = -(b3c x (b3c x b1d)) / ||b3c x b1d||, eq. (36)
    return jnp.stack([b1c, b2c, b3c], axis=1)


def unit_jet(a, a1, a2):
    """u = a/||a|| and its first two time derivatives, given a, a', a''.

    n = ||a||, n' = u.a', u' = (a' - u n')/n, n'' = u'.a' + u.a'', u'' = (a'' - 2 u' n' - u n'')/n.
    """
    n = _so3.safe_divisor_norm(a)
    u = a / n
    n1 = _so3.dot(u, a1)
    u1 = (a1 - u * n1) / n
    n2 = _so3.dot(u1, a1) + _so3.dot(u, a2)
    u2 = (a2 - 2.0 * u1 * n1 - u * n2) / n
    return u, u1, u2


def _cross_jet(a, a1, a2, b, b1, b2):
    """a x b and its first two derivatives (Leibniz rule)."""
    c = _so3.cross
    return c(a, b), c(a1, b) + c(a, b1), c(a2, b) + 2.0 * c(a1, b1) + c(a, b2)


def rc_jet(A, A_dot, A_ddot, b1d, b1d_dot, b1d_ddot):
    """``R_c`` of :func:`rc_from_force` with its first two time derivatives (chain rule)."""
    b3, b3_1, b3_2 = unit_jet(-A, -A_dot, -A_ddot)  # eq. (23)
    C, C1, C2 = _cross_jet(b3, b3_1, b3_2, b1d, b1d_dot, b1d_ddot)
    b2, b2_1, b2_2 = unit_jet(C, C1, C2)  # b2c = b3c x b1c = (b3c x b1d)/||b3c x b1d||
    b1, b1_1, b1_2 = _cross_jet(b2, b2_1, b2_2, b3, b3_1, b3_2)  # b1c = b2c x b3c, eq. (36)
    stack = lambda u, v, w: jnp.stack([u, v, w], axis=1)  # noqa: E731
    return stack(b1, b2, b3), stack(b1_1, b2_1, b3_1), stack(b1_2, b2_2, b3_2)


def computed_attitude(A, b1d, R, scale, heading_tol=None, jets=None):
    """``(R_c, Omega_c, dOmega_c/dt, flags)`` of eqs. (22)-(23), (36) (or (41)-(42), (52)).

    ``A``: the force vector (b3c = -A/||A||); ``b1d``: the desired heading; ``jets``:
    ``(A', A'', b1d', b1d'')``, the first two time derivatives of each, for the exact
    Omega_c and its derivative (:func:`rc_jet`); ``None`` gives Omega_c = dOmega_c/dt = 0
    (the feed-forward dropped).

    ``R`` (the current attitude) and ``scale`` (a force scale, m g) define the defined
    fallback used when the construction is degenerate:

    * ``||A|| <= sqrt(eps) * scale`` (eq. 24 / 43 violated): ``b3c`` is taken as the current
      ``R e3``, with zero derivatives, and ``FLAG_THRUST_DEGENERATE`` is set;
    * ``b1d`` within ``heading_tol`` (the sine of the angle; default ``sqrt(eps)``) of
      parallel to ``b3c``: the current body axis ``R e1``
      (or ``R e2`` if that too is parallel) is projected instead, with zero derivatives,
      and ``FLAG_HEADING_DEGENERATE`` is set.

    The values then stay finite and the sample is flagged, never a silent NaN.  Short of
    that, ``FLAG_HEADING_NEAR_DEGENERATE`` marks samples with sin(b3c, b1d) below
    ``HEADING_WARN_SIN`` (0.05), where eq. (36) is still applied exactly but Omega_c, which
    grows like 1/sin, is large: a run that diverges there says why.
    """
    dtype = A.dtype
    tol = _tol(dtype)
    zero = jnp.zeros(3, dtype)

    nA = _so3.safe_norm(A)
    degA = nA <= tol * scale
    A = jnp.where(degA, -scale * R[:, 2], A)
    b3c = -A / _so3.safe_divisor_norm(A)

    htol = tol if heading_tol is None else heading_tol

    def parallel(b):
        c = _so3.cross(b3c, b)
        return _so3.safe_norm(c) <= htol * _so3.safe_norm(b)

    degH = parallel(b1d)
    warnH = _so3.safe_norm(_so3.cross(b3c, b1d)) < HEADING_WARN_SIN * _so3.safe_norm(b1d)
    alt = jnp.where(parallel(R[:, 0]), R[:, 1], R[:, 0])  # R e1, or R e2
    b1d = jnp.where(degH, alt, b1d)

    if jets is None:
        Rc = rc_from_force(A, b1d)
        Omegac = Omegac_dot = zero
    else:
        A_dot, A_ddot, b1d_dot, b1d_ddot = jets
        A_dot = jnp.where(degA, zero, A_dot)
        A_ddot = jnp.where(degA, zero, A_ddot)
        b1d_dot = jnp.where(degH, zero, b1d_dot)
        b1d_ddot = jnp.where(degH, zero, b1d_ddot)
        Rc, Rc_dot, Rc_ddot = rc_jet(A, A_dot, A_ddot, b1d, b1d_dot, b1d_ddot)
        Omegac = _so3.vee(_so3.mm(Rc.T, Rc_dot))
        Omegac_dot = _so3.vee(_so3.mm(Rc.T, Rc_ddot))
    flags = (
        jnp.where(degA, FLAG_THRUST_DEGENERATE, 0)
        | jnp.where(degH, FLAG_HEADING_DEGENERATE, 0)
        | jnp.where(warnH, FLAG_HEADING_NEAR_DEGENERATE, 0)
    )
    return Rc, Omegac, Omegac_dot, flags.astype(jnp.int32)
