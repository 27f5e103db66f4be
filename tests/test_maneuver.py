"""Segments, controllers and maneuvers: validation, waypoint resolution, the "dropped"
feed-forward and the waypoint thrust against independent numpy transcriptions.

Almost everything here evaluates one controller sample (no time loop), so the file is cheap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _shared import HOVER, HOVER_DT, HOVER_T

import geoquad_jax as gq
from geoquad_jax import so3

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
m, g = 4.34, 9.81
E3 = np.array([0.0, 0.0, 1.0])

POS = gq.PositionCommand(xd=(0.0, 0.0, 0.0))
VEL = gq.VelocityCommand(vd=(1.0, 0.0, 0.0))
ATT = gq.AttitudeCommand(Rd=np.eye(3))
ATT_X3D = gq.AttitudeCommand(Rd=np.eye(3), x3d=-1.0)

# a generic state: tilted, moving, spinning
S_GEN = gq.State(
    x=jnp.asarray([0.3, -0.4, -0.8]),
    v=jnp.asarray([0.5, 0.2, -0.3]),
    R=so3.exp(jnp.asarray([0.4, -0.7, 0.3])),
    omega=jnp.asarray([0.6, -0.9, 0.4]),
)


def _circle(t):
    return jnp.stack([jnp.cos(1.5 * t), jnp.sin(1.5 * t), -0.3 * t])


def _b1d(t):
    return jnp.stack([jnp.cos(0.4 * t), jnp.sin(0.4 * t), 0.0 * t])


def _vd(t):
    return jnp.stack([1 + 0.5 * t, 0.2 * jnp.sin(2 * jnp.pi * t), -0.1 + 0.0 * t])


# ---- validation -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "cmd, ctrl",
    [
        (POS, gq.VelocityControl()),
        (POS, gq.AttitudeControl(thrust="hover")),
        (VEL, gq.PositionControl()),
        (ATT, gq.PositionControl()),
        (ATT, gq.VelocityControl()),
    ],
    ids=["pos+vel", "pos+att", "vel+pos", "att+pos", "att+vel"],
)
def test_wrong_controller_for_the_mode(cmd, ctrl):
    with pytest.raises(ValueError, match="controller"):
        gq.Segment(0.0, cmd, ctrl)


def test_segment_type_errors():
    with pytest.raises(TypeError, match="controller"):
        gq.Segment(0.0, POS, "pid")
    with pytest.raises(TypeError, match="command"):
        gq.Segment(0.0, "hover", None)
    with pytest.raises(TypeError, match="t_start"):
        gq.Segment(None, POS)
    with pytest.raises(ValueError, match="finite"):
        gq.Segment(float("inf"), POS)


def test_default_controllers_per_mode():
    assert gq.Segment(0.0, POS).controller == gq.PositionControl()
    assert gq.Segment(0.0, VEL).controller == gq.VelocityControl()
    att = gq.Segment(0.0, ATT_X3D).controller
    assert isinstance(att, gq.AttitudeControl) and att.thrust.kind == "eq15"
    assert gq.PositionControl().feedforward == "exact" and gq.PositionControl().heading_tol is None


@pytest.mark.parametrize("thrust", ["eq15", "projected", gq.AttitudeThrust("eq15", c_min=0.3)])
def test_altitude_thrust_laws_need_x3d(thrust):
    with pytest.raises(ValueError, match="x3d"):
        gq.Segment(0.0, ATT, gq.AttitudeControl(thrust=thrust))
    # the default attitude law is eq. (15): a bare AttitudeCommand without x3d is refused too
    with pytest.raises(ValueError, match="x3d"):
        gq.Segment(0.0, ATT)
    with pytest.raises(ValueError, match="x3d"):
        gq.simulate(gq.State.hover(), ATT, P, K, dt=1e-3, t_final=0.01)
    # with an altitude command, or a law that needs none, it is accepted
    gq.Segment(0.0, ATT_X3D, gq.AttitudeControl(thrust=thrust))
    for ok in ("hover", 40.0, gq.AttitudeThrust("waypoint", waypoint=(1.0, 2.0, 3.0))):
        gq.Segment(0.0, ATT, gq.AttitudeControl(thrust=ok))


@pytest.mark.parametrize("cls", [gq.PositionControl, gq.VelocityControl])
def test_bad_heading_tol_and_feedforward(cls):
    for bad in (0.0, 1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="heading_tol"):
            cls(heading_tol=bad)
    with pytest.raises(TypeError, match="heading_tol"):
        cls(heading_tol="small")
    for bad in ("approx", "none", None):
        with pytest.raises(ValueError, match="feedforward"):
            cls(feedforward=bad)
    cls(heading_tol=0.1, feedforward="dropped")  # valid


def test_attitude_thrust_validation():
    T = gq.AttitudeThrust
    with pytest.raises(ValueError, match="kind"):
        T("eq16")
    for c in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="c_min"):
            T("eq15", c_min=c)
    with pytest.raises(ValueError, match="value"):
        T("constant")
    with pytest.raises(ValueError, match="finite"):
        T("constant", value=float("inf"))
    with pytest.raises(ValueError, match="waypoint"):
        T("projected", waypoint=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="waypoint"):
        T("waypoint", waypoint="nearest")
    with pytest.raises(ValueError, match="waypoint"):
        T("waypoint", waypoint=(1.0, 2.0))
    with pytest.raises(ValueError, match="waypoint"):
        T("waypoint", waypoint=(1.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="kind"):
        gq.AttitudeControl(thrust="bogus")
    with pytest.raises(TypeError, match="thrust"):
        gq.AttitudeControl(thrust=[1.0, 2.0])
    assert gq.AttitudeControl(thrust=12).thrust == T("constant", value=12.0)
    assert T("waypoint", waypoint=[1, 2, 3]).waypoint == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("rule", [None, "next", "previous"])
def test_waypoint_rule_without_a_position_segment(rule):
    ctrl = gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint=rule))
    with pytest.raises(ValueError, match="position segment"):
        gq.Maneuver([gq.Segment(0.0, ATT, ctrl)])
    with pytest.raises(ValueError, match="position segment"):
        gq.simulate(gq.State.hover(), gq.Segment(0.0, ATT, ctrl), P, K, dt=1e-3, t_final=0.01)
    # velocity segments do not count: they have no x_d
    with pytest.raises(ValueError, match="position segment"):
        gq.Maneuver([gq.Segment(0.0, VEL), gq.Segment(1.0, ATT, ctrl), gq.Segment(2.0, VEL)])
    # the rule looks one way only
    only_before = [gq.Segment(0.0, POS), gq.Segment(1.0, ATT, ctrl)]
    only_after = [gq.Segment(0.0, ATT, ctrl), gq.Segment(1.0, POS)]
    bad = only_before if rule in (None, "next") else only_after
    with pytest.raises(ValueError, match="position segment"):
        gq.Maneuver(bad)
    # an unresolved waypoint used outside a Maneuver is an error, not a silent x_c
    ref = gq.AttitudeRef(Rd=jnp.eye(3), Omegad=jnp.zeros(3), Omegad_dot=jnp.zeros(3))
    with pytest.raises(ValueError, match="waypoint"):
        gq.attitude_control(gq.State.hover(), ref, P, K, ctrl.thrust)


def test_maneuver_validation():
    with pytest.raises(ValueError, match="at least one"):
        gq.Maneuver([])
    with pytest.raises(TypeError, match="Segment"):
        gq.Maneuver([POS])
    with pytest.raises(ValueError, match="t = 0"):
        gq.Maneuver([gq.Segment(0.5, POS)])
    with pytest.raises(ValueError, match="increase"):
        gq.Maneuver([gq.Segment(0.0, POS), gq.Segment(1.0, VEL), gq.Segment(1.0, POS)])
    with pytest.raises(ValueError, match="t = 0"):
        gq.simulate(gq.State.hover(), gq.Segment(1.0, POS), P, K, dt=1e-3, t_final=0.01)
    with pytest.raises(TypeError, match="Maneuver"):
        gq.simulate(gq.State.hover(), "hover", P, K, dt=1e-3, t_final=0.01)


# ---- waypoint resolution ---------------------------------------------------------------


def test_paper_section7_waypoints_and_defaults():
    man = gq.maneuvers.paper_section7()
    ctrl = man.controllers
    assert [type(c).__name__ for c in ctrl] == [
        "VelocityControl",
        "AttitudeControl",
        "PositionControl",
        "AttitudeControl",
        "PositionControl",
    ]
    # x_c = x_d(6) = [14 - 6, 0, 0] for (b) (rule "next"), x_c = x_d(8) = [6, 0, 0] for (d) ("previous")
    assert ctrl[1].thrust.kind == "waypoint" and ctrl[1].thrust.waypoint == (8.0, 0.0, 0.0)
    assert ctrl[3].thrust.kind == "waypoint" and ctrl[3].thrust.waypoint == (6.0, 0.0, 0.0)
    assert all(c.heading_tol is None and c.feedforward == "exact" for c in ctrl[0::2])  # bare eq. (36)
    # the attitude commands carry no altitude command under the waypoint law
    assert man.commands[1].x3d is None and man.commands[3].x3d is None
    assert man.t_starts == (0.0, 4.0, 6.0, 8.0, 9.0) and man.modes == (2, 0, 1, 0, 1)
    # the resolved waypoints survive the pytree round trip (controllers are static)
    leaves, tdef = jax.tree_util.tree_flatten(man)
    again = jax.tree_util.tree_unflatten(tdef, leaves)
    assert again.controllers == man.controllers
    # the old reproduction: projected thrust with the Section 7 altitude commands, heading_tol 0.1
    old = gq.maneuvers.paper_section7("projected", 0.1)
    assert [c.thrust.kind for c in old.controllers[1::2]] == ["projected", "projected"]
    assert float(old.commands[1].sample(4.0).x3d) == pytest.approx(-0.4)
    assert float(old.commands[3].sample(8.0).x3d) == pytest.approx(0.0)
    assert all(c.heading_tol == 0.1 for c in old.controllers[0::2])


def test_waypoint_rules_resolve_from_the_neighbours():
    xd1 = lambda t: jnp.stack([t, 2.0 * t, -1.0 + 0.0 * t])  # noqa: E731
    xd2 = lambda t: jnp.stack([10.0 - t, 0.0 * t, t * t])  # noqa: E731
    nxt = gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint="next"))
    dflt = gq.AttitudeControl(thrust="waypoint")  # rule None = "next"
    prev = gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint="previous"))
    fixed = gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint=(1.0, 2.0, 3.0)))
    man = gq.Maneuver(
        [
            gq.Segment(0.0, gq.PositionCommand(xd=xd1)),
            gq.Segment(1.5, ATT, prev),  # x_d of segment 0 at t = 1.5
            gq.Segment(2.0, ATT, nxt),  # x_d of segment 4 at its start t = 3
            gq.Segment(2.5, ATT, fixed),
            gq.Segment(3.0, gq.PositionCommand(xd=xd2)),
        ]
    )
    w = [c.thrust.waypoint for c in man.controllers[1:4]]
    assert w == [(1.5, 3.0, -1.0), (7.0, 0.0, 9.0), (1.0, 2.0, 3.0)]
    man2 = gq.Maneuver([gq.Segment(0.0, ATT, dflt), gq.Segment(0.5, gq.PositionCommand(xd=xd2))])
    assert man2.controllers[0].thrust.waypoint == (9.5, 0.0, 0.25)


# ---- dispatch ----------------------------------------------------------------------------


def test_maneuver_control_dispatches_to_the_segment():
    man = gq.Maneuver(
        [
            gq.Segment(0.0, gq.VelocityCommand(vd=_vd, b1d=_b1d)),
            gq.Segment(0.5, ATT, gq.AttitudeControl(thrust="waypoint")),
            gq.Segment(1.0, gq.PositionCommand(xd=_circle, b1d=_b1d), gq.PositionControl(feedforward="dropped")),
        ]
    )
    t = jnp.asarray(0.7)
    f = jax.jit(lambda i: man.control(S_GEN, t, i, P, K))  # lax.switch on a traced index
    for i, seg in enumerate(man.segments):
        want = seg.control(S_GEN, t, P, K)
        got = f(jnp.asarray(i, jnp.int32))
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    # segment switching on the integer step grid: segment i from the first n with n dt >= t_start
    assert man.start_steps(1e-3) == (0, 500, 1000)
    assert man.start_steps(0.3) == (0, 2, 4)  # 0.5 / 0.3 -> step 2; 1.0 / 0.3 = 3.33 -> step 4
    idx = [int(man.segment_index(jnp.asarray(n), 1e-3)) for n in (0, 499, 500, 999, 1000, 5000)]
    assert idx == [0, 0, 1, 1, 2, 2]
    # 1.1 / 0.1 = 11.000000000000002: a rounding error does not push the switch a step later
    late = gq.Maneuver([gq.Segment(0.0, POS), gq.Segment(1.1, VEL)])
    assert late.start_steps(0.1) == (0, 11)
    assert [int(late.segment_index(jnp.asarray(n), 0.1)) for n in (10, 11)] == [0, 1]


def test_simulate_takes_a_maneuver_a_segment_or_a_command():
    from geoquad_jax._parallel import compile_count

    cmd = HOVER.segments[0].command  # the bare command of the suite's shared program (tests/_shared.py)
    assert type(cmd) is gq.PositionCommand
    s0 = S_GEN
    kw = dict(dt=HOVER_DT, t_final=HOVER_T)
    a = gq.simulate(s0, cmd, P, K, **kw)
    n = compile_count()
    b = gq.simulate(s0, gq.Segment(0.0, cmd), P, K, **kw)
    c = gq.simulate(s0, gq.Maneuver([gq.Segment(0.0, cmd, gq.PositionControl())]), P, K, **kw)
    assert compile_count() == n  # one structure, one executable
    for other in (b, c):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(other)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---- feedforward="dropped" ------------------------------------------------------------------


@pytest.mark.parametrize(
    "cmd, cls",
    [
        (gq.PositionCommand(xd=_circle, b1d=_b1d), gq.PositionControl),
        (gq.VelocityCommand(vd=_vd, b1d=_b1d), gq.VelocityControl),
    ],
    ids=["position", "velocity"],
)
def test_dropped_feedforward(cmd, cls):
    t = jnp.asarray(0.4)
    exact = gq.Segment(0.0, cmd, cls()).control(S_GEN, t, P, K)
    drop = gq.Segment(0.0, cmd, cls(feedforward="dropped")).control(S_GEN, t, P, K)
    np.testing.assert_array_equal(np.asarray(drop.Omegac), 0.0)
    np.testing.assert_array_equal(np.asarray(drop.Omegac_dot), 0.0)
    assert np.linalg.norm(np.asarray(exact.Omegac)) > 0.1  # the exact feed-forward is not trivial here
    # f, R_c and the errors do not depend on the feed-forward
    for name in ("f", "Rc", "ex", "ev", "eR", "Psi"):
        np.testing.assert_allclose(getattr(drop, name), getattr(exact, name), rtol=1e-13, atol=1e-13, err_msg=name)
    # the moment is eq. (20) with Omega_c = dOmega_c = 0: -kR eR - kOmega Omega + Omega x J Omega
    Om = np.asarray(S_GEN.omega)
    J = np.asarray(P.J)
    M = -8.81 * np.asarray(drop.eR) - 2.54 * Om + np.cross(Om, J @ Om)
    np.testing.assert_allclose(drop.eOmega, Om, atol=1e-14)
    np.testing.assert_allclose(drop.M, M, rtol=1e-12, atol=1e-12)
    assert not np.allclose(np.asarray(drop.M), np.asarray(exact.M), atol=1e-3)


# ---- the waypoint thrust ----------------------------------------------------------------------


@pytest.mark.parametrize("kx", [16 * 4.34, (40.0, 60.0, 80.0)], ids=["scalar", "diagonal"])
def test_waypoint_thrust_is_eq19_toward_a_frozen_waypoint(kx):
    """f = (kx (x - x_c) + kv (v - 0) + m g e3 - m 0) . R e3: eq. (19) with x_d = x_c, v_d = a_d = 0."""
    xc = np.array([8.0, -1.0, -2.0])
    k = K.replace(kx=jnp.asarray(kx))
    ctrl = gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint=tuple(xc)))
    Rd = lambda t: so3.exp(jnp.stack([0.3 * t, -0.2 + 0.0 * t, t * t]))  # noqa: E731
    seg = gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd), ctrl)
    out = seg.control(S_GEN, jnp.asarray(0.3), P, k)
    x, v, R = (np.asarray(a, np.float64) for a in (S_GEN.x, S_GEN.v, S_GEN.R))
    ex = x - xc
    f = (np.asarray(kx) * ex + 5.6 * 4.34 * v + m * g * E3) @ (R @ E3)
    np.testing.assert_allclose(out.f, f, rtol=1e-13)
    np.testing.assert_allclose(out.ex, ex, atol=1e-14)
    np.testing.assert_allclose(out.ev, v, atol=1e-14)
    # the moment is still the attitude law (11) toward R_d, unaffected by the thrust law
    hover = gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd), gq.AttitudeControl(thrust="hover")).control(
        S_GEN, jnp.asarray(0.3), P, k
    )
    np.testing.assert_allclose(out.M, hover.M, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(hover.f, m * g, rtol=1e-13)
    # no clamp at zero: thrust far above the waypoint, upside down, is negative as eq. (19) says
    s_up = S_GEN.replace(
        R=so3.exp(jnp.asarray([np.pi - 0.1, 0.0, 0.0])), x=jnp.asarray([8.0, -1.0, -2.0]), v=jnp.zeros(3)
    )
    f_up = float(seg.control(s_up, jnp.asarray(0.3), P, k).f)
    assert f_up == pytest.approx(m * g * np.cos(np.pi - 0.1), rel=1e-12) and f_up < 0


def test_section7_waypoint_thrust_inside_the_maneuver():
    man = gq.maneuvers.paper_section7()
    control = jax.jit(lambda t, i: man.control(S_GEN, t, i, P, K))  # one compile, not one per primitive
    for idx, t, xc in ((1, 5.0, (8.0, 0.0, 0.0)), (3, 8.5, (6.0, 0.0, 0.0))):
        out = control(jnp.asarray(t), jnp.asarray(idx, jnp.int32))
        x, v, R = (np.asarray(a) for a in (S_GEN.x, S_GEN.v, S_GEN.R))
        f = (16 * m * (x - np.asarray(xc)) + 5.6 * m * v + m * g * E3) @ (R @ E3)
        np.testing.assert_allclose(out.f, f, rtol=1e-13)
