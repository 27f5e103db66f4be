"""Sound early "converged" decisions for basin studies (docs/basins.md, "Early decisions").

A sample may be decided converged before t_final only when the state lies in a set that
provably keeps every tracked error under the study's tolerances for all later time, raises
no new flag, and cannot push any running maximum of the summary higher: its class, its
convergence time, its flags and its max_* fields are then those of the full-horizon run.

The argument (equations numbered as the paper's; docs/basins.md has it in full):

* Attitude errors.  With the exact feed-forward (Omega_c, dOmega_c/dt the true derivatives
  of R_c along the closed-loop flow), eqs. (10) and (11)/(20)/(39) give, in every mode,
  ``dQ/dt = Q hat(e_Omega)`` (Q = R_c^T R) and ``J de_Omega/dt = -kR e_R - K_Omega e_Omega``.
  Two Lyapunov functions of this subsystem bound the future errors; the set where both are
  below their present values is invariant:
  ``V1 = e_Omega . J e_Omega / 2 + kR Psi`` (scalar kR) has ``dV1/dt = -e_Omega . K_Omega e_Omega``
  (eq. 7: dPsi/dt = e_R . e_Omega), so Psi <= V1/kR, ||e_Omega||^2 <= 2 V1/lmin(J); and a modal
  quadratic form V_m of (e_R, e_Omega) in the principal axes of J, which decays up to the
  O(theta) term of de_R/dt = E e_Omega, ||E - I|| = sqrt(Psi/2) (:func:`_modal2`).
* Translational errors (constant command, position or velocity mode): with
  ``X = A - (A . b3) b3`` (b3 = R e3), eq. (3) and f of eq. (19)/(38) give
  ``m de_v/dt = -kx e_x - kv e_v - X`` and ``||X|| <= ||A|| ||e_R||`` (Psi <= 1).  Per axis
  i, xi_i = (e_x,i, e_v,i) obeys a stable 2x2 linear system driven by -X_i/m; with its modal
  form P_i and ``w^2 = sum_i xi_i^T P_i xi_i``, ``dw/dt <= -(mu/2) w + beta (kappa w + B) s``
  (s = sup ||e_R||), hence ``w(t) <= max(w(t0), beta B s / gamma)``, gamma = mu/2 - beta kappa s.
  Velocity mode: the same with w = ||e_v||.  Attitude mode with the thrust of eq. (15): the
  altitude loop is exactly linear (no X term).
* The bounds are closed; the conditions that make R_c smooth (eq. 24/43, eq. 36/52, the
  eq. (16) guard) and the rotors unsaturated (eq. 1) hold on them with room to spare, so the
  exit time from the region where the equations above hold is infinite (continuity).

Every bound must use at most ``margin`` (MARGIN = 0.5) of the room its condition leaves
(tolerances, rotor headroom, the guards' angles, decay rates); the rest covers rounding and
the integrator, whose trajectory is not exactly the flow.

Usage (the lane engine calls it at block boundaries)::

    rule = decision_rule(config)              # host, float64 checks; rule.enabled, rule.reason
    consts = rule.constants(params, gains)    # jnp, once per lane (vmap over lanes)
    done = rule.converged(state, out, summ, params, gains, consts)   # jnp bool, one vehicle

``converged`` with ``consts`` given uses element-wise jnp only (struct-of-arrays batchable
even with per-lane params and gains); without ``consts`` it computes them, which needs the
eigen-decomposition of J (``jnp.linalg.eigh``: fine under ``jax.vmap``; under the
struct-of-arrays transformation only while the params are not batched).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _so3
from .._commands import AttitudeCommand, Constant, PositionCommand, VelocityCommand
from .._dynamics import thrusts_from_wrench
from .._types import HEADING_WARN_SIN, Gains, QuadParams, State, _pytree
from ..certificates import _J_eigs
from ._study import BasinConfig

__all__ = [
    "MARGIN",
    "MAX_SLACK",
    "STEP_ROTATION_MAX",
    "DecisionRule",
    "DecisionConstants",
    "DecisionBounds",
    "decision_rule",
]

#: fraction of the room of each condition (tolerance, rotor headroom, guard angle) that a bound may use
MARGIN = 0.5
#: a future-error bound must stay below (1 - MAX_SLACK) times the running maximum (max_* final)
MAX_SLACK = 1e-3
#: numerical guard (not part of the proof): dt * sup ||Omega|| on the set, so that one integrator
#: step turns the attitude by far less than the ROTATION_DRIFT_TOL check could notice
STEP_ROTATION_MAX = 0.1
#: modal Lyapunov functions (see _modal2): weight of the fast mode of an overdamped axis, attitude
#: (thin sets around the slow eigenvector, which the error approaches at the fast rate) and translational
ATTITUDE_RHO = 100.0
TRANSLATIONAL_RHO = 1.0
#: numerical guard: tolerances must exceed this many times a rough estimate of the rounding floor
RESOLUTION_FACTOR = 100.0
#: every bound is widened by this many times the estimated rounding floor of its error (and Psi by
#: the rounding of the angle at the bound), so that computed errors, not only the exact flow's, stay
#: under it; an error whose running maximum is at the rounding floor is then never final
FLOOR_FACTOR = 10.0
#: integrators whose error the margin is meant to absorb (4th order)
INTEGRATORS_OK = ("rk4", "rkmk4")
#: attitude-mode thrust laws the argument covers: f constant, or eq. (15) (exactly linear altitude loop)
THRUSTS_OK = ("hover", "constant", "eq15")

# BasinConfig fields that the rule has been checked against.  A field it does not know (a future
# plant option: model mismatch, disturbances, noise, rotor lag, ...) turns the rule off.
_KNOWN_FIELDS = frozenset(
    {
        "mode",
        "n_samples",
        "seed",
        "t_final",
        "dt",
        "integrator",
        "sampling",
        "n_strata",
        "omega_max",
        "omega_magnitudes",
        "x_center",
        "x_radius",
        "v_center",
        "v_radius",
        "psi_tol",
        "omega_tol",
        "x_tol",
        "v_tol",
        "omega_div",
        "x_div",
        "v_div",
        # the FELL workspace splits only samples that have NOT converged; a decided sample has
        # converged, so the rule does not depend on it
        "x_fall",
        "v_fall",
        "motor_limit",
        "psi1",
        "params",
        "gains",
        "command",
        "dtype",
        "early_decisions",
    }
)


@_pytree
class DecisionConstants:
    """What the rule needs of one vehicle's (params, gains); every leaf a jnp array.

    kR: the scalar kR;  kR_equal: all entries of kR equal (else no decision);  kO_max: max entry
    of K_Omega;  lmin, lmax: eigenvalues of J;  lspread: (lmax - lmin)/2, so that
    ||Omega x J Omega|| <= lspread ||Omega||^2;  B: ||-m g e3 + m a_d|| = m g (constant command);  m.
    Attitude, modal certificate V_m = sum_i z_i^T P_i z_i, z_i = ((U^T e_R)_i, (U^T e_Omega)_i):
    U: (3, 3) principal axes of J (I when J is diagonal);  ap11, ap12, ap22: (3,) the P_i;
    a_mu: dV_m/dt <= -a_mu V_m (linear part);  a_hR, a_hO: ||e_R||^2 <= a_hR V_m,
    ||e_Omega||^2 <= a_hO V_m;  a_p11: max_i (P_i)_11;  a_ok: the certificate applies (J diagonal
    or K_Omega isotropic, and every axis away from critical damping).
    Translational: gamma0, beta, kappa: dw/dt <= -gamma0 w + beta (kappa w + B) s, kappa w also
    bounding ||kx e_x + kv e_v|| (resp. kv ||e_v||, or the eq. (15) numerator minus m g);
    hx, hv: ||e_x||^2 <= hx w^2, ||e_v||^2 <= hv w^2;  p11, p12, p22: (3,) the per-axis P_i;
    t_ok: well conditioned;  kx_max, kv_max.  rotor_row: the largest norm of the moment part of a
    row of eq. (1) inverted (|f_i - f/4| <= rotor_row ||M||).
    """

    kR: Any
    kR_equal: Any
    kO_max: Any
    lmin: Any
    lmax: Any
    lspread: Any
    B: Any
    m: Any
    U: Any
    ap11: Any
    ap12: Any
    ap22: Any
    a_mu: Any
    a_hR: Any
    a_hO: Any
    a_p11: Any
    a_ok: Any
    gamma0: Any
    beta: Any
    kappa: Any
    hx: Any
    hv: Any
    p11: Any
    p12: Any
    p22: Any
    t_ok: Any
    kx_max: Any
    kv_max: Any
    rotor_row: Any


@_pytree
class DecisionBounds:
    """Bounds that hold for all t >= t0 from the state at t0, and the checks (one vehicle).

    V1: V1(t0);  Vm: the modal attitude certificate V_m(t0) (inf where it does not apply);
    psi_sup, eomega_sup, eR_sup (= s): bounds on Psi, ||e_Omega||, ||e_R||;  w0, w_sup: the
    translational level now and its bound;  ex_sup, ev_sup: bounds on ||e_x||, ||e_v|| (0 where
    the mode has none);  omega_sup: bound on ||Omega||;  delta: bound on ||A + m g e3||
    (position/velocity) or on |eq. (15) numerator - m g|;  f_dev: bound on |f - f0|;  rotor_dev:
    bound on |f_i - f0/4|;  ok: every condition of the argument holds (tolerances, flags,
    divergence, the numerical step guard; not the maxima).
    """

    V1: Any
    Vm: Any
    psi_sup: Any
    eomega_sup: Any
    eR_sup: Any
    w0: Any
    w_sup: Any
    ex_sup: Any
    ev_sup: Any
    omega_sup: Any
    delta: Any
    f_dev: Any
    rotor_dev: Any
    ok: Any


def _vec3(a, dtype):
    return jnp.broadcast_to(jnp.asarray(a, dtype), (3,))


def _nzpos(x):
    return jnp.where(x > 0, x, 1.0)


def _sqrt0(x):
    """sqrt of max(x, 0) with a finite gradient at 0 (double where)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _finite(*xs):
    ok = jnp.asarray(True)
    for x in xs:
        ok = ok & jnp.all(jnp.isfinite(x))
    return ok


def _modal2(a, b, rho):
    """A quadratic Lyapunov function of ``z' = [[0, 1], [-a, -b]] z`` (a, b > 0) in modal
    coordinates, element-wise over arrays of (a, b).  Returns ``(p11, p12, p22, h11, h12, h22,
    mu, ok)``: V = z^T P z, P^-1 = [[h11, h12], [h12, h22]] (so z_1^2 <= h11 V, z_2^2 <= h22 V and
    (k . z)^2 <= (k^T P^-1 k) V) and dV/dt = -z^T Q0 z <= -mu V along the flow; ``ok`` where the
    construction is well conditioned.

    * b^2 > 4a (real eigenvalues l1 > l2, slow and fast): z = zeta_1 (1, l1) + zeta_2 (1, l2) and
      V = zeta_1^2 + rho zeta_2^2, so dV/dt = 2 l1 zeta_1^2 + 2 rho l2 zeta_2^2 <= 2 l1 V (mu = -2 l1).
      rho > 1 makes the sublevel sets thin ellipses around the slow eigenvector, which the
      trajectories approach at the fast rate.
    * b^2 < 4a (l = sigma +- i omega): with u = z_1, w = (z_2 - sigma z_1)/omega, (u, w) rotates and
      decays at the rate sigma: V = u^2 + w^2, mu = -2 sigma = b.
    """
    disc = b * b - 4.0 * a
    sq = _sqrt0(jnp.abs(disc))
    over = disc > 0
    ok = jnp.abs(disc) > 1e-6 * b * b
    # real eigenvalues: slow l1 = -2a / (b + sq) (no cancellation), fast l2 = -(b + sq) / 2
    l1 = -2.0 * a / (b + sq)
    l2 = -0.5 * (b + sq)
    D2 = _nzpos(sq * sq)  # (l2 - l1)^2 = disc
    o = ((l2 * l2 + rho * l1 * l1) / D2, -(l2 + rho * l1) / D2, (1.0 + rho) / D2)
    oh = (1.0 + 1.0 / rho, l1 + l2 / rho, l1 * l1 + l2 * l2 / rho)
    # complex eigenvalues sigma +- i omega
    sig = -0.5 * b
    om2 = _nzpos(0.25 * sq * sq)
    u = (1.0 + sig * sig / om2, -sig / om2, 1.0 / om2)
    uh = (jnp.ones_like(a), sig, a)  # sigma^2 + omega^2 = a
    pick = lambda x, y: jnp.where(over, x, y)  # noqa: E731
    p11, p12, p22 = (pick(x, y) for x, y in zip(o, u))
    h11, h12, h22 = (pick(x, y) for x, y in zip(oh, uh))
    mu = pick(-2.0 * l1, b)
    return p11, p12, p22, h11, h12, h22, mu, ok


@dataclass(frozen=True)
class DecisionRule:
    """The early-decision rule of one study (see the module docstring); build it with
    :func:`decision_rule`.  Frozen and hashable: static data only (the per-vehicle constants
    come from :meth:`constants`)."""

    enabled: bool
    reason: str
    mode: str = "attitude"
    margin: float = MARGIN
    tol: tuple = (1e-4, 1e-2, 1e-2, 1e-2)  # psi, omega, x, v
    div: tuple = (1e3, 1e4, 1e3)  # omega, x, v
    tracks: tuple = (False, False)  # (e_x, e_v)
    dt: float = 1e-3
    thrust: str | None = None  # attitude mode: "hover" | "constant" | "eq15"
    thrust_value: float | None = None
    min_thrust: float | None = None
    c_min: float = 0.1
    cd: float = 1.0  # e3 . R_d e3 (attitude mode)
    motor_limit: float | None = None
    heading_angle: float = math.pi / 2  # angle between b1d and the equilibrium b3c = e3
    heading_min_angle: float = 0.0  # asin of the fallback / near-degenerate sine threshold
    noise: tuple = (0.0, 0.0, 0.0, 0.0)  # FLOOR_FACTOR x the rounding floors (angle, e_Omega, e_x, e_v)
    host: tuple = ()  # (name, value) pairs: the float64 constants of the study's params and gains

    # ----------------------------------------------------------------------------- constants
    def constants(self, params: QuadParams, gains: Gains) -> DecisionConstants:
        """The constants of one vehicle's ``params`` and ``gains`` (jnp, traceable; vmap over lanes)."""
        p, k = params, gains
        dtype = jnp.result_type(p.m, k.kR, float)
        kR3 = _vec3(k.kR, dtype)
        kO3 = _vec3(k.kOmega, dtype)
        J = jnp.asarray(p.J, dtype)
        J = 0.5 * (J + J.T)
        lmin, lmax = _J_eigs(J)
        m = jnp.asarray(p.m, dtype)
        B = m * jnp.asarray(p.g, dtype)  # constant command: ||-m g e3 + m a_d|| = m g
        kR = kR3[0]
        # attitude, modal: per principal axis i, x' = y (+ the O(theta) term of e_R' = E e_Omega),
        # j_i y' = -kR x - ko_i y  (exact: J de_Omega/dt = -kR e_R - K_Omega e_Omega)
        diag = jnp.all(J == jnp.diag(jnp.diagonal(J)))
        iso = jnp.all(kO3 == kO3[0])
        evals, evecs = jnp.linalg.eigh(J)
        U = jnp.where(diag, jnp.eye(3, dtype=dtype), evecs)
        jp = jnp.where(diag, jnp.diagonal(J), evals)
        ko = jnp.where(diag, kO3, kO3[0])
        ap11, ap12, ap22, ah11, _, ah22, amu, aok = _modal2(kR / jp, ko / jp, ATTITUDE_RHO)
        # translational: per axis i, e_x' = e_v, e_v' = -(kx/m) e_x - (kv/m) e_v - X/m (eq. 3, 19)
        kx3, kv3 = _vec3(k.kx, dtype), _vec3(k.kv, dtype)
        if self.mode == "attitude":  # eq. (15): the altitude loop uses the third components
            kx3 = jnp.broadcast_to(kx3[2], (3,))
            kv3 = jnp.broadcast_to(kv3[2], (3,))
        p11, p12, p22, h11, h12, h22, mu, tok = _modal2(kx3 / m, kv3 / m, TRANSLATIONAL_RHO)
        kap2 = kx3 * kx3 * h11 + 2.0 * kx3 * kv3 * h12 + kv3 * kv3 * h22  # k^T P^-1 k
        if self.mode == "velocity":  # w = ||e_v||: d||e_v||/dt <= -(kv_min/m) ||e_v|| + (kv_max ||e_v|| + B) s / m
            gamma0, beta, kappa = jnp.min(kv3) / m, 1.0 / m, jnp.max(kv3)
            hx, hv, tok = jnp.zeros((), dtype), jnp.ones((), dtype), jnp.ones(3, bool)
        else:
            gamma0 = 0.5 * jnp.min(mu)
            beta = jnp.sqrt(jnp.max(p22)) / m if self.mode == "position" else jnp.zeros((), dtype)
            kappa = _sqrt0(jnp.max(kap2))
            hx, hv = jnp.max(h11), jnp.max(h22)
        # |f_i - f/4| = |row_i . M| (eq. 1 inverted): the rows from the mixer itself
        eye = jnp.eye(3, dtype=dtype)
        rows = jnp.stack([thrusts_from_wrench(jnp.zeros((), dtype), eye[j], p) for j in range(3)], axis=1)
        return DecisionConstants(
            kR=kR,
            kR_equal=jnp.all(kR3 == kR),
            kO_max=jnp.max(kO3),
            lmin=lmin,
            lmax=lmax,
            lspread=0.5 * (lmax - lmin),
            B=B,
            m=m,
            U=U,
            ap11=ap11,
            ap12=ap12,
            ap22=ap22,
            a_mu=jnp.min(amu),
            a_hR=jnp.max(ah11),
            a_hO=jnp.max(ah22),
            a_p11=jnp.max(ap11),
            a_ok=(diag | iso) & jnp.all(aok) & jnp.all(jp > 0),
            gamma0=gamma0,
            beta=beta,
            kappa=kappa,
            hx=hx,
            hv=hv,
            p11=p11,
            p12=p12,
            p22=p22,
            t_ok=jnp.all(tok),
            kx_max=jnp.max(kx3),
            kv_max=jnp.max(kv3),
            rotor_row=jnp.max(jnp.sqrt(jnp.sum(rows * rows, axis=1))),
        )

    # -------------------------------------------------------------------------------- bounds
    def _bounds(self, psi, eR, eOmega, ex, ev, J, c: DecisionConstants) -> DecisionBounds:
        """The bounds from the errors at t0 (see :class:`DecisionBounds`); element-wise jnp."""
        mg = self.margin
        dtype = jnp.result_type(psi, c.kR)
        psi_tol, omega_tol, x_tol, v_tol = self.tol
        omega_div, x_div, v_div = self.div
        tx, tv = self.tracks
        # Psi, robustly: eq. (6) as computed (||R - R_c||_F^2 / 4) and from ||e_R||^2 = Psi (2 - Psi), Psi < 1
        n2 = _so3.dot(eR, eR)
        below = n2 < 1.0
        psi_er = n2 / (1.0 + jnp.sqrt(jnp.where(below, 1.0 - n2, 1.0)))
        psi_b = jnp.maximum(psi, jnp.where(below, psi_er, psi))
        # certificate 1: V1 (Prop. 1's proof), dV1/dt = -e_Omega . K_Omega e_Omega <= 0
        V1 = 0.5 * _so3.dot(eOmega, _so3.mv(J, eOmega)) + c.kR * psi_b
        psi1 = V1 / _nzpos(c.kR)
        om1 = _sqrt0(2.0 * V1 / _nzpos(c.lmin))
        ps = jnp.minimum(psi1, 1.0)
        s1 = _sqrt0(ps * (2.0 - ps))  # ||e_R|| = sin(angle) = sqrt(Psi (2 - Psi)), increasing for Psi <= 1
        # certificate 2: the modal quadratic form of the linear part (principal axes of J)
        x, y = _so3.mtv(c.U, eR), _so3.mtv(c.U, eOmega)
        Vm = jnp.sum(c.ap11 * x * x + 2.0 * c.ap12 * x * y + c.ap22 * y * y)
        Vm = jnp.where(c.a_ok, Vm, jnp.inf)
        r2 = jnp.minimum(c.a_hR * Vm, 1.0)
        s2 = _sqrt0(r2)
        psi2 = r2 / (1.0 + _sqrt0(1.0 - r2))  # Psi = ||e_R||^2 / (1 + sqrt(1 - ||e_R||^2)) for Psi < 1
        om2 = _sqrt0(c.a_hO * Vm)
        # the intersection of the two invariant sets: the smaller bound of each
        psi_sup = jnp.minimum(psi1, psi2)
        eomega_sup = jnp.minimum(om1, om2)
        s = jnp.minimum(s1, s2)
        # V_m is invariant when the O(theta) term of e_R' = E e_Omega (||E - I|| = sin(theta/2) =
        # sqrt(Psi/2) for Psi <= 1/2) leaves a decay rate: dV_m/dt <= -(a_mu - g) V_m
        g_att = 2.0 * _sqrt0(c.a_p11 * c.a_hO * 0.5 * psi_sup)
        # and Psi stays on the small branch: now Psi <= 1/2, and ||e_R||^2 <= 1/2 < 3/4 = ||e_R||^2 at Psi = 1/2
        modal_valid = jnp.isfinite(Vm) & (g_att <= mg * c.a_mu) & (psi_b <= 0.5) & (r2 <= 0.5)
        psi_sup = jnp.where(modal_valid, psi_sup, psi1)
        eomega_sup = jnp.where(modal_valid, eomega_sup, om1)
        s = jnp.where(modal_valid, s, s1)
        # widened by the rounding floors: the computed errors, not only the flow's, stay under them
        n_ang, n_om, n_x, n_v = self.noise
        psi_sup = psi_sup + n_ang * _sqrt0(2.0 * psi_sup) + n_ang * n_ang
        eomega_sup = eomega_sup + n_om
        checks = [
            c.kR_equal,
            c.kR > 0,
            c.lmin > 0,
            psi_sup <= jnp.minimum(mg, 0.5),  # Psi <= 1/2 with room: sin(angle(b3, b3c)) <= ||e_R||, ||E - I||
            psi_sup <= mg * psi_tol,
            eomega_sup <= mg * omega_tol,
        ]
        # translational errors (position, velocity; attitude with eq. 15: the altitude loop)
        has_tr = self.mode != "attitude" or self.thrust == "eq15"
        if self.mode == "velocity":
            w0 = _sqrt0(_so3.dot(ev, ev))
        elif has_tr:
            w0 = _sqrt0(jnp.sum(c.p11 * ex * ex + 2.0 * c.p12 * ex * ev + c.p22 * ev * ev))
        else:
            w0 = jnp.zeros((), dtype)
        coupling = c.beta * c.kappa * s
        checks += [coupling <= mg * c.gamma0, c.t_ok]
        gamma = c.gamma0 - coupling
        w_floor = c.beta * c.B * s / _nzpos(gamma)
        w_sup = jnp.maximum(w0, w_floor)
        delta = c.kappa * w_sup
        ex_sup = _sqrt0(c.hx * w_sup * w_sup) + (n_x if tx else 0.0)
        ev_sup = _sqrt0(c.hv * w_sup * w_sup) + (n_v if tv else 0.0)
        if tx:
            checks += [ex_sup <= mg * x_tol, ex_sup <= mg * x_div]
        if tv:
            checks += [ev_sup <= mg * v_tol, ev_sup <= mg * v_div]
        zero = jnp.zeros((), dtype)
        f_dev = zero
        if self.mode == "attitude":
            omega_sup = eomega_sup  # R_d constant: Omega_d = 0, Omega = e_Omega
            if self.thrust == "eq15":
                # f = (kx ex3 + kv ev3 + m g) / (e3 . R e3), eq. (15); |e3.Re3 - e3.Rd e3| <= ||Q - I|| = sqrt(2 Psi)
                eps_c = _sqrt0(2.0 * psi_sup)
                cd = abs(self.cd)
                checks.append(eps_c <= mg * (cd - self.c_min))  # the eq. (16) guard stays inactive
                checks.append(delta <= mg * c.B)
                # |f| in [(B - delta) / (cd + eps_c), (B + delta) / (cd - eps_c)], sign(f) = sign(e3 . R_d e3)
                f0 = math.copysign(1.0, self.cd) * c.B / cd
                f_dev = jnp.maximum(
                    c.B / cd - (c.B - delta) / (cd + eps_c), (c.B + delta) / _nzpos(cd - eps_c) - c.B / cd
                )
                if self.min_thrust is not None:
                    checks.append(f_dev <= mg * (f0 - self.min_thrust))
            else:
                f0 = jnp.asarray(self.thrust_value, dtype) if self.thrust == "constant" else c.B
                if self.min_thrust is not None:
                    f0 = jnp.maximum(f0, self.min_thrust)
            # rotors (eq. 1): |f_i - f/4| <= |f - f0|/4 + rotor_row ||M||, with (eq. 11, Omega_d = 0)
            # ||M|| <= kR ||e_R|| + kO ||e_Omega|| + ||Omega x J Omega||
            M_sup = c.kR * s + c.kO_max * eomega_sup + c.lspread * eomega_sup * eomega_sup
            rotor_dev = 0.25 * f_dev + c.rotor_row * M_sup
            if self.motor_limit is not None:
                r0 = 0.25 * f0
                room = jnp.minimum(r0, self.motor_limit - r0)
                checks += [room > 0, rotor_dev <= mg * room]
        else:
            rotor_dev = zero
            # R_c well defined (eq. 24/43) and the heading away from the eq. (36)/(52) fallback:
            # ||A + m g e3|| <= delta < B, angle(b3c, e3) <= asin(delta / B)
            checks.append(delta <= mg * c.B)
            phi = jnp.arcsin(jnp.clip(delta / _nzpos(c.B), 0.0, 1.0))
            room = min(
                self.heading_angle - self.heading_min_angle, math.pi - self.heading_min_angle - self.heading_angle
            )
            checks.append(phi <= mg * room)
            sin_min = jnp.minimum(jnp.sin(self.heading_angle - phi), jnp.sin(self.heading_angle + phi))
            # ||Omega_c|| (eq. 22/41): ||b3c'|| <= ||A'|| / ||A||, ||b2c'|| <= ||b3c'|| / sin, ||b1c'|| <= both
            X_sup = (delta + c.B) * s
            evdot_sup = (delta + X_sup) / c.m  # m e_v' = -kx e_x - kv e_v - X (eq. 3)
            Adot_sup = c.kv_max * evdot_sup + (c.kx_max * ev_sup if self.mode == "position" else 0.0)
            n3 = Adot_sup / _nzpos(c.B - delta)
            n2c = n3 / _nzpos(sin_min)
            n1 = n2c + n3
            omega_c_sup = _sqrt0(0.5 * (n1 * n1 + n2c * n2c + n3 * n3))
            omega_sup = eomega_sup + omega_c_sup
        checks += [omega_sup <= mg * omega_div, self.dt * omega_sup <= STEP_ROTATION_MAX]
        out = [V1, psi_sup, eomega_sup, s, w0, w_sup, ex_sup, ev_sup, omega_sup, delta, f_dev, rotor_dev]
        ok = _finite(*out)
        out.insert(1, Vm)
        for ch in checks:
            ok = ok & ch
        return DecisionBounds(*out, ok=ok & self.enabled)

    def bounds(self, state: State, out, params: QuadParams, gains: Gains, consts=None) -> DecisionBounds:
        """:class:`DecisionBounds` at one sample (``out``: the ControlOutput there)."""
        c = self.constants(params, gains) if consts is None else consts
        b = self._bounds(out.Psi, out.eR, out.eOmega, out.ex, out.ev, params.J, c)
        fin = _finite(state.x, state.v, state.R, state.omega, out.Psi, out.eR, out.eOmega, out.ex, out.ev, out.f, out.M)
        return b.replace(ok=b.ok & fin)

    def converged(self, state: State, out, summ, params: QuadParams, gains: Gains, consts=None):
        """True (a jnp bool) only when the sample's class (converged) and its convergence time,
        flags and max_* fields at t_final are certain from this sample on.

        ``summ``: the SampleSummary with the samples so far (with or without this one folded
        in: the bounds cover this sample too).  Single vehicle; element-wise when ``consts``
        (from :meth:`constants`) is given."""
        b = self.bounds(state, out, params, gains, consts)
        ok = b.ok & ~summ.frozen

        def below(bound, mx):  # mx > 0: an error that was exactly 0 so far could round to a tiny value
            return (bound <= (1.0 - MAX_SLACK) * mx) & (mx > 0)

        # the running maxima cannot grow (fields identically zero in the mode, e.g. e_x in attitude
        # mode with hover thrust, stay 0 and are not checked)
        ok = ok & below(b.psi_sup, summ.max_psi) & below(b.eomega_sup, summ.max_eomega)
        if self.mode != "attitude" or self.thrust == "eq15":
            if self.mode != "velocity":
                ok = ok & below(b.ex_sup, summ.max_ex)
            ok = ok & below(b.ev_sup, summ.max_ev)
        return ok

    # ------------------------------------------------------------------------------ manifest
    def describe(self) -> dict:
        """A JSON-able description for the study manifest."""
        d = {"enabled": self.enabled, "reason": self.reason}
        if not self.enabled:
            return d
        d.update(
            mode=self.mode,
            margin=self.margin,
            max_slack=MAX_SLACK,
            step_rotation_max=STEP_ROTATION_MAX,
            rounding_widening=list(self.noise),
            tolerances=list(self.tol),
            tracks=list(self.tracks),
            rho=[ATTITUDE_RHO, TRANSLATIONAL_RHO],
            constants={n: list(v) if isinstance(v, tuple) else v for n, v in self.host},
        )
        if self.thrust is not None:
            d["thrust"] = self.thrust
        if self.motor_limit is not None:
            d["motor_limit"] = self.motor_limit
        return d


# ------------------------------------------------------------------------------------ building


def _off(reason: str) -> DecisionRule:
    return DecisionRule(enabled=False, reason=reason)


def _const_value(fn):
    return np.asarray(fn.value, np.float64).reshape(fn.shape) if isinstance(fn, Constant) else None


def _structural(cfg: BasinConfig):
    """None, or why the argument does not cover this study."""
    extra = sorted({f.name for f in dataclasses.fields(cfg)} - _KNOWN_FIELDS - {"plant"})
    if extra:
        return f"BasinConfig has fields the rule was not checked against: {extra}"
    if getattr(cfg, "plant", None) is not None:
        return "a plant apart from the model (mixer, rotor lag, mismatch or disturbance): the argument assumes plant = model"
    if cfg.integrator not in INTEGRATORS_OK:
        return f"integrator {cfg.integrator!r}: the margin is meant for the 4th-order ones {INTEGRATORS_OK}"
    man = cfg.command
    if len(man.segments) != 1:
        return "multi-segment maneuver (the command changes after a switch)"
    seg = man.segments[0]
    cmd, ctrl = seg.command, seg.controller
    kR = np.asarray(cfg.gains.kR, np.float64)
    if kR.ndim and not np.all(kR == kR.reshape(-1)[0]):
        return f"per-axis kR with unequal entries {kR.tolist()}: V1 = e_Omega.J e_Omega/2 + kR Psi needs a scalar kR"
    if isinstance(cmd, AttitudeCommand):
        if not isinstance(cmd.Rd, Constant):
            return "time-varying attitude command R_d (only Constant commands qualify)"
        if cmd.x3d is not None and not isinstance(cmd.x3d, Constant):
            return "time-varying altitude command x3d (only Constant commands qualify)"
        th = ctrl.thrust
        if th.kind not in THRUSTS_OK:
            return f"attitude thrust law {th.kind!r}: only {THRUSTS_OK} are covered"
        if th.kind == "eq15" and cmd.x3d is None:
            return "eq. (15) thrust without an altitude command"
        Rd = _const_value(cmd.Rd)
        if Rd.shape != (3, 3) or np.linalg.norm(Rd.T @ Rd - np.eye(3)) > 1e-6 or abs(np.linalg.det(Rd) - 1) > 1e-6:
            return "R_d is not a rotation"
    elif isinstance(cmd, (PositionCommand, VelocityCommand)):
        name = "xd" if isinstance(cmd, PositionCommand) else "vd"
        if not isinstance(getattr(cmd, name), Constant):
            return f"time-varying {name} (only Constant commands qualify)"
        if not isinstance(cmd.b1d, Constant):
            return "time-varying heading b1d (only Constant commands qualify)"
        if ctrl.feedforward != "exact":
            return f"feedforward {ctrl.feedforward!r}: the attitude-error argument needs the exact Omega_c, dOmega_c/dt"
        if cfg.motor_limit is not None:
            return f"{cfg.mode} mode with a rotor limit: Omega_c, dOmega_c/dt in the moment are not bounded by the rule"
        b1d = _const_value(cmd.b1d)
        if not np.all(np.isfinite(b1d)) or np.linalg.norm(b1d) == 0:
            return "b1d is zero or not finite"
    else:  # pragma: no cover - BasinConfig admits only these
        return f"command type {type(cmd).__name__}"
    return None


def decision_rule(config: BasinConfig, margin: float = MARGIN) -> DecisionRule:
    """The early-decision rule of ``config`` (host side, float64), or a disabled rule whose
    ``reason`` says why no early "converged" is sound for this study.

    ``margin`` in (0, 1): the fraction of each condition's room a bound may use (MARGIN)."""
    if not isinstance(config, BasinConfig):
        raise TypeError(f"config must be a BasinConfig, got {type(config).__name__}")
    margin = float(margin)
    if not 0.0 < margin < 1.0:
        raise ValueError(f"margin must be in (0, 1), got {margin}")
    cfg = config
    why = _structural(cfg)
    if why is not None:
        return _off(why)
    seg = cfg.command.segments[0]
    cmd, ctrl = seg.command, seg.controller
    kw = dict(
        enabled=True,
        reason="",
        mode=cfg.mode,
        margin=margin,
        tol=(cfg.psi_tol, cfg.omega_tol, cfg.x_tol, cfg.v_tol),
        div=(cfg.omega_div, cfg.x_div, cfg.v_div),
        tracks=tuple(bool(t) for t in cfg.tracks),
        dt=cfg.dt,
        motor_limit=cfg.motor_limit,
    )
    if cfg.mode == "attitude":
        th = ctrl.thrust
        kw.update(
            thrust=th.kind,
            thrust_value=th.value,
            min_thrust=th.min_thrust,
            c_min=float(th.c_min),
            cd=float(_const_value(cmd.Rd)[2, 2]),
        )
    else:
        b1d = _const_value(cmd.b1d)
        b1d = b1d / np.linalg.norm(b1d)
        eps = float(np.finfo(np.dtype(cfg.dtype)).eps)
        htol = math.sqrt(eps) if ctrl.heading_tol is None else float(ctrl.heading_tol)
        kw.update(
            heading_angle=float(np.arccos(np.clip(b1d[2], -1.0, 1.0))),
            heading_min_angle=float(np.arcsin(max(HEADING_WARN_SIN, htol))),
        )
    rule = DecisionRule(**kw)
    rule = dataclasses.replace(rule, noise=tuple(FLOOR_FACTOR * v for v in _rounding_floors(cfg, rule.mode)))
    why = _resolution_reason(cfg, rule)
    if why is not None:
        return _off(why)
    if rule.mode != "attitude":
        room = min(rule.heading_angle - rule.heading_min_angle, math.pi - rule.heading_min_angle - rule.heading_angle)
        if room <= 0:
            return _off(
                f"b1d within asin({math.sin(rule.heading_min_angle):.3g}) of the hover thrust direction e3: "
                "eq. (36)/(52) flags or falls back at the equilibrium"
            )
    if rule.mode == "attitude" and rule.thrust == "eq15" and abs(rule.cd) <= rule.c_min:
        return _off(f"|e3 . R_d e3| = {abs(rule.cd):.3g} <= c_min = {rule.c_min}: the eq. (16) guard acts at R = R_d")
    # float64 constants of the study's params and gains, and the rule at the equilibrium
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), cfg.params)
        k = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), cfg.gains)
        c, b0 = _at_equilibrium(rule, p, k)
        host = _host_constants(rule, c)
        ok0 = bool(b0.ok)
    if not ok0:
        if rule.motor_limit is not None:
            return _off(f"rotor limit {rule.motor_limit} leaves no headroom at the equilibrium thrust (eq. 1)")
        return _off("the rule's conditions fail even at the equilibrium")
    return dataclasses.replace(rule, host=host)


def _at_equilibrium(rule: DecisionRule, p, k):
    """The constants of (p, k) and the bounds at zero errors.  One compilation per structure of
    the rule: the tolerances, thresholds, margin and dt enter as traced numbers."""
    lim = rule.motor_limit
    nums = (rule.tol, rule.div, rule.margin, rule.dt, 0.0 if lim is None else lim, rule.noise)
    shape = dataclasses.replace(
        rule, tol=(0.0,) * 4, div=(0.0,) * 3, margin=0.0, dt=0.0, motor_limit=None if lim is None else 0.0, noise=()
    )
    return _equilibrium_fn(shape, p, k, jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), nums))


@functools.partial(jax.jit, static_argnums=0)
def _equilibrium_fn(shape: DecisionRule, p, k, nums):
    tol, div, margin, dt, lim, noise = nums
    lim = None if shape.motor_limit is None else lim
    rule = dataclasses.replace(
        shape, tol=tuple(tol), div=tuple(div), margin=margin, dt=dt, motor_limit=lim, noise=tuple(noise)
    )
    c = rule.constants(p, k)
    z = jnp.zeros(3, c.kR.dtype)
    return c, rule._bounds(jnp.zeros((), c.kR.dtype), z, z, z, z, p.J, c)


def _host_constants(rule: DecisionRule, c: DecisionConstants) -> tuple:
    """Float64 constants, and the decision levels in the errors' own terms (for describe())."""
    f = lambda a: float(np.asarray(a))  # noqa: E731
    psi_tol, omega_tol, x_tol, v_tol = rule.tol
    mg = rule.margin
    kR, lmin, lmax = f(c.kR), f(c.lmin), f(c.lmax)
    c1 = min(kR * mg * psi_tol, 0.5 * lmin * (mg * omega_tol) ** 2)  # the V1 level the tolerances allow
    d = {
        "kR": kR,
        "lmin_J": lmin,
        "lmax_J": lmax,
        "V1_level": c1,
        "V1_psi": c1 / kR,  # Psi decided at e_Omega = 0
        "V1_eomega": [math.sqrt(2 * c1 / lmax), math.sqrt(2 * c1 / lmin)],  # ||e_Omega|| at Psi = 0, by axis
    }
    if bool(c.a_ok):
        a_hR, a_hO, a_mu = f(c.a_hR), f(c.a_hO), f(c.a_mu)
        cm = min((mg * omega_tol) ** 2 / a_hO, 2 * mg * psi_tol / a_hR)  # the V_m level the tolerances allow
        d.update(
            modal_mu=a_mu,
            modal_hR=a_hR,
            modal_hO=a_hO,
            modal_level=cm,
            # on the slow eigenvector of the slowest axis: theta = zeta_1, ||e_Omega|| = |l1| zeta_1, V_m = zeta_1^2
            modal_psi_slow=0.5 * cm,
            modal_eomega_slow=0.5 * a_mu * math.sqrt(cm),
        )
    if rule.mode != "attitude" or rule.thrust == "eq15":
        hx, hv = f(c.hx), f(c.hv)
        lims = []
        if rule.tracks[0] and hx > 0:
            lims.append(mg * x_tol / math.sqrt(hx))
        if rule.tracks[1] and hv > 0:
            lims.append(mg * v_tol / math.sqrt(hv))
        w_tol = min(lims)
        d.update(gamma0=f(c.gamma0), beta=f(c.beta), kappa=f(c.kappa), hx=hx, hv=hv, B=f(c.B), w_level=w_tol)
        if rule.mode == "velocity":
            d["ev_level"] = w_tol
        else:
            p11, p22 = f(c.p11[2]), f(c.p22[2])
            d.update(P=[p11, f(c.p12[2]), p22], ex_level=w_tol / math.sqrt(p11), ev_level=w_tol / math.sqrt(p22))
        if f(c.beta) > 0:
            # the ||e_R|| at which the coupling floor beta B s / gamma reaches w_level, as a Psi
            s_max = w_tol * f(c.gamma0) / (f(c.beta) * (f(c.B) + f(c.kappa) * w_tol))
            d["coupling_psi"] = 1 - math.sqrt(max(1 - s_max**2, 0.0))
    if rule.motor_limit is not None:
        d["rotor_row"] = f(c.rotor_row)
    return tuple(sorted((n, tuple(v) if isinstance(v, list) else v) for n, v in d.items()))


def _rounding_floors(cfg: BasinConfig, mode: str) -> tuple:
    """Rough estimates (nu_angle, nu_omega, nu_x, nu_v) of the absolute rounding error of the
    computed attitude angle, ||e_Omega||, ||e_x||, ||e_v|| in the study's dtype (config's params
    and gains): positions and velocities carry eps times their size, the velocity also the
    cancellation g e3 - (f/m) R e3 of eq. (3); R_c inherits them through A (eq. 23 / 42), and
    e_Omega follows the angle through the moment (kR / kOmega)."""
    eps = float(np.finfo(np.dtype(cfg.dtype)).eps)
    p, k = cfg.params, cfg.gains
    g, B = float(p.g), float(p.m) * float(p.g)
    kx, kv = float(np.max(k.kx)), float(np.max(k.kv))
    kR, kO = float(np.max(k.kR)), float(np.min(k.kOmega))
    cmd = cfg.command.segments[0].command
    size = {}
    for name in ("xd", "vd", "x3d"):
        fn = getattr(cmd, name, None)
        size[name] = float(np.linalg.norm(fn.value)) if isinstance(fn, Constant) else 0.0
    nu_x = eps * (1.0 + max(size["xd"], size["x3d"]))
    nu_v = eps * (1.0 + size["vd"] + g)
    nu_ang = eps if mode == "attitude" else eps + (kx * nu_x + kv * nu_v) / B
    return nu_ang, nu_ang * (1.0 + kR / kO), nu_x, nu_v


def _resolution_reason(cfg: BasinConfig, rule: DecisionRule) -> str | None:
    """A numerical guard (not part of the proof): every tolerance the rule relies on must be
    RESOLUTION_FACTOR times above the estimated rounding floor of that error (_rounding_floors),
    else the margin cannot be trusted to absorb it."""
    nu_ang, nu_om, nu_x, nu_v = _rounding_floors(cfg, rule.mode)
    F, mg = RESOLUTION_FACTOR, rule.margin
    psi_tol, omega_tol, x_tol, v_tol = rule.tol
    need = {"psi_tol": (mg * math.sqrt(2 * psi_tol), F * nu_ang), "omega_tol": (mg * omega_tol, F * nu_om)}
    if rule.tracks[0]:
        need["x_tol"] = (mg * x_tol, F * nu_x)
    if rule.tracks[1]:
        need["v_tol"] = (mg * v_tol, F * nu_v)
    bad = [n for n, (have, floor) in need.items() if have < floor]
    if bad:
        return f"{cfg.dtype} resolution: {bad} within {F:g}x of the estimated rounding floor (see RESOLUTION_FACTOR)"
    return None
