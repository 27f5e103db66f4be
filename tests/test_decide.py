"""Tests of the sound early "converged" decision of basin studies (geoquad_jax.basin._decide,
docs/basins.md "Early decisions").

The rule is checked (a) on its constants (Lyapunov identities, the mixer), (b) on hand-made
states that are inside every tolerance but leave them, (c) along real trajectories: a
"shadow" summary runs the study's own summary and evaluates the rule at every sample, and
after the first sample where the rule says converged nothing the study stores may change
(last_bad, flags, max_*); in float64 the Lyapunov claims themselves are checked.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import _so3
from geoquad_jax._rollout import Batch, SoAFallbackWarning, Summary, batched, rollout
from geoquad_jax._step import make_step
from geoquad_jax.basin import BasinConfig, _study, sample_initial_conditions
from geoquad_jax.basin._decide import MARGIN, _modal2, decision_rule
from geoquad_jax.controllers import AttitudeControl, PositionControl
from geoquad_jax.maneuvers import hover

ATT = dict(mode="attitude", t_final=4.0, dt=2e-3)
ATT15 = dict(mode="attitude", t_final=4.0, dt=2e-3, motor_limit=15.0)
POS = dict(mode="position", t_final=5.0, dt=1e-3)
VEL = dict(mode="velocity", t_final=5.0, dt=1e-3)
STUDIES = {"attitude": ATT, "attitude15": ATT15, "position": POS, "velocity": VEL}
#: attitude mode with the altitude-tracking thrust of eq. (15) (tracks e_x3, e_v3)
EQ15 = dict(ATT, command=gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3), x3d=0.0), AttitudeControl("eq15")))


# ------------------------------------------------------------------------------------------
# the shadow summary: the study's summary plus the rule at every sample
def shadow_summary(cfg, rule, consts):
    """A rollout Summary carrying the basin summary, the first step the rule decided and the
    summary then (``snap``), the bounds then, the largest error/bound ratios after it, the largest
    one-step increase of V1 after it (relative to V1 then), and the first step all tracked errors
    were inside their tolerances (``n_in``).  ``consts``: the rule's constants of the study's
    (unbatched) params and gains, computed once outside the time loop."""
    base = _study.basin_summary(cfg)
    (psi_tol, om_tol, x_tol, v_tol), _ = _study._tol(cfg)
    tx, tv = cfg.tracks

    def init(s0):
        z = jnp.zeros((), s0.x.dtype)
        s = base.init(s0)
        i = jnp.asarray(-1, jnp.int32)
        return dict(
            summ=s, snap=s, n_dec=i, n_in=i, bnd=jnp.zeros(6, z.dtype), ratio=jnp.zeros(6, z.dtype), V1=z, dV1=z
        )

    def update(ss, info):
        summ = base.update(ss["summ"], info)
        c = consts
        b = rule.bounds(info.state, info.out, info.params, info.gains, c)
        dec = rule.converged(info.state, info.out, summ, info.params, info.gains, c)
        e = _study._errors(info.out, info.state, info.finite)
        inside = (e.psi <= psi_tol) & (e.eomega <= om_tol)
        if tx:
            inside = inside & (e.ex <= x_tol)
        if tv:
            inside = inside & (e.ev <= v_tol)
        after = ss["n_dec"] >= 0
        first = dec & ~after
        bnd = jnp.where(first, jnp.stack([b.psi_sup, b.eomega_sup, b.ex_sup, b.ev_sup, b.w_sup, b.V1]), ss["bnd"])
        cur = jnp.stack([e.psi, e.eomega, e.ex, e.ev, b.w0, b.V1])
        ratio = jnp.where(after | first, jnp.maximum(ss["ratio"], cur / jnp.where(bnd > 0, bnd, 1.0)), ss["ratio"])
        rel = (b.V1 - ss["V1"]) / jnp.where(bnd[5] > 0, bnd[5], 1.0)
        return dict(
            summ=summ,
            snap=jax.tree_util.tree_map(lambda a, o: jnp.where(first, a, o), summ, ss["snap"]),
            n_dec=jnp.where(first, info.n, ss["n_dec"]),
            n_in=jnp.where(inside & (ss["n_in"] < 0), info.n, ss["n_in"]),
            bnd=bnd,
            ratio=ratio,
            V1=b.V1,
            dV1=jnp.where(after, jnp.maximum(ss["dV1"], rel), ss["dV1"]),
        )

    def finalize(ss, fin, _):
        summ, _ = base.finalize(ss["summ"], fin, None)
        return dict(ss, summ=summ)

    return Summary(init=init, update=update, finalize=finalize, stop=lambda ss: ss["summ"].frozen)


def run_shadow(cfg, s0=None, indices=None, margin=MARGIN, layout="soa"):
    """The shadow summary over samples ``indices`` of ``cfg`` (or the batch ``s0``, batch last);
    ``layout="vmap"`` compiles faster for a handful of samples."""
    rule = decision_rule(cfg, margin=margin)
    assert rule.enabled, rule.reason
    if s0 is None:
        ic = sample_initial_conditions(cfg, indices)
        s0 = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), ic.state)
    p, k = _study.cast_params(cfg)

    def run(s, p, k):
        consts = rule.constants(p, k)  # once, outside the time loop (the eigen-decomposition of J)
        return rollout(
            cfg.command,
            s,
            p,
            k,
            shadow_summary(cfg, rule, consts),
            dt=cfg.dt,
            n_steps=cfg.n_steps,
            integrator=cfg.integrator,
            motor_limit=cfg.motor_limit,
            batch=Batch(layout=layout),
        )

    return jax.tree_util.tree_map(np.asarray, jax.jit(run)(s0, p, k))


def check_shadow(cfg, res, float64=False):
    """Assert that nothing stored changes after a decision; return (decided, converged, delays)."""
    s, snap, n_dec = res["summ"], res["snap"], res["n_dec"]
    cls, t_conv = _study.classify(s, cfg.n_steps, cfg.dt)
    dec = n_dec >= 0
    assert np.all(cls[dec] == _study.CONVERGED)
    assert np.all(s.last_bad[dec] < n_dec[dec])  # no tracked error above its tolerance after the decision
    for f in ("flags", "max_psi", "max_eomega", "max_ex", "max_ev", "last_bad", "diverged", "nonfinite"):
        assert np.array_equal(getattr(s, f)[dec], getattr(snap, f)[dec]), f
    # every error stays under the bound claimed at the decision (ratios error/bound; w0/w_sup)
    assert np.all(res["ratio"][:5, dec] <= 1.0 + (1e-9 if float64 else 1e-3))
    if float64:  # V1 non-increasing along the trajectory once decided (integration accuracy)
        assert np.all(res["dV1"][dec] <= 1e-9)
    # samples that were inside every tolerance, left, and converged later: never decided early
    reentry = (res["n_in"] >= 0) & (res["n_in"] < s.last_bad)
    assert np.all(~dec[reentry] | (n_dec[reentry] > s.last_bad[reentry]))
    conv = cls == _study.CONVERGED
    return dec, conv, n_dec * cfg.dt - t_conv, reentry


# ------------------------------------------------------------------------------------------
# constants
def test_modal_lyapunov_identities():
    """_modal2: P > 0, -(F^T P + P F) >= mu P, P^-1 as returned; over- and underdamped axes."""
    for a, b, rho in [(107.4, 30.98, 100.0), (16.0, 5.6, 1.0), (64.0, 4.0, 1.0), (1.0, 10.0, 7.0)]:
        p11, p12, p22, h11, h12, h22, mu, ok = (float(v) for v in _modal2(jnp.float64(a), jnp.float64(b), rho))
        assert ok
        P = np.array([[p11, p12], [p12, p22]])
        F = np.array([[0.0, 1.0], [-a, -b]])
        Q = -(F.T @ P + P @ F)
        assert np.all(np.linalg.eigvalsh(P) > 0)
        # smallest generalized eigenvalue of (Q, P) equals mu (the modal decay rate is exact)
        gen = np.linalg.eigvals(np.linalg.solve(P, Q)).real
        assert abs(gen.min() - mu) < 1e-9 * mu
        assert np.allclose(np.linalg.inv(P), [[h11, h12], [h12, h22]], rtol=1e-9)
        lam = np.linalg.eigvals(F)
        assert mu == pytest.approx(-2 * lam.real.max(), rel=1e-9)  # the slowest mode's rate


def test_constants_of_the_paper_vehicle():
    p, k = gq.QuadParams.paper(jnp.float64), gq.Gains.paper(dtype=jnp.float64)
    rule = decision_rule(BasinConfig(**POS, n_samples=8))
    c = jax.jit(rule.constants)(p, k)
    J = np.diagonal(np.asarray(p.J))
    assert float(c.lmin) == pytest.approx(J.min()) and float(c.lmax) == pytest.approx(J.max())
    assert bool(c.a_ok) and bool(c.kR_equal) and bool(c.t_ok)
    # the rotor bound |f_i - f/4| <= rotor_row ||M||: the largest row norm of the inverse mixer (eq. 1)
    inv = np.linalg.inv(np.asarray(gq.mixer_matrix(p)))
    assert float(c.rotor_row) == pytest.approx(np.max(np.linalg.norm(inv[:, 1:], axis=1)), rel=1e-12)
    # translational: per axis z = (e_x, e_v), z' = [[0, 1], [-kx/m, -kv/m]] z: decay rate kv/m of the circle form
    assert float(c.gamma0) == pytest.approx(0.5 * float(k.kv) / float(p.m))
    # kappa^2 = k^T P^-1 k bounds (kx e_x + kv e_v)^2 by kappa^2 V
    P = np.array([[float(c.p11[0]), float(c.p12[0])], [float(c.p12[0]), float(c.p22[0])]])
    kk = np.array([float(k.kx), float(k.kv)])
    assert float(c.kappa) ** 2 == pytest.approx(kk @ np.linalg.inv(P) @ kk)


def test_enabled_rules_of_the_default_studies_and_their_description():
    for name, kw in STUDIES.items():
        rule = decision_rule(BasinConfig(**kw, n_samples=8))
        assert rule.enabled and rule.reason == "", name
        d = rule.describe()
        json.dumps(d)
        assert d["margin"] == MARGIN and d["constants"]["V1_level"] > 0
        hash(rule)
        assert rule == decision_rule(BasinConfig(**kw, n_samples=8))


@dataclass(frozen=True, eq=False)
class _WindyConfig(BasinConfig):
    wind: float = 0.0


def _fn(t):
    return jnp.eye(3) + 0.0 * t


@pytest.mark.parametrize(
    "kw, why",
    [
        (
            dict(mode="attitude", command=gq.Segment(0.0, gq.AttitudeCommand(Rd=_fn), AttitudeControl("hover"))),
            "time-varying attitude command",
        ),
        (
            dict(mode="position", command=gq.PositionCommand(xd=lambda t: jnp.stack([t, 0 * t, 0 * t]))),
            "time-varying xd",
        ),
        (dict(mode="velocity", command=gq.VelocityCommand(vd=(0.0, 0.0, 0.0), b1d=_fn)), "time-varying heading"),
        (
            dict(
                mode="position",
                command=gq.Maneuver(
                    [
                        gq.Segment(0.0, gq.PositionCommand(xd=(0.0, 0, 0))),
                        gq.Segment(1.0, gq.PositionCommand(xd=(1.0, 0, 0))),
                    ]
                ),
            ),
            "multi-segment",
        ),
        (
            dict(
                mode="position", command=gq.Segment(0.0, gq.PositionCommand(xd=(0.0, 0, 0)), PositionControl("dropped"))
            ),
            "feedforward 'dropped'",
        ),
        (dict(mode="attitude", gains=gq.Gains(69.44, 24.3, np.array([8.81, 8.81, 5.0]), 2.54)), "unequal entries"),
        (dict(mode="position", motor_limit=15.0), "rotor limit"),
        (dict(mode="velocity", motor_limit=15.0), "rotor limit"),
        (
            dict(
                mode="attitude",
                command=gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3), x3d=0.0), AttitudeControl("projected")),
            ),
            "thrust law 'projected'",
        ),
        (
            dict(
                mode="attitude",
                command=gq.Segment(
                    0.0,
                    gq.AttitudeCommand(Rd=np.eye(3)),
                    AttitudeControl(gq.AttitudeThrust("waypoint", waypoint=(0.0, 0, 0))),
                ),
            ),
            "thrust law 'waypoint'",
        ),
        (dict(mode="attitude", integrator="euler"), "integrator 'euler'"),
        (dict(mode="attitude", motor_limit=10.0), "no headroom"),  # hover needs 10.64 N per rotor
        (dict(mode="position", command=hover(b1d=(0.0, 0.0, 1.0))), "b1d within"),
        (dict(mode="position", command=hover(x=(1000.0, 0.0, 0.0))), "float32 resolution"),
        (dict(mode="attitude", omega_tol=1e-5), "float32 resolution"),
    ],
)
def test_rule_is_off_with_its_reason(kw, why):
    rule = decision_rule(BasinConfig(n_samples=8, **kw))
    assert not rule.enabled
    assert why in rule.reason, rule.reason
    assert rule.describe() == {"enabled": False, "reason": rule.reason}


def test_rule_is_off_for_config_fields_it_does_not_know():
    rule = decision_rule(_WindyConfig(n_samples=8, wind=1.0))
    assert not rule.enabled and "wind" in rule.reason
    with pytest.raises(TypeError, match="BasinConfig"):
        decision_rule({"mode": "attitude"})
    with pytest.raises(ValueError, match="margin"):
        decision_rule(BasinConfig(n_samples=8), margin=1.5)


def test_per_lane_gains_with_unequal_kR_never_decide(att64):
    """The host check sees the config's gains; a lane's own unequal kR is refused in jnp."""
    cfg, rule = att64
    p, k = _study.cast_params(cfg)
    k = k.replace(kR=jnp.full(3, 8.81))  # per-axis, equal: decided
    s = gq.State.hover(dtype=jnp.float64).replace(omega=jnp.asarray([1e-4, 0.0, 0.0]))
    summ = _big_summary(jnp.float64)
    assert _converged(rule, s, _control(cfg, s, k), summ, p, k)
    k2 = k.replace(kR=jnp.asarray([8.81, 8.81, 8.0]))
    assert not _converged(rule, s, _control(cfg, s, k2), summ, p, k2)


# ------------------------------------------------------------------------------------------
# hand-made states
def _big_summary(dtype, value=1.0):
    z = _study.summary_init(dtype)
    v = jnp.asarray(value, dtype)
    return z.replace(max_psi=v, max_eomega=v, max_ex=v, max_ev=v)


_JIT: dict = {}


def _cached(key, make):
    if key not in _JIT:
        _JIT[key] = make()
    return _JIT[key]


def _control(cfg, s, k=None):
    """The ControlOutput of the study's controller at state ``s`` (jitted per config)."""
    p, k0 = _study.cast_params(cfg)
    step = make_step(cfg.command, cfg.dt, cfg.integrator, cfg.motor_limit)
    fn = _cached(("control", id(cfg)), lambda: jax.jit(lambda s, p, k: step.sample(s, 0, p, k)[0]))
    return fn(s, p, k0 if k is None else k)


def _converged(rule, *args):
    return bool(_cached(("converged", rule), lambda: jax.jit(rule.converged))(*args))


def _bounds(rule, *args):
    return _cached(("bounds", rule), lambda: jax.jit(rule.bounds))(*args)


T_HAND = 1.5  # horizon of the hand-made simulations (one compilation per config)


def _sim(cfg, s):
    p, k = _study.cast_params(cfg)
    return gq.simulate(s, cfg.command, p, k, dt=cfg.dt, t_final=T_HAND, motor_limit=cfg.motor_limit)


def _inside(cfg, out):
    e = lambda a: float(jnp.linalg.norm(a))  # noqa: E731
    ok = float(out.Psi) <= cfg.psi_tol and e(out.eOmega) <= cfg.omega_tol
    tx, tv = cfg.tracks
    return ok and (not tx or e(out.ex) <= cfg.x_tol) and (not tv or e(out.ev) <= cfg.v_tol)


def _study64(kw):
    cfg = BasinConfig(**kw, n_samples=8, dtype="float64")
    return cfg, decision_rule(cfg)


@pytest.fixture(scope="module")
def att64():
    return _study64(ATT)


@pytest.mark.parametrize(
    "theta, omega",
    [
        (0.0134, 0.0),  # Psi = 9e-5 at rest: the restoring moment spins it up past omega_tol
        (0.01, 0.009),  # Psi = 5e-5 and Omega driving it up: the slow mode then has |e_Omega| ~ 4 theta
    ],
)
def test_attitude_state_inside_the_tolerances_that_leaves_is_not_decided(att64, theta, omega):
    cfg, rule = att64
    p, k = _study.cast_params(cfg)
    e1 = jnp.asarray([1.0, 0.0, 0.0])
    s = gq.State.hover(R=_so3.exp(theta * e1), dtype=jnp.float64).replace(omega=omega * e1)
    out = _control(cfg, s)
    assert _inside(cfg, out)
    assert not _converged(rule, s, out, _big_summary(jnp.float64), p, k)
    tr = _sim(cfg, s)
    psi_max = np.asarray(tr.Psi).max()
    om_max = np.linalg.norm(np.asarray(tr.eOmega), axis=1).max()
    assert psi_max > cfg.psi_tol or om_max > cfg.omega_tol  # it does leave: deciding here would be wrong


def test_attitude_state_deep_inside_is_decided_and_stays(att64):
    cfg, rule = att64
    p, k = _study.cast_params(cfg)
    s = gq.State.hover(R=_so3.exp(jnp.asarray([2e-4, -1e-4, 3e-4])), dtype=jnp.float64).replace(
        omega=jnp.asarray([1e-3, 5e-4, -5e-4])
    )
    out = _control(cfg, s)
    summ = _big_summary(jnp.float64)
    assert _converged(rule, s, out, summ, p, k)
    b = _bounds(rule, s, out, p, k)
    tr = _sim(cfg, s)
    assert np.asarray(tr.Psi).max() <= float(b.psi_sup) * (1 + 1e-9)
    assert np.linalg.norm(np.asarray(tr.eOmega), axis=1).max() <= float(b.eomega_sup) * (1 + 1e-9)
    # the running maxima matter: below the bound, the sample is not decided (max_* would change)
    assert not _converged(rule, s, out, _big_summary(jnp.float64, 0.5 * float(b.eomega_sup)), p, k)
    assert not _converged(rule, s, out, _big_summary(jnp.float64, 0.0), p, k)
    assert not _converged(rule, s, out, summ.replace(diverged=jnp.asarray(True)), p, k)


def _position_state(cfg, ex, ev):
    """A position-mode state with the given errors, R = R_c and e_Omega ~ 0 (fixed point)."""
    s = gq.State(x=jnp.asarray(ex), v=jnp.asarray(ev), R=jnp.eye(3), omega=jnp.zeros(3))
    for _ in range(6):
        out = _control(cfg, s)
        s = s.replace(R=out.Rc, omega=out.Omegac)  # R = R_c: e_Omega = Omega - Omega_c
    return s, _control(cfg, s)


@pytest.fixture(scope="module")
def pos64():
    return _study64(POS)


@pytest.mark.parametrize(
    "ex, ev",
    [
        ([9.5e-3, 0.0, 0.0], [9.5e-3, 0.0, 0.0]),  # e_x inside x_tol with e_v pointing out
        ([9e-3, 0.0, 0.0], [0.0, 0.0, 0.0]),  # e_x inside, at rest: the restoring force takes e_v out
    ],
)
def test_position_error_inside_the_tolerances_that_leaves_is_not_decided(pos64, ex, ev):
    cfg, rule = pos64
    p, k = _study.cast_params(cfg)
    s, out = _position_state(cfg, ex, ev)
    assert _inside(cfg, out)
    assert not _converged(rule, s, out, _big_summary(jnp.float64), p, k)
    tr = _sim(cfg, s)
    nx = np.linalg.norm(np.asarray(tr.ex), axis=1).max()
    nv = np.linalg.norm(np.asarray(tr.ev), axis=1).max()
    assert nx > cfg.x_tol or nv > cfg.v_tol  # it does leave


def test_position_state_deep_inside_is_decided_and_stays(pos64):
    cfg, rule = pos64
    p, k = _study.cast_params(cfg)
    s, _ = _position_state(cfg, [1e-4, -2e-4, 1e-4], [-3e-4, 2e-4, 1e-4])
    s = s.replace(omega=s.omega + jnp.asarray([5e-4, -3e-4, 2e-4]))  # e_Omega not at the rounding floor
    out = _control(cfg, s)
    summ = _big_summary(jnp.float64)
    assert _converged(rule, s, out, summ, p, k)
    b = _bounds(rule, s, out, p, k)
    tr = _sim(cfg, s)
    for err, bound in ((tr.ex, b.ex_sup), (tr.ev, b.ev_sup), (tr.eOmega, b.eomega_sup)):
        assert np.linalg.norm(np.asarray(err), axis=1).max() <= float(bound) * (1 + 1e-9)
    assert np.asarray(tr.Psi).max() <= float(b.psi_sup) * (1 + 1e-9)


@pytest.mark.slow  # a rollout of its own; the states inside the tolerances that leave are in the default tier
def test_trajectory_that_enters_the_tolerances_and_leaves_is_not_decided_early():
    """Sample 0: an attitude trajectory about the principal axis e1 built from the two modes of
    J11 y' = -kR x - kO y: the fast mode cancels the angular rate while the angle is inside
    psi_tol, then the slow mode (|y| = |l1| x) takes ||e_Omega|| out of omega_tol again.
    Samples 1-7: basin samples of the study.  Float64: the shadow checks, Lyapunov claims included."""
    cfg = BasinConfig(**dict(ATT, t_final=3.0, dt=4e-3), n_samples=8, dtype="float64")
    j, kR, kO = 0.082, 8.81, 2.54
    l1, l2 = np.sort(np.roots([j, kO, kR]).real)[::-1]  # slow, fast
    a, tstar = 0.02, 0.1  # slow amplitude; y crosses 0 at t*, where x ~ 0.85 a e^(l1 t*) < 0.0141
    b = -a * l1 / l2 * np.exp((l1 - l2) * tstar)  # a l1 e^(l1 t*) + b l2 e^(l2 t*) = 0
    x0, y0 = a + b, a * l1 + b * l2
    e1 = jnp.asarray([1.0, 0.0, 0.0])
    s0 = gq.State.hover(R=_so3.exp(x0 * e1), dtype=jnp.float64).replace(omega=y0 * e1)
    basin = sample_initial_conditions(cfg, np.arange(1, 8)).state
    batch = jax.tree_util.tree_map(lambda a, b: jnp.moveaxis(jnp.concatenate([a[None], b]), 0, -1), s0, basin)
    res = run_shadow(cfg, s0=batch, layout="vmap")
    n_in, last_bad, n_dec = int(res["n_in"][0]), int(res["summ"].last_bad[0]), int(res["n_dec"][0])
    assert 0 < n_in < last_bad  # entered, left again, converged later
    assert n_dec > last_bad  # decided only after the final entry
    dec, conv, delay, reentry = check_shadow(cfg, res, float64=True)
    assert reentry[0] and conv.all() and dec.all()
    assert np.all(delay[dec] < 0.5)


# ------------------------------------------------------------------------------------------
# degenerate inputs
def test_degenerate_inputs_give_false_not_nan(att64, pos64):
    for cfg, rule in (att64, pos64):
        p, k = _study.cast_params(cfg)
        summ = _big_summary(jnp.float64)
        if cfg.mode == "attitude":
            s_eq = gq.State.hover(dtype=jnp.float64)
        else:
            s_eq = _position_state(cfg, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])[0]
        out_eq = _control(cfg, s_eq)
        assert _converged(rule, s_eq, out_eq, summ, p, k)  # zero errors, large maxima
        b = _bounds(rule, s_eq, out_eq, p, k)
        assert not any(np.isnan(np.asarray(v)).any() for v in jax.tree_util.tree_leaves(b))
        cases = {
            "Psi = 0, e_Omega large": s_eq.replace(omega=jnp.asarray([0.0, 0.0, 5.0])),
            "huge errors": s_eq.replace(R=_so3.exp(jnp.asarray([math.pi - 1e-3, 0, 0])), omega=jnp.full(3, 1e6)),
            "non-finite": s_eq.replace(omega=jnp.asarray([jnp.nan, 0.0, 0.0])),
            "infinite x": s_eq.replace(x=jnp.asarray([jnp.inf, 0.0, 0.0])),
        }
        for name, s in cases.items():
            out = _control(cfg, s)
            assert not _converged(rule, s, out, summ, p, k), name
            b = _bounds(rule, s, out, p, k)
            if name in ("Psi = 0, e_Omega large", "huge errors"):
                assert not any(np.isnan(np.asarray(v)).any() for v in jax.tree_util.tree_leaves(b)), name

        # the bounds are differentiable at zero errors (double-where forms): finite gradients
        c = jax.jit(rule.constants)(p, k)
        z = jnp.zeros(3)

        def level(e):
            b = rule._bounds(jnp.zeros(()), e[0], e[1], e[2], e[3], p.J, c)
            return b.w_sup + b.eomega_sup + b.psi_sup + b.ex_sup + b.ev_sup

        g = jax.jit(jax.grad(level))(jnp.stack([z, z, z, z]))
        assert np.all(np.isfinite(np.asarray(g)))


def test_converged_batches_struct_of_arrays_with_per_lane_gains(pos64):
    """With the constants given, converged is element-wise: SoA batching works (no vmap fallback)
    with per-lane params and gains, and agrees with jax.vmap."""
    cfg, rule = pos64
    p, k = _study.cast_params(cfg)
    n = 4
    ex = np.array([[1e-4, 0, 0], [8e-3, 0, 0], [0, 2e-4, 0], [1e-5, 1e-5, 0]])
    ev = np.array([[0, 1e-4, 0], [9e-3, 0, 0], [0, 0, 1e-4], [0, 0, 0]])
    states, outs = zip(*[_position_state(cfg, a, b) for a, b in zip(ex, ev)])
    last = lambda *xs: jnp.stack(xs, axis=-1)  # noqa: E731
    S = jax.tree_util.tree_map(last, *states)
    O = jax.tree_util.tree_map(last, *outs)
    P = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n, axis=-1), p)
    K = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n, axis=-1), k).replace(
        kv=jnp.asarray([24.304, 24.304, 24.304, 20.0])
    )
    summ = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n, axis=-1), _big_summary(jnp.float64))
    C = jax.jit(jax.vmap(rule.constants, in_axes=-1, out_axes=-1))(P, K)
    fn = lambda s, o, sm, pp, kk, c: rule.converged(s, o, sm, pp, kk, c)  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("error", SoAFallbackWarning)
        soa = jax.jit(batched(fn, (True,) * 6, "soa", 0))(S, O, summ, P, K, C)
    vm = jax.jit(jax.vmap(fn, in_axes=-1))(S, O, summ, P, K, C)
    assert np.array_equal(np.asarray(soa), np.asarray(vm))
    one = [_converged(rule, states[i], outs[i], _big_summary(jnp.float64), p, k) for i in range(3)]
    assert list(np.asarray(vm)[:3]) == one == [True, False, True]


# ------------------------------------------------------------------------------------------
# along trajectories
def test_eq15_rule_tracks_the_altitude_loop():
    rule = decision_rule(BasinConfig(**EQ15, n_samples=8))
    assert rule.enabled and rule.tracks == (True, True) and rule.thrust == "eq15"
    c = dict(rule.host)
    assert c["gamma0"] == pytest.approx(2.8) and c["beta"] == 0.0  # exactly linear: no coupling term


@pytest.mark.slow
@pytest.mark.parametrize("study", sorted(STUDIES) + ["eq15"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_along_basin_trajectories(study, dtype):
    """32 basin samples of each default study (study defaults for t_final and dt), both dtypes."""
    cfg = BasinConfig(**(EQ15 if study == "eq15" else STUDIES[study]), n_samples=32, dtype=dtype)
    res = run_shadow(cfg, indices=np.arange(32))
    dec, conv, delay, reentry = check_shadow(cfg, res, float64=dtype == "float64")
    frac = dec.sum() / max(conv.sum(), 1)
    print(
        f"{study} {dtype}: converged {conv.sum()}/32, decided {dec.sum()} ({frac:.2f}), "
        f"median delay {np.median(delay[dec]) if dec.any() else float('nan'):.3f} s, re-entries {reentry.sum()}"
    )
    assert conv.sum() >= (4 if study == "attitude15" else 8)  # with 15 N most samples need longer than 4 s
    if study == "eq15":
        # x3 = x3d, v3 = 0 at t = 0 and eq. (15) makes the altitude loop exactly linear: unless the
        # eq. (16) guard acted, e_x3 is rounding noise and its running maximum is never final
        noise = (res["summ"].max_ex < 1e-3 * cfg.x_tol) | (res["summ"].max_ev < 1e-3 * cfg.v_tol)
        assert np.all(dec[conv & ~noise]) and (dec & ~noise).sum() >= 8
    else:
        assert frac >= (0.6 if study == "attitude15" else 0.9)
    assert np.median(delay[dec]) < 0.5


def measure(study_kw, n, margin=MARGIN, dtype="float32"):
    """Decision statistics of one study over samples 0..n-1 (see docs/basins.md, "How early it
    decides"): counts, median convergence and decision times, delays, and the fraction of
    vehicle-steps (decision time, or t_final, over N t_final) against the ideal (convergence time)."""
    cfg = BasinConfig(**study_kw, n_samples=n, dtype=dtype)
    res = run_shadow(cfg, indices=np.arange(n), margin=margin)
    dec, conv, delay, reentry = check_shadow(cfg, res, float64=dtype == "float64")
    cls, t_conv = _study.classify(res["summ"], cfg.n_steps, cfg.dt)
    T = cfg.t_final
    t_dec = res["n_dec"] * cfg.dt
    return dict(
        samples=n,
        margin=margin,
        dtype=dtype,
        classes=np.bincount(cls, minlength=4).tolist(),
        converged=int(conv.sum()),
        decided=int(dec.sum()),
        median_t_conv=float(np.median(t_conv[conv])),
        median_t_decided=float(np.median(t_dec[dec])),
        median_delay=float(np.median(delay[dec])),
        p90_delay=float(np.percentile(delay[dec], 90)),
        max_delay=float(delay[dec].max()),
        steps_fraction=float((t_dec[dec].sum() + (n - dec.sum()) * T) / (n * T)),
        ideal_fraction=float((t_conv[conv].sum() + (n - conv.sum()) * T) / (n * T)),
        reentries=int(reentry.sum()),
    )


@pytest.mark.slow
def test_measure_decision_times():
    """The table of docs/basins.md ("How early it decides"): 256 float32 samples per study.
    Writes the JSON to $GEOQUAD_DECIDE_OUT if set (docs/results/early_decisions.json)."""
    out = {name: measure(kw, 256) for name, kw in STUDIES.items()}
    for name, r in out.items():
        print(name, r)
        assert r["decided"] >= (0.8 if name == "attitude15" else 0.95) * r["converged"]
        assert r["steps_fraction"] < 1.0 and r["steps_fraction"] >= r["ideal_fraction"]
    path = os.environ.get("GEOQUAD_DECIDE_OUT")
    if path:  # atomically: a temporary file, then os.replace
        with open(path + ".tmp", "w") as fh:
            json.dump(out, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.replace(path + ".tmp", path)
