"""The plant apart from the controller (``_plant.py``): each effect against an analytic result.

Default tier: small, Euler where the integrator does not matter, one compile per plant shape.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import maneuvers
from geoquad_jax._dynamics import prioritized_thrusts, rotor_commands, thrusts_from_wrench, wrench_from_thrusts
from geoquad_jax._plant import _GUST_Q, GUST_MODES, _mix, gust_force, sample_seed, standard_normal

P = gq.QuadParams.paper(jnp.float64)
K = gq.Gains.paper(P)
HOVER = maneuvers.hover()
#: attitude mode, R_d = I, hover thrust f = m g (a cheaper program where the position loop is not the point)
ATT = gq.Maneuver(
    [gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3)), gq.AttitudeControl(thrust="hover"))], name="attitude R_d = I"
)


def _scaled(p, m=1.0, J=1.0):
    return p.replace(m=p.m * m, J=p.J * J)


# --------------------------------------------------------------------------------------
# rotor dynamics


def test_rotor_lag_step_response_is_first_order_rk4():
    """f_i' = (f_cmd_i - f_i) / tau from f_i(0) = 0 under a constant command f_cmd = m g / 4
    (the hover command): f_i(t) = f_cmd (1 - exp(-t / tau)).  The command
    stays constant (attitude mode with hover thrust: the command is m g / 4 per rotor at R = I,
    whatever the vehicle's height); RK4's error on this linear ODE is O((dt/tau)^4) (about 1e-7 here), and the
    discrete solution is exactly f_cmd (1 - r^n) with r the RK4 stability polynomial at -dt/tau."""
    tau, dt = 0.02, 1e-3
    pl = gq.Plant(nominal=P, tau=jnp.float64(tau))
    s0 = gq.State.hover(dtype=jnp.float64).replace(rotor=jnp.zeros(4))
    tr = gq.simulate(s0, ATT, pl, K, dt=dt, t_final=0.06)
    t = np.asarray(tr.t)
    f = np.asarray(tr.state.rotor)
    fc = float(P.m) * 9.81 / 4
    exact = fc * (1 - np.exp(-t / tau))
    assert f.shape == (t.size, 4)
    np.testing.assert_allclose(f, np.broadcast_to(exact[:, None], f.shape), rtol=0, atol=2e-7 * fc)
    z = -dt / tau
    r = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    disc = fc * (1 - r ** np.arange(t.size))
    np.testing.assert_allclose(f, np.broadcast_to(disc[:, None], f.shape), rtol=0, atol=1e-10 * fc)
    # the ControlOutput carries the wrench the rotors apply (eq. 1 with the actual arm)
    np.testing.assert_allclose(np.asarray(tr.f), f.sum(axis=1), rtol=1e-12)


# --------------------------------------------------------------------------------------
# constant disturbances and mass mismatch: the hover offset of eqs. (17)-(19)


def _hover_run(plant, t_final=8.0):
    return gq.simulate(gq.State.hover(dtype=jnp.float64), HOVER, plant, K, dt=2e-3, t_final=t_final, integrator="euler")


def test_hover_offset_under_constant_force_moment_and_mass_mismatch():
    """Position mode, x_d = 0, no integral term.  At an equilibrium (v = 0) with R e3 = b3_c,
    eq. (19) makes the thrust vector -f R e3 = -kx e_x - m_n g e3 (m_n the controller's mass)
    and eq. (3) with the actual mass m_a and the force F (inertial frame, e3 DOWN) reads
    0 = m_a g e3 - kx e_x - m_n g e3 + F, so e_x = (F + (m_a - m_n) g e3) / kx: a downward push
    or a heavier vehicle sits below the set point (e_x3 > 0).  For a vertical F that is exact
    (b3_c stays e3, Omega_c = 0), and a body moment about b3 (which leaves R e3 alone) balances
    the attitude law (20) at e_R = M_d / kR (e_R = sin(angle) b3 for a yaw offset); the inertia
    mismatch changes neither.

    A lateral F also tilts the vehicle off b3_c: the exact feed-forward computes Omega_c from
    the controller's model of the acceleration, -F/m (the force is unmodelled), so at the
    equilibrium dA/dt = kv F/m, ddA/dt2 = kx F/m for A = -kx e_x - kv e_v - m g e3 of (23),
    Omega_c = (kv F2, -kv F1, 0)/(m |A|), dOmega_c/dt likewise with kx, and (20) balances at
    e_R = (kOmega Omega_c + J dOmega_c/dt) / kR.  The tilted thrust |A| e_R adds to the push:
    to first order e_x,1 = F1 / kx (1 + (kOmega kv + J2 kx) / (kR m)) and e_x,2 with J1."""
    kx, kR, kv, kO, m = float(K.kx), float(K.kR), float(K.kv), float(K.kOmega), float(P.m)
    F = jnp.array([0.0, 0.0, 1.0])
    Md = jnp.array([0.0, 0.0, 0.2])
    tr = _hover_run(gq.Plant(nominal=P, actual=_scaled(P, m=1.1, J=0.9), force=F, moment=Md))
    want = (np.asarray(F) + (1.1 - 1.0) * m * 9.81 * np.array([0, 0, 1.0])) / kx
    assert want[2] > 0  # pushed down = below the set point in the e3-down frame
    np.testing.assert_allclose(np.asarray(tr.ex[-1]), want, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.state.x[-1]), want, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.eR[-1]), np.asarray(Md) / kR, rtol=1e-7, atol=1e-12)
    # a small lateral force: the first-order offset (the error is quadratic in F)
    F = np.array([0.05, -0.03, 0.0])
    tr = _hover_run(gq.Plant(nominal=P, actual=P.replace(m=P.m + 0.0), force=jnp.asarray(F), moment=jnp.zeros(3)))
    J = np.diag(np.asarray(P.J))
    want = F / kx * (1 + (kO * kv + np.array([J[1], J[0], 0.0]) * kx) / (kR * m))
    np.testing.assert_allclose(np.asarray(tr.ex[-1])[:2], want[:2], rtol=1e-4)
    assert abs(float(tr.ex[-1][2])) < 1e-5 and np.linalg.norm(np.asarray(tr.state.v[-1])) < 1e-9


# --------------------------------------------------------------------------------------
# prioritized mixing (eq. 1)

LIM = 15.0


def _wrenches(n, seed):
    rng = np.random.default_rng(seed)
    f = rng.uniform(-5.0, 65.0, n)
    M = rng.normal(0.0, 1.0, (n, 3)) * np.array([1.5, 1.5, 0.1])
    return jnp.asarray(f), jnp.asarray(M)


@jax.jit
def _both(f, M):
    """(prioritized, clip) rotor commands and flags of a batch of wrenches (one compile)."""
    return jax.vmap(lambda a, b: (rotor_commands(a, b, P, LIM, None, "prioritized"), rotor_commands(a, b, P, LIM)))(
        f, M
    )


def _commands(f, M, mixer):
    return _both(f, M)[0 if mixer == "prioritized" else 1]


def test_prioritized_equals_clip_where_nothing_saturates():
    f, M = _wrenches(400, 0)
    fi = jax.vmap(lambda a, b: thrusts_from_wrench(a, b, P))(f, M)
    inside = np.asarray(jnp.all((fi >= 0) & (fi <= LIM), axis=1))
    assert 50 < inside.sum() < 350
    pc, sat_p = _commands(f, M, "prioritized")
    cc, sat_c = _commands(f, M, "clip")
    np.testing.assert_allclose(np.asarray(pc)[inside], np.asarray(fi)[inside], rtol=1e-13)  # eq. (1) itself
    np.testing.assert_array_equal(np.asarray(pc)[inside], np.asarray(cc)[inside])
    np.testing.assert_array_equal(np.asarray(sat_p), ~inside)
    np.testing.assert_array_equal(np.asarray(sat_c), ~inside)


def test_prioritized_keeps_the_moment_when_thrust_saturates():
    """Thrust above 4 f_max or below 0 (an inverted vehicle's command) with a feasible moment:
    every rotor within [0, f_max], M exact, f as close to the demand as the limits allow
    (some rotor at a limit); the per-rotor clip loses M there."""
    rng = np.random.default_rng(1)
    n = 300
    f = jnp.asarray(np.concatenate([rng.uniform(62.0, 120.0, n // 2), rng.uniform(-30.0, -1.0, n // 2)]))
    M = jnp.asarray(rng.uniform(-1, 1, (n, 3)) * np.array([1.5, 1.5, 0.15]))
    pc, sat = _commands(f, M, "prioritized")
    pc = np.asarray(pc)
    assert np.all(np.asarray(sat))
    assert np.all((pc >= 0) & (pc <= LIM))
    f2, M2 = jax.vmap(lambda x: wrench_from_thrusts(x, P))(jnp.asarray(pc))
    np.testing.assert_allclose(np.asarray(M2), np.asarray(M), rtol=0, atol=1e-12)
    high = np.asarray(f) > 0
    assert np.all(np.asarray(f2)[high] < np.asarray(f)[high]) and np.all(np.asarray(f2)[~high] > np.asarray(f)[~high])
    at_limit = np.isclose(pc, 0.0, atol=1e-12) | np.isclose(pc, LIM, atol=1e-12)
    assert np.all(at_limit.any(axis=1))  # the collective went as far as the limits allow
    cc, _ = _commands(f, M, "clip")
    _, Mc = jax.vmap(lambda x: wrench_from_thrusts(x, P))(cc)
    assert np.all(np.linalg.norm(np.asarray(Mc) - np.asarray(M), axis=1) > 1e-3)


def test_prioritized_order_roll_pitch_then_yaw():
    """Roll/pitch beyond the rotors' reach: scaled in one ratio (direction kept); yaw given up
    before roll/pitch; with f_min > 0 every rotor stays in [f_min, f_max]."""
    d = float(P.d)
    h = LIM / 2
    M = jnp.array([3 * h * 2 * d, -1.5 * h * 2 * d, 0.5])  # |b| = 3h, |a| = 1.5h: scale 1/3
    mix = jax.jit(lambda f, M, lo: wrench_from_thrusts(prioritized_thrusts(f, M, P, lo, LIM), P)[1])
    M2 = mix(jnp.float64(30.0), M, 0.0)
    np.testing.assert_allclose(np.asarray(M2[:2]), np.asarray(M[:2]) / 3, rtol=1e-12)
    # pair (2, 4) spans [0, f_max], pair (1, 3) half of it: yaw keeps what the pair means allow
    np.testing.assert_allclose(float(M2[2]), (h / 4) * 4 * float(P.c_tf), rtol=1e-12)
    M = jnp.array([3 * h * 2 * d, -3 * h * 2 * d, 0.5])  # both pairs span [0, f_max]: no room for yaw
    M2 = mix(jnp.float64(30.0), M, 0.0)
    np.testing.assert_allclose(np.asarray(M2[:2]), np.asarray(M[:2]) / 3, rtol=1e-12)
    assert abs(float(M2[2])) < 1e-12
    M = jnp.array([0.5 * h * 2 * d, 0.0, 5.0])  # roll feasible, yaw too large
    out = jax.jit(lambda f, M: prioritized_thrusts(f, M, P, 1.0, LIM))(jnp.float64(30.0), M)
    M2 = mix(jnp.float64(30.0), M, 1.0)
    assert np.all((np.asarray(out) >= 1.0 - 1e-12) & (np.asarray(out) <= LIM + 1e-12))
    np.testing.assert_allclose(float(M2[0]), float(M[0]), rtol=1e-12)
    assert 0 < float(M2[2]) < 5.0


def test_prioritized_gradient_is_finite_at_zero_moment():
    g = jax.jit(jax.grad(lambda f, M: jnp.sum(prioritized_thrusts(f, M, P, 0.0, jnp.inf) ** 2), argnums=(0, 1)))(
        jnp.float64(-3.0), jnp.zeros(3)
    )
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# --------------------------------------------------------------------------------------
# plant = model: today's results, bitwise; and the same jaxpr


@pytest.mark.parametrize("motor_limit", [None, 15.0])
def test_trivial_plant_traces_to_todays_step(motor_limit):
    s = gq.State.hover(x=(0.1, -0.2, 0.3), dtype=jnp.float64)
    step = gq.make_step(ATT, 1e-3, "rk4", motor_limit)
    n = jnp.int32(3)
    a = jax.make_jaxpr(lambda s, n, p, k: step(s, n, p, k))(s, n, P, K)
    b = jax.make_jaxpr(lambda s, n, p, k: step(s, n, p, k))(s, n, gq.Plant(nominal=P), K)
    assert str(a) == str(b)


@pytest.fixture(scope="module")
def tilted():
    R = gq.so3.exp(jnp.array([2.5, 0.4, -0.3]))  # far from hover: the clip acts
    return gq.State.hover(x=(0.3, -0.2, 0.1), R=R, dtype=jnp.float64)


@pytest.mark.parametrize("mixer_limit", [15.0, pytest.param(None, marks=pytest.mark.slow)])
def test_plant_equal_to_model_is_bitwise_today(tilted, mixer_limit):
    """An actual vehicle equal to the model (a separate copy, so the plant takes its own
    path through the mixer and eq. 1): today's trajectory, bitwise with the per-rotor clip
    (the same operations), to rounding without a limit (eq. 1 inverted and applied again)."""
    kw = dict(dt=2e-3, t_final=0.4, integrator="euler", motor_limit=mixer_limit)
    a = gq.simulate(tilted, ATT, P, K, **kw)
    c = gq.simulate(tilted, ATT, gq.Plant(nominal=P, actual=P.replace(m=P.m + 0.0)), K, **kw)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(c)):
        if mixer_limit is None:
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)
        else:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    if mixer_limit is not None:
        assert np.asarray(a.flags[-1]) & gq.FLAG_MOTOR_SATURATED


# --------------------------------------------------------------------------------------
# per-vehicle plants in a batch; seeded noise and gusts independent of chunking


def _noisy_plants(B, seed=7):
    idx = jnp.arange(B)
    bc = lambda a: jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (B,))  # noqa: E731
    nom = jax.tree_util.tree_map(bc, P)
    act = nom.replace(m=nom.m * (1.0 + 0.2 * jnp.sin(idx)))
    return gq.Plant(
        nominal=nom,
        actual=act,
        force=jnp.zeros((3, B)),
        gust=bc(jnp.array([1.0, 1.0, 0.5])),
        gust_time=bc(jnp.float64(0.5)),
        noise=bc(jnp.array([0.01, 0.02, 0.01, 0.05])),
        seed=sample_seed(seed, idx),
    )


def _batch_s0(B):
    ang = jnp.linspace(0.0, 1.0, B)
    R = jax.vmap(lambda a: gq.so3.exp(jnp.array([a, -0.5 * a, 0.2])), out_axes=-1)(ang)
    x = jnp.stack([0.1 * ang, -0.2 * ang, 0.05 + 0 * ang])
    return gq.State(x=x, v=jnp.zeros((3, B)), R=R, omega=jnp.zeros((3, B)))


def _take(tree, sl):
    return jax.tree_util.tree_map(lambda a: a[..., sl], tree)


def test_the_random_bits_do_not_depend_on_the_batch():
    """The integer hash behind the noise and gusts of vehicle i at step n, through the
    struct-of-arrays batching at two batch sizes and for one vehicle alone: bitwise equal."""
    from geoquad_jax._rollout import batched

    seeds = sample_seed(7, jnp.arange(70))
    fn = jax.jit(batched(lambda sd, n: _mix(sd, 2, n, jnp.arange(12, dtype=jnp.uint32)), (True, False), "soa", 0))
    a, b = np.asarray(fn(seeds, jnp.uint32(17))), np.asarray(fn(seeds[30:40], jnp.uint32(17)))
    np.testing.assert_array_equal(a[..., 30:40], b)
    np.testing.assert_array_equal(a[..., 33], np.asarray(_mix(seeds[33], 2, 17, jnp.arange(12, dtype=jnp.uint32))))
    assert np.all(a != np.asarray(fn(seeds, jnp.uint32(18))))  # a new draw every step
    assert len(np.unique(a)) == a.size


@pytest.mark.slow
def test_noise_and_gusts_are_functions_of_seed_and_step_only():
    """The sensor noise of vehicle i at step n and its gust at time t, through the library's
    batching (struct-of-arrays and vmap, two batch sizes) and for one vehicle alone: bitwise
    the same to rounding (the integer hash of (seed, n, component) bitwise: nothing depends on
    the batch; the float arithmetic after it may be fused differently)."""
    from geoquad_jax._plant import measured_state
    from geoquad_jax._rollout import batched

    def probe(s, n, pl):
        sm = measured_state(s, pl, n)
        return sm.x, sm.v, sm.omega, gust_force(pl, jnp.asarray(n, jnp.float64) * 1e-3)

    B = 70
    pl, s = _noisy_plants(B), _batch_s0(B)
    one = jax.jit(probe)
    for layout, sls in (("soa", (slice(0, B), slice(30, 40))),):
        fn = jax.jit(batched(probe, (True, False, True), layout, 0))
        for sl in sls:
            got = fn(_take(s, sl), jnp.int32(17), _take(pl, sl))
            for j in (0, 5):
                i = range(B)[sl][j]
                want = one(_take(s, i), jnp.int32(17), _take(pl, i))
                for a, b in zip(got, want):
                    np.testing.assert_allclose(np.asarray(a)[..., j], np.asarray(b), rtol=1e-14, atol=1e-15)
    h = jax.jit(batched(lambda sd: _mix(sd, 2, 17, 5), (True,), "soa", 0))
    np.testing.assert_array_equal(np.asarray(h(pl.seed))[30:40], np.asarray(h(pl.seed[30:40])))
    z0 = one(_take(s, 0), jnp.int32(17), _take(pl, 0))
    z1 = one(_take(s, 0), jnp.int32(18), _take(pl, 0))
    assert np.all(np.asarray(z0[0]) != np.asarray(z1[0]))  # a new draw every step


@pytest.mark.slow
def test_noisy_batch_does_not_depend_on_chunking_or_batch_size():
    B = 130
    s0, pl = _batch_s0(B), _noisy_plants(B)
    kw = dict(dt=2e-3, t_final=0.2, integrator="euler", params_batched=True)
    a = gq.simulate_batch(s0, HOVER, pl, K, chunk_size=64, **kw)
    b = gq.simulate_batch(s0, HOVER, pl, K, chunk_size=192, **kw)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)
    sl = slice(60, 70)  # the same vehicles alone (sample seeds by index, not by position)
    c = gq.simulate_batch(_take(s0, sl), HOVER, _take(pl, sl), K, chunk_size=64, **kw)
    for x, y in zip(jax.tree_util.tree_leaves(_take(a, sl)), jax.tree_util.tree_leaves(c)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)
    pl2 = pl.replace(seed=sample_seed(8, jnp.arange(B)))  # and the noise acted
    d = gq.simulate_batch(s0, HOVER, pl2, K, chunk_size=64, **kw)
    assert np.all(np.abs(np.asarray(d.state.x) - np.asarray(a.state.x)).max(axis=0) > 1e-8)


def test_gust_statistics_are_an_ornstein_uhlenbeck_spectrum():
    """Over seeds: mean 0, variance sigma^2 (random phases: exactly, in expectation) and the
    autocorrelation E[cos(u s / T)] of the truncated Cauchy u (exp(-s/T) untruncated)."""
    n, T, sig = 20000, 0.4, jnp.array([1.0, 2.0, 0.5])
    seeds = sample_seed(3, jnp.arange(n))

    def F(seed, t):
        pl = gq.Plant(nominal=P, gust=sig, gust_time=jnp.float64(T), seed=seed)
        return gust_force(pl, t)

    Fs = jax.jit(jax.vmap(jax.vmap(F, in_axes=(None, 0)), in_axes=(0, None)))(seeds, jnp.array([1.3, 1.3 + T]))
    Fs = np.asarray(Fs) / np.asarray(sig)  # (n, 2, 3), unit variance
    np.testing.assert_allclose(Fs.mean(axis=0), 0.0, atol=0.04)
    np.testing.assert_allclose(Fs.var(axis=0), 1.0, atol=0.05)
    umax = math.tan(math.pi * _GUST_Q / 2)
    u = np.linspace(-umax, umax, 400001)
    pdf = 1 / (1 + u**2)
    rho = np.trapezoid(np.cos(u) * pdf, u) / np.trapezoid(pdf, u)
    assert abs(rho - math.exp(-1)) < 0.05
    np.testing.assert_allclose((Fs[:, 0] * Fs[:, 1]).mean(axis=0), rho, atol=0.04)
    assert GUST_MODES >= 8


def test_standard_normal_moments():
    z = np.asarray(standard_normal(jnp.uint32(11), 2, jnp.arange(100000, dtype=jnp.uint32)))
    assert abs(z.mean()) < 0.015 and abs(z.std() - 1) < 0.01
    assert abs((z**4).mean() - 3) < 0.1  # Gaussian kurtosis


@pytest.mark.slow
def test_batched_plants_equal_single_vehicle_runs():
    """Per-vehicle plants (mismatch, gusts, noise) in a batch: each vehicle as simulate alone
    (no batching transformation), to rounding, for both layouts."""
    B = 6
    s0, pl = _batch_s0(B), _noisy_plants(B)
    kw = dict(dt=2e-3, t_final=0.2, integrator="euler")
    for layout in ("soa", "vmap"):
        a = gq.simulate_batch(s0, HOVER, pl, K, params_batched=True, layout=layout, **kw)
        for i in (0, 3, 5):
            one = gq.simulate(_take(s0, i), HOVER, _take(pl, i), K, **kw)
            np.testing.assert_allclose(np.asarray(one.state.x[-1]), np.asarray(a.state.x[:, i]), atol=1e-11)
            np.testing.assert_allclose(np.asarray(one.state.R[-1]), np.asarray(a.state.R[..., i]), atol=1e-11)


def test_plant_input_errors_name_the_field():
    with pytest.raises(ValueError, match="params.tau"):
        gq.simulate(gq.State.hover(), HOVER, gq.Plant(nominal=P, tau=jnp.float64(-1.0)), K, t_final=0.01)
    with pytest.raises(ValueError, match="params.seed"):
        gq.simulate(gq.State.hover(), HOVER, gq.Plant(nominal=P, noise=jnp.ones(4)), K, t_final=0.01)
    with pytest.raises(ValueError, match="mixer"):
        gq.Plant(nominal=P, mixer="best")


# --------------------------------------------------------------------------------------
# studies: the plant in the basin config, the options, the manifest


def test_basin_config_records_the_plant_and_keeps_todays_key():
    from geoquad_jax._plant import PlantSpec
    from geoquad_jax.basin import BasinConfig

    base = BasinConfig(n_samples=64)
    assert BasinConfig(n_samples=64, plant=PlantSpec()).plant is None  # the model itself: today's key
    assert BasinConfig(n_samples=64, plant=PlantSpec()).key() == base.key() and "plant" not in base.to_dict()
    spec = PlantSpec(mixer="prioritized", tau=0.02, mass_spread=0.2, force=(0.0, 0.0, 1.0), seed=3)
    cfg = BasinConfig(n_samples=64, motor_limit=15.0, plant=spec)
    d = cfg.to_dict()
    assert d["plant"]["tau"] == 0.02 and d["plant"]["mixer"] == "prioritized"
    back = BasinConfig.from_dict(d)
    assert back.plant == spec and back.key() == cfg.key()
    assert (
        BasinConfig(n_samples=64, motor_limit=15.0, plant=spec.__class__(**{**spec.to_dict(), "tau": 0.03})).key()
        != cfg.key()
    )
    from geoquad_jax.basin._decide import decision_rule

    assert not decision_rule(cfg).enabled and "plant" in decision_rule(cfg).reason


def test_sampled_mismatch_depends_on_the_index_only():
    from geoquad_jax._plant import PlantSpec

    spec = PlantSpec(mass_scale=1.1, mass_spread=0.2, inertia_spread=0.2, seed=5)
    idx = jnp.arange(2000)
    pl = jax.jit(jax.vmap(spec.build, in_axes=(None, 0)))(P, idx)
    sm = np.asarray(pl.actual.m) / float(P.m)
    sJ = np.asarray(pl.actual.J)[:, 0, 0] / float(P.J[0, 0])
    assert np.all((sm >= 1.1 * 0.8) & (sm <= 1.1 * 1.2)) and np.all((sJ >= 0.8) & (sJ <= 1.2))
    assert abs(sm.mean() - 1.1) < 0.01 and abs(np.corrcoef(sm, sJ)[0, 1]) < 0.1
    np.testing.assert_allclose(np.asarray(pl.actual.J)[:, 1, 1] / float(P.J[1, 1]), sJ, rtol=1e-12)
    one = spec.build(P, 1234)
    assert float(one.actual.m) == float(pl.actual.m[1234])
    assert pl.seed is None  # no random part: no seed carried


def test_plant_options_give_a_spec():
    import argparse

    from geoquad_jax._cli_options import add_plant_options, plant_from_args
    from geoquad_jax.cli import CLIError

    ap = argparse.ArgumentParser()
    add_plant_options(ap)
    assert plant_from_args(ap.parse_args([])) is None
    assert plant_from_args(ap.parse_args(["--mixer", "clip"])) is None  # = the model
    spec = plant_from_args(
        ap.parse_args(
            "--mixer prioritized --rotor-tau 0.02 --plant-mass 1.2 --plant-inertia-spread 0.2 "
            "--disturbance-force 1,0,-2 --gust 1,1,0.5 --gust-time 0.5 --sensor-noise 0.01,0.02,0.003,0.05 "
            "--plant-seed 9".split()
        )
    )
    assert (spec.mixer, spec.tau, spec.mass_scale, spec.inertia_spread, spec.force) == (
        "prioritized",
        0.02,
        1.2,
        0.2,
        (1.0, 0.0, -2.0),
    )
    assert spec.gust == (1.0, 1.0, 0.5) and spec.noise == (0.01, 0.02, 0.003, 0.05) and spec.seed == 9
    with pytest.raises(CLIError, match="--gust-time"):
        plant_from_args(ap.parse_args(["--gust", "1,1,1"]))
    with pytest.raises(CLIError, match="mass_spread"):
        plant_from_args(ap.parse_args(["--plant-mass-spread", "1.5"]))
    with pytest.raises(SystemExit):
        ap.parse_args(["--disturbance-force", "1,2"])


@pytest.mark.slow
def test_basin_resume_refuses_another_plant(tmp_path):
    from geoquad_jax._plant import PlantSpec
    from geoquad_jax.basin import BasinConfig, run_study

    spec = PlantSpec(mixer="prioritized", tau=0.02)
    cfg = BasinConfig(n_samples=64, t_final=0.1, dt=5e-3, integrator="euler", motor_limit=15.0, plant=spec)
    res = run_study(cfg, str(tmp_path), chunk_size=64, progress=False)
    assert res.n == 64
    other = cfg.replace(plant=PlantSpec(mixer="clip", tau=0.02))
    with pytest.raises(ValueError, match="plant"):
        run_study(other, str(tmp_path), resume=True, chunk_size=64, progress=False)
    again = run_study(cfg, str(tmp_path), resume=True, chunk_size=64, progress=False)
    assert again.n == 64


@pytest.mark.slow
def test_gradients_through_the_plant_match_finite_differences():
    """Reverse-mode gradients of a final position through the rotor lag (w.r.t. tau), the gust
    (w.r.t. its amplitude) and the actual mass, against float64 central differences."""
    s0 = gq.State.hover(R=gq.so3.exp(jnp.array([0.3, -0.2, 0.1])), dtype=jnp.float64)
    base = dict(nominal=P, seed=sample_seed(1, 0), gust_time=jnp.float64(0.3), force=jnp.zeros(3))

    def final_x(tau, amp, m):
        pl = gq.Plant(actual=P.replace(m=m), tau=tau, gust=amp * jnp.array([1.0, -1.0, 0.5]), **base)
        tr = gq.rollout(HOVER, s0, pl, K, gq._rollout.final_summary(), dt=5e-3, n_steps=120, integrator="rk4")
        return jnp.sum(tr.state.x * jnp.array([1.0, 2.0, 3.0])) + jnp.sum(tr.state.rotor)

    args = (jnp.float64(0.02), jnp.float64(2.0), P.m * 1.1)
    g = jax.jit(jax.grad(final_x, argnums=(0, 1, 2)))(*args)
    f = jax.jit(final_x)
    for i in range(3):
        h = 1e-6 * float(args[i])
        up = [a + h if j == i else a for j, a in enumerate(args)]
        dn = [a - h if j == i else a for j, a in enumerate(args)]
        fd = (float(f(*up)) - float(f(*dn))) / (2 * h)
        assert abs(float(g[i]) - fd) <= 1e-5 * max(1.0, abs(fd)), (i, float(g[i]), fd)
