"""Checks per block (geoquad_jax/_rollout.py, "Checks per block"): the block length, the
boundary (finiteness, SO(3) drift, stop, the summary state set back), a NaN in the middle of
a block (the state held at the last finite block boundary, finite, flagged; a finite sample
never flagged and bit for bit the same as with checks at every step), save_every with
blocks, and (slow) simulate_batch and a basin study against check_every=1."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import _parallel, so3
from geoquad_jax._rollout import MAX_CHECK_EVERY, _single_pieces, check_block, trajectory_summary

P32 = gq.QuadParams.paper(jnp.float32)
K32 = gq.Gains.paper(P32, dtype=jnp.float32)
DT, N = 0.02, 40
# bit for bit between the per-step and the block programs: under the compiler options users get
# (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("users_fusion_emitters")

HOVER = gq.maneuvers.hover((0.5, -0.5, -1.0))


def _xd(t, prm):
    """Hover at (0.5, -0.5, -1), the command turning NaN after t = prm["tb"] (a NaN injected at a known step)."""
    return jnp.stack([0.5 + 0.0 * t, -0.5 + 0.0 * t, -1.0 + jnp.where(t > prm["tb"], jnp.nan, 0.0)])


_MAN = gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=_xd, params={"tb": jnp.asarray(0.0)}))])
# vehicle 0: never; vehicle 1: from t = 0.28 (step 14) on
MAN = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(_MAN), [jnp.asarray([1e9, 0.27], jnp.float32)])


def _leaves(t):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(t)]


def test_check_block_choice_and_validation():
    assert MAX_CHECK_EVERY == 16
    assert check_block(1000) == 1 and check_block(1000, save_every=8) == 1  # the default: every step
    auto = lambda n, se=1: check_block(n, save_every=se, check_every="auto")  # noqa: E731
    assert auto(1000) == 10 and auto(4096) == 16 and auto(500) == 10
    assert auto(997) == 1  # a prime horizon: checks at every step
    assert auto(1000, 8) == 8  # a multiple of save_every ...
    assert auto(1000, 100) == 10  # ... or a divisor of it
    assert auto(40, 20) == 10
    assert check_block(12, check_every=12) == 12
    for bad in (0, 7, 2.0, True, 5):
        with pytest.raises(ValueError, match="check_every"):
            check_block(40, save_every=4, check_every=bad)


def _states(dtype):
    """Two tilted vehicles, batch last."""
    R = jnp.stack([so3.exp(jnp.asarray([0.5, -0.3, 0.1])), so3.exp(jnp.asarray([-0.2, 0.4, 0.0]))], -1)
    omega = jnp.asarray([[0.2, -0.3], [0.0, 0.1], [-0.1, 0.2]], dtype)
    z = jnp.zeros((3, 2), dtype)
    return gq.State(x=z, v=z, R=R.astype(dtype), omega=omega)


def _summary():
    """The trajectory plus max ||Omega|| over the updates (a summary that guards nothing)."""
    tr = trajectory_summary()
    return gq.Summary(
        init=lambda s0: jnp.zeros((), s0.x.dtype),
        update=lambda a, info: jnp.maximum(a, jnp.sqrt(jnp.sum(info.state.omega**2))),
        finalize=lambda a, fin, recs: (a, tr.finalize((), fin, recs)),
        record=tr.record,
    )


@functools.cache
def _run(check_every, save_every=1):
    # the library's compiler options (as simulate, simulate_batch and the basin study use):
    # they keep the block boundary's materialization, so a finite sample's values do not depend on K
    f = jax.jit(
        lambda s: gq.rollout(
            MAN,
            s,
            P32,
            K32,
            _summary(),
            dt=DT,
            n_steps=N,
            save_every=save_every,
            check_every=check_every,
            integrator="euler",
            batch=gq.Batch(layout="vmap", maneuver=True),
        ),
        compiler_options=_parallel.COMPILER_OPTIONS,
    )
    mx, (n, states, modes, segs, outs) = f(_states(jnp.float32))
    return np.asarray(mx), np.asarray(n), states, outs


def _per_step_failure():
    """(j, K): per-step checks hold vehicle 1 at sample j (the step from there fails), and a block
    length K that puts that step in the middle of a block."""
    _, _, states, outs = _run(1)
    bad = (np.asarray(outs.flags[:, 1]) & gq.FLAG_NONFINITE) != 0
    x = np.asarray(states.x[:, :, 1])
    j = int(np.argmax(np.all(x == x[-1], axis=1)))  # held from sample j on
    assert bad[-1] and not bad[:j].any() and j == 14
    K = next(K for K in (8, 5, 4) if j % K)
    return j, K


@pytest.mark.slow
def test_nan_in_the_middle_of_a_block():
    j, K = _per_step_failure()
    b0 = j // K * K  # the last block boundary before the failing step
    assert b0 < j  # the failure is inside the block
    mx1, n1, s1, o1 = _run(1)
    mxK, nK, sK, oK = _run(K)
    np.testing.assert_array_equal(nK, np.arange(N + 1)[:, None] * np.ones(2, int))
    # everything saved is finite, the summary's result too (its non-finite state was set back)
    assert all(np.all(np.isfinite(a)) for a in _leaves(sK)) and np.all(np.isfinite(mxK))
    # the failing block's saved control outputs too (later samples recompute the control at the held
    # state, from vehicle 1's NaN command: non-finite there, as with per-step checks)
    assert all(np.all(np.isfinite(a[: b0 + K, ..., 1])) for a in _leaves(oK))
    flK = (np.asarray(oK.flags) & gq.FLAG_NONFINITE) != 0
    # the finite vehicle: never flagged, every value bit for bit the one of per-step checks
    assert not flK[:, 0].any()
    for a, b in zip(_leaves((s1, o1)), _leaves((sK, oK))):
        np.testing.assert_array_equal(a[..., 0], b[..., 0])
    assert mx1[0] == mxK[0]
    # the failing vehicle: identical up to the block start, held there (bit for bit) from then on,
    # flagged from the sample after the block start on
    np.testing.assert_array_equal(flK[:, 1], np.arange(N + 1) > b0)
    for a, b in zip(_leaves(s1), _leaves(sK)):
        np.testing.assert_array_equal(a[: b0 + 1, ..., 1], b[: b0 + 1, ..., 1])
        np.testing.assert_array_equal(b[b0:, ..., 1], np.broadcast_to(b[b0, ..., 1], b[b0:, ..., 1].shape))
    # per-step checks hold it later, at its last finite state j (a different state)
    assert not np.array_equal(np.asarray(s1.x[j, :, 1]), np.asarray(sK.x[b0, :, 1]))
    # the saved control output after the block start repeats the block-start one (plus the flag)
    f = np.asarray(oK.f[:, 1])
    np.testing.assert_array_equal(f[b0 + 1 : b0 + K], np.broadcast_to(f[b0], (K - 1,)))


@pytest.mark.slow
def test_save_every_with_blocks():
    """Records every 4th sample of blocks of 8 are the every-4th samples of the full record,
    also for the vehicle that fails in the middle of a block."""
    _, K = _per_step_failure()
    se = 4 if K % 4 == 0 else 5
    _, nK, sK, oK = _run(K)
    _, nS, sS, oS = _run(K, se)
    np.testing.assert_array_equal(nS[:-1, 0], np.arange(0, N, se))
    for a, b in zip(_leaves((sK, oK)), _leaves((sS, oS))):
        np.testing.assert_array_equal(a[:-1:se], b[:-1])
        np.testing.assert_array_equal(a[-1], b[-1])


@pytest.mark.slow
def test_save_every_a_multiple_of_the_block():
    """save_every 20 with blocks of 10 (one saved sample per two blocks): the finite vehicle's
    records are those of per-step checks, the failing one's the state held at its block start."""
    j, _ = _per_step_failure()
    _, _, s1, o1 = _run(1)
    _, nG, sG, oG = _run(10, 20)
    np.testing.assert_array_equal(nG[:, 0], [0, 20, 40])
    for a, b in zip(_leaves((s1, o1)), _leaves((sG, oG))):
        np.testing.assert_array_equal(a[::20, ..., 0], b[..., 0])
    b0 = j // 10 * 10
    for a, b in zip(_leaves(s1), _leaves(sG)):  # vehicle 1 held at its block start b0 = 10
        np.testing.assert_array_equal(b[1:, ..., 1], np.broadcast_to(a[b0, ..., 1], b[1:, ..., 1].shape))
    assert np.all(np.asarray(oG.flags[1:, 1]) & gq.FLAG_NONFINITE)


def test_boundary_checks():
    """The boundary alone: a drifted R is flagged (not frozen); a non-finite state is frozen at the
    block start; stop freezes; a non-finite summary state is set back; a held sample stays held."""
    summ = gq.Summary(
        init=lambda s0: jnp.zeros(()),
        update=lambda a, info: a,
        finalize=lambda a, fin, recs: a,
        stop=lambda a: a > 1.0,
    )
    _, boundary, *_ = _single_pieces(summ, 1e-3, 10, "rk4", None)
    s0b = gq.State.hover()
    moved = s0b.replace(x=jnp.asarray([1.0, 2.0, 3.0]))
    z = jnp.asarray(0, jnp.int32)
    f, t = jnp.asarray(False), jnp.asarray(True)

    s, fl, ss, frozen, fix, nonfin = boundary(s0b, moved.replace(R=1.01 * moved.R), z, 0.0, 0.5, f)
    assert int(fl) == gq.FLAG_R_NOT_ROTATION and not bool(frozen) and float(ss) == 0.5
    np.testing.assert_array_equal(s.x, moved.x)
    s, fl, ss, frozen, fix, nonfin = boundary(s0b, moved.replace(v=jnp.asarray([0.0, jnp.nan, 0.0])), z, 0.0, 0.5, f)
    assert int(fl) == gq.FLAG_NONFINITE and bool(frozen) and bool(fix) and bool(nonfin)
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(s), _leaves(s0b)))
    s, fl, ss, frozen, fix, nonfin = boundary(s0b, moved, z, 0.0, 2.0, f)  # stop
    assert int(fl) == 0 and bool(frozen) and bool(fix) and not bool(nonfin) and float(ss) == 2.0
    np.testing.assert_array_equal(s.x, s0b.x)
    s, fl, ss, frozen, fix, nonfin = boundary(s0b, moved, z, 0.25, jnp.nan, f)  # summary set back
    assert float(ss) == 0.25 and not bool(frozen)
    s, fl, ss, frozen, fix, nonfin = boundary(s0b, s0b, z, 0.0, 0.0, t)  # held before: stays held
    assert bool(frozen) and not bool(fix)


# --------------------------------------------------------------------------------------
# slow: the batched engines against checks at every step


@pytest.mark.slow
def test_simulate_batch_blocks_equal_per_step_checks():
    """float64, struct-of-arrays: finite vehicles bit for bit the same with the default blocks as
    with check_every=1 (trajectory every 5th sample and final outputs; the flags but a drift of R
    that lasted less than a block); the overflowing ones flagged, finite."""
    B = 64
    rng = np.random.default_rng(3)
    R = jnp.stack([so3.exp(jnp.asarray(rng.normal(size=3))) for _ in range(B)], -1)
    omega = rng.normal(size=(3, B)) * 2.0
    omega[:, ::8] = rng.normal(size=(3, B // 8)) * 2e3  # every 8th: overflows within the horizon
    s0 = gq.State(x=jnp.asarray(rng.normal(size=(3, B))), v=jnp.zeros((3, B)), R=R, omega=jnp.asarray(omega))
    p, k = gq.QuadParams.paper(), gq.Gains.paper(gq.QuadParams.paper())
    kw = dict(dt=0.01, t_final=0.8, outputs="trajectory", save_every=5)
    assert check_block(80, 5, "auto") == 10
    t1 = gq.simulate_batch(s0, HOVER, p, k, check_every=1, **kw)
    tK = gq.simulate_batch(s0, HOVER, p, k, check_every="auto", **kw)
    bad = (np.asarray(t1.flags[-1]) & gq.FLAG_NONFINITE) != 0
    assert bad[::8].all() and not bad[1::8].any()
    assert np.array_equal(bad, (np.asarray(tK.flags[-1]) & gq.FLAG_NONFINITE) != 0)
    assert all(np.all(np.isfinite(a)) for a in _leaves(tK))

    def same(x, y):  # every value of the finite vehicles; flags but a transient drift of R
        px, py = jax.tree_util.tree_flatten_with_path(x)[0], jax.tree_util.tree_flatten_with_path(y)[0]
        for (path, a), (_, b) in zip(px, py):
            if "flags" not in jax.tree_util.keystr(path):
                np.testing.assert_array_equal(np.asarray(a)[..., ~bad], np.asarray(b)[..., ~bad])
        fa, fb = np.asarray(x.out.flags)[..., ~bad], np.asarray(y.out.flags)[..., ~bad]
        drift = gq.FLAG_R_NOT_ROTATION
        np.testing.assert_array_equal(fa & ~drift, fb & ~drift)
        assert not np.any(fb & ~fa)  # blocks check a subset of the steps: never a flag more
        return fa, fb

    fa, fb = same(t1, tK)
    # (a drift of R above 1e-3 that the next steps' projections repair, seen between block ends only
    # by per-step checks: this batch has such vehicles, with HEADING_NEAR_DEGENERATE transients)
    assert np.any(fa[-1] & gq.FLAG_R_NOT_ROTATION & ~fb[-1]) or np.array_equal(fa, fb)
    f1 = gq.simulate_batch(s0, HOVER, p, k, dt=0.01, t_final=0.8, check_every=1)
    fK = gq.simulate_batch(s0, HOVER, p, k, dt=0.01, t_final=0.8)
    same(f1, fK)
    np.testing.assert_array_equal(np.asarray(fK.state.x)[:, ~bad], np.asarray(tK.state.x[-1])[:, ~bad])


@pytest.mark.slow
def test_basin_study_blocks_equal_per_step_checks():
    """A small position-mode basin study (float64) through its summary: every sample's class is
    the same with blocks as with check_every=1; last_bad, the maxima, stop_step and the flags are
    identical for every sample, and the final errors for the samples that never froze."""
    from geoquad_jax import basin
    from geoquad_jax.basin import _study

    # x_div = 1.2 m with starts up to 1 m off: some samples overshoot past it in mid-horizon (diverged)
    cfg = basin.BasinConfig(
        mode="position",
        n_samples=96,
        t_final=0.8,
        dt=5e-3,
        omega_max=10.0,
        x_radius=1.0,
        x_div=1.2,
        x_tol=0.3,
        v_tol=0.5,
        psi_tol=1e-2,
        omega_tol=0.5,
        dtype="float64",
    )
    ic = basin.sample_initial_conditions(cfg)
    s0 = jax.tree_util.tree_map(lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1), ic.state)
    p, k = _study.cast_params(cfg)
    summ = _study.basin_summary(cfg)
    kw = dict(dt=cfg.dt, n_steps=cfg.n_steps, batch=gq.Batch())
    assert check_block(cfg.n_steps, check_every="auto") == 16

    def run(ce):
        f = jax.jit(
            lambda s: gq.rollout(cfg.command, s, p, k, summ, check_every=ce, **kw),
            compiler_options=_parallel.COMPILER_OPTIONS,
        )
        return f(s0)

    (a1, e1), (aK, eK) = run(1), run("auto")
    c1, cK = _study.classify(a1, cfg.n_steps), _study.classify(aK, cfg.n_steps)
    np.testing.assert_array_equal(c1, cK)
    assert _study.DIVERGED in set(c1.tolist()) and len(set(c1.tolist())) >= 2
    stop = np.asarray(a1.stop_step)
    assert np.any((stop > 0) & (stop % 16 != 0))  # a divergence in the middle of a block
    for name in ("last_bad", "max_psi", "max_eomega", "max_ex", "max_ev", "stop_step", "flags", "diverged"):
        np.testing.assert_array_equal(np.asarray(getattr(a1, name)), np.asarray(getattr(aK, name)), err_msg=name)
    live = ~np.asarray(a1.frozen)
    for a, b in zip(_leaves(e1), _leaves(eK)):
        np.testing.assert_array_equal(a[..., live], b[..., live])
