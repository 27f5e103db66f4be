"""gq.rollout, the one time loop: the Summary protocol against simulate's trajectory, the
non-finite freeze policy, stop(), remat, single vehicle vs batch (soa, vmap), and that new
values never recompile (compile_count)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _shared import HOVER, HOVER_DT, HOVER_STEPS

import geoquad_jax as gq
from geoquad_jax import so3
from geoquad_jax._parallel import compile_count

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
S_TILT = gq.State(
    x=jnp.zeros(3), v=jnp.asarray([0.2, 0.0, 0.0]), R=so3.exp(jnp.asarray([0.9, -0.4, 0.2])), omega=jnp.zeros(3)
)
DT, N = HOVER_DT, HOVER_STEPS  # 1 s: the compiled simulate is shared with other files (tests/_shared.py)


def _leaves_close(a, b, rtol, atol=0.0):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def ex2_summary(dt, stop_at=None):
    """Counts the steps and integrates ||e_x||^2 (left Riemann sum); records (n, e_x, x).
    ``stop_at``: stop() once the count reaches it (may be traced; none: no stop())."""

    def init(s0):
        return jnp.zeros((), jnp.int32), jnp.zeros((), s0.x.dtype)

    def update(ss, info):
        c, acc = ss
        return c + 1, acc + dt * jnp.sum(info.out.ex**2)

    def finalize(ss, fin, recs):
        c, acc = ss
        return dict(
            count=c, ie2=acc, n_final=fin.n, x_final=fin.state.x, s_final=fin.state, flags=fin.out.flags, recs=recs
        )

    return gq.Summary(
        init=init,
        update=update,
        finalize=finalize,
        record=lambda info: (info.n, info.out.ex, info.state.x),
        stop=None if stop_at is None else (lambda ss: ss[0] >= stop_at),
    )


@pytest.fixture(scope="module")
def hover_traj():
    return gq.simulate(S_TILT, HOVER, P, K, dt=DT, t_final=N * DT)


# one compiled rollout (checks at every step, the default) for the protocol and the stop() tests:
# the step count at which stop() turns true is an argument (N + 1: never, the count ends at N)
RUN_STOP_AT = jax.jit(lambda s, p, k, stop_at: gq.rollout(HOVER, s, p, k, ex2_summary(DT, stop_at), dt=DT, n_steps=N))


def test_summary_protocol_equals_the_trajectory(hover_traj):
    tr = hover_traj
    res = RUN_STOP_AT(S_TILT, P, K, N + 1)
    assert int(res["count"]) == N and int(res["n_final"]) == N
    ex = np.asarray(tr.ex)
    want = DT * np.sum(ex[:-1] ** 2)
    assert want > 1e-3  # a non-trivial integrand
    np.testing.assert_allclose(float(res["ie2"]), want, rtol=1e-12)
    np.testing.assert_allclose(res["x_final"], tr.state.x[-1], rtol=0, atol=1e-12)
    n, rex, rx = res["recs"]
    np.testing.assert_array_equal(np.asarray(n), np.arange(N))
    np.testing.assert_allclose(rex, ex[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(rx, tr.state.x[:-1], rtol=0, atol=1e-12)
    # save_every: records every 8th sample, the summary still sees every step
    run8 = jax.jit(lambda s: gq.rollout(HOVER, s, P, K, ex2_summary(DT), dt=DT, n_steps=N, save_every=8))
    res8 = run8(S_TILT)
    assert int(res8["count"]) == N
    np.testing.assert_allclose(float(res8["ie2"]), want, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(res8["recs"][0]), np.arange(0, N, 8))
    np.testing.assert_allclose(res8["recs"][1], ex[:-1:8], rtol=0, atol=1e-12)


def test_nonfinite_freeze_policy():
    """float32, Omega(0) = 100 rad/s and dt = 0.05 s: RK4 overflows within a few steps.  With checks
    at every step (check_every=1): every sample stays finite, the state is frozen at the last
    finite value, FLAG_NONFINITE is set from the sample after the failing step on, info.finite
    names the failing step, and a summary never sees a non-finite state.  One compiled rollout
    (simulate is this loop with a recording summary; blocks of K > 1 steps: tests/test_blocks.py)."""
    p32 = gq.QuadParams.paper(jnp.float32)
    k32 = gq.Gains.paper(p32, dtype=jnp.float32)
    s0 = gq.State.hover(dtype=jnp.float32).replace(omega=jnp.asarray([100.0, -100.0, 50.0], jnp.float32))
    dt, n = 0.05, 40
    summ = gq.Summary(
        init=lambda s0: jnp.zeros((), jnp.float32),
        update=lambda ss, info: jnp.maximum(ss, jnp.max(jnp.abs(info.state.omega))),
        finalize=lambda ss, fin, recs: (ss, fin.state, fin.out.flags, recs),
        record=lambda info: (info.finite, info.state, info.out.flags),
    )
    mx, s_end, flag_end, (fin, states, flags) = jax.jit(
        lambda s: gq.rollout(HOVER, s, p32, k32, summ, dt=dt, n_steps=n, check_every=1)
    )(s0)
    # samples 0..n: the recorded ones and the final one
    states = jax.tree_util.tree_map(lambda a, e: np.concatenate([np.asarray(a), np.asarray(e)[None]]), states, s_end)
    flags = np.concatenate([np.asarray(flags), np.asarray(flag_end)[None]])
    assert np.isfinite(float(mx))  # the summary saw finite states only
    assert all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves(states))
    bad = (flags & gq.FLAG_NONFINITE) != 0
    assert bad.any() and bad[-1]
    k = int(np.argmax(bad))
    assert 1 <= k < n
    assert not bad[:k].any() and bad[k:].all()  # from the sample after the failing step on
    for a in jax.tree_util.tree_leaves(states):
        assert np.array_equal(a[k:], np.broadcast_to(a[k - 1], a[k:].shape))  # held, bit for bit
    # the step from sample k - 1 is the one that failed; every step before it gave a finite state
    fin = np.asarray(fin)
    assert fin[: k - 1].all() and not fin[k - 1 :].any()


def test_stop_freezes_the_sample(hover_traj):
    """With checks at every step, a summary's stop() freezes the state from the next step on
    (without FLAG_NONFINITE)."""
    tr = hover_traj
    res = RUN_STOP_AT(S_TILT, P, K, 10)
    count, sN, flags, xs = res["count"], res["s_final"], res["flags"], res["recs"][2]
    assert int(count) == N  # the summary keeps being updated
    x = np.asarray(tr.state.x)
    # stop() turns true after the update of step 9: the state is held at sample 9 from then on
    np.testing.assert_allclose(np.asarray(xs)[:10], x[:10], rtol=0, atol=1e-12)
    assert np.array_equal(np.asarray(xs)[10:], np.broadcast_to(np.asarray(xs)[9], (N - 10, 3)))
    _leaves_close(sN, jax.tree_util.tree_map(lambda a: a[9], tr.state), rtol=0, atol=1e-12)
    assert not int(flags) & gq.FLAG_NONFINITE
    assert not np.allclose(x[9], x[-1])  # the unfrozen run moved on


# attitude mode with the waypoint thrust: every gain matters, and its reverse pass compiles fast
ATT_WP = gq.Segment(
    0.0,
    gq.AttitudeCommand(Rd=lambda t: so3.exp(jnp.stack([0.3 * t, 0.2 + 0.0 * t, -0.1 * t]))),
    gq.AttitudeControl(thrust=gq.AttitudeThrust("waypoint", waypoint=(0.5, -0.5, -1.0))),
)


def _loss_fn(remat):
    def loss(kvec, s0):
        k = gq.Gains(kx=kvec[0], kv=kvec[1], kR=kvec[2], kOmega=kvec[3])
        summ = gq.Summary(
            init=lambda s: jnp.zeros((), s.x.dtype),
            update=lambda a, info: a + DT * (jnp.sum(info.out.ex**2) + info.out.Psi),
            finalize=lambda a, fin, recs: a,
        )
        return gq.rollout(ATT_WP, s0, P, k, summ, dt=DT, n_steps=100, remat=remat)

    return jax.jit(jax.value_and_grad(loss))


@pytest.mark.slow
def test_remat_gives_the_same_value_and_gradient():
    k0 = jnp.asarray([16 * 4.34, 5.6 * 4.34, 8.81, 2.54])
    v0, g0 = _loss_fn(False)(k0, S_TILT)
    v1, g1 = _loss_fn(True)(k0, S_TILT)
    assert float(v0) > 0 and np.all(np.abs(np.asarray(g0)) > 0)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-10)


def _circle(t, prm):
    r = prm["r"]
    return r * jnp.stack([jnp.cos(2.0 * t) - 1.0, jnp.sin(2.0 * t), 0.0 * t])


@pytest.mark.slow
def test_single_vehicle_equals_batch_soa_and_vmap():
    """The single-vehicle rollout vs Batch(layout="soa" | "vmap") with batched states, command
    params (Batch.maneuver), params and gains: float64, 1e-10."""
    B = 3
    rng = np.random.default_rng(4)
    man = gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=_circle, params={"r": jnp.asarray(1.0)}))])
    r = jnp.asarray([0.5, 1.0, 2.0])
    manB = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(man), [r])
    s0 = gq.State(
        x=jnp.asarray(rng.normal(size=(3, B)) * 0.3),
        v=jnp.asarray(rng.normal(size=(3, B))),
        R=jnp.stack([so3.exp(jnp.asarray(rng.normal(size=3))) for _ in range(B)], -1),
        omega=jnp.asarray(rng.normal(size=(3, B))),
    )
    pB = gq.QuadParams(
        m=jnp.asarray([4.34, 3.0, 5.0]),
        J=jnp.stack([P.J, 0.8 * P.J, 1.2 * P.J], -1),
        d=jnp.asarray(np.full(B, 0.315)),
        c_tf=jnp.asarray(np.full(B, 8.004e-3)),
        g=jnp.asarray(np.full(B, 9.81)),
    )
    kB = gq.Gains(
        kx=jnp.asarray(rng.uniform(20, 80, (3, B))),
        kv=jnp.asarray(rng.uniform(10, 30, B)),
        kR=jnp.asarray(rng.uniform(5, 10, B)),
        kOmega=jnp.asarray(rng.uniform(1, 3, B)),
    )
    summ = ex2_summary(DT)
    n = 60
    eu = "euler"  # the batching identity does not depend on the integrator; Euler compiles fastest

    single = jax.jit(lambda m, s, p, k: gq.rollout(m, s, p, k, summ, dt=DT, n_steps=n, integrator=eu))
    i_th = lambda t, i: jax.tree_util.tree_map(lambda a: a[..., i], t)  # noqa: E731
    want = [single(i_th(manB, i), i_th(s0, i), i_th(pB, i), i_th(kB, i)) for i in range(B)]
    assert len({round(float(w["ie2"]), 6) for w in want}) == B  # three different vehicles
    for layout in ("soa", "vmap"):
        batch = gq.Batch(layout=layout, maneuver=True, params=True, gains=True)
        got = jax.jit(lambda m, s, p, k: gq.rollout(m, s, p, k, summ, dt=DT, n_steps=n, integrator=eu, batch=batch))(
            manB, s0, pB, kB
        )
        assert got["recs"][1].shape == (n, 3, B)  # time first, batch last
        for i in range(B):
            _leaves_close(i_th(got, i), want[i], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="layout"):
        gq.Batch(layout="aos")
    with pytest.raises(ValueError, match="min_fanout"):
        gq.Batch(min_fanout=-1)


@pytest.mark.slow
def test_new_values_do_not_recompile(hover_traj):
    """simulate and simulate_batch: new states, gains and params reuse the executables;
    a new horizon (a static argument) compiles (so the counter does see compiles)."""
    p1 = dataclasses.replace(P, m=jnp.asarray(5.0, jnp.float64), J=P.J * 1.1)
    k1 = dataclasses.replace(K, kR=jnp.asarray(9.5, jnp.float64))
    s1 = S_TILT.replace(x=S_TILT.x + 1.0, omega=jnp.asarray([0.3, -0.2, 0.1]))
    B = 4
    sb = jax.tree_util.tree_map(lambda a: jnp.stack([a] * B, -1), S_TILT)
    sb1 = jax.tree_util.tree_map(lambda a: jnp.stack([a * (1 + 0.1 * i) for i in range(B)], -1), s1)
    sb1 = sb1.replace(R=jnp.stack([so3.exp(jnp.asarray([0.1 * i, 0.2, -0.3])) for i in range(B)], -1))
    fb = gq.simulate_batch(sb, HOVER, P, K, dt=DT, t_final=N * DT)
    n0 = compile_count()
    tr1 = gq.simulate(s1, HOVER, p1, k1, dt=DT, t_final=N * DT)
    fb1 = gq.simulate_batch(sb1, HOVER, p1, k1, dt=DT, t_final=N * DT)
    assert compile_count() == n0
    # the new values were used
    assert not np.allclose(np.asarray(tr1.state.x[-1]), np.asarray(hover_traj.state.x[-1]))
    np.testing.assert_allclose(fb.state.x[:, 0], hover_traj.state.x[-1], rtol=0, atol=1e-10)
    one = gq.simulate(jax.tree_util.tree_map(lambda a: a[..., 2], sb1), HOVER, p1, k1, dt=DT, t_final=N * DT)
    np.testing.assert_allclose(fb1.state.x[:, 2], one.state.x[-1], rtol=0, atol=1e-10)
    gq.simulate(s1, HOVER, p1, k1, dt=DT, t_final=(N + 1) * DT)
    assert compile_count() > n0


@pytest.mark.slow  # two compiles of one rollout, compared by XLA's cost analysis
def test_closed_over_params_run_as_fast_as_arguments():
    """A jit that closes over the params and gains (constants of the traced program) compiles the
    struct-of-arrays rollout to the program it compiles when they are arguments: the rollout
    passes them through an optimization barrier, so XLA never folds them into the loop (folded,
    the CPU code ran about a thousand times slower, and its compiled FLOP count was larger: 5 % in
    this case, 26 % with the basin summary; XLA's cost analysis is the proxy asserted here, wall
    times live in benchmarks/NOTES.md section 10)."""
    from geoquad_jax._rollout import Batch

    B, n = 8, 20
    rng = np.random.default_rng(3)
    R = np.stack([np.asarray(so3.exp(jnp.asarray(w))) for w in rng.normal(size=(B, 3))], axis=-1)
    s0 = gq.State(x=jnp.zeros((3, B)), v=jnp.zeros((3, B)), R=jnp.asarray(R), omega=jnp.zeros((3, B)))
    summ = gq.Summary(
        init=lambda s: jnp.zeros((), s.x.dtype),
        update=lambda a, i: a + jnp.sum(i.out.ex**2),
        finalize=lambda a, f, r: a,
    )

    def go(s, p, k):
        return gq.rollout(HOVER, s, p, k, summ, dt=DT, n_steps=n, integrator="euler", batch=Batch(layout="soa"))

    def flops(compiled):
        c = compiled.cost_analysis()
        return (c[0] if isinstance(c, list) else c)["flops"]

    args = jax.jit(go).lower(s0, P, K).compile()
    const = jax.jit(lambda s: go(s, P, K)).lower(s0).compile()
    assert flops(const) == flops(args)
    np.testing.assert_array_equal(np.asarray(const(s0)), np.asarray(args(s0, P, K)))
