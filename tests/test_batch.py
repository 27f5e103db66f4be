"""simulate_batch (the struct-of-arrays batched entry point) against jax.vmap(simulate), in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import _batch
from geoquad_jax._batch import BatchFinal, simulate_batch, soa_vmap

DT = 1e-3


def _three_mode_maneuver():
    """Velocity -> attitude -> position inside 24 steps, so every mode and both switches run."""
    vd = lambda t: jnp.stack([0.5 + t, 0.3 * jnp.sin(3 * t), -0.2 + 0.0 * t])  # noqa: E731
    Rd = lambda t: gq.so3.exp(jnp.stack([0.4 * t, 0.2 + 0.0 * t, -0.3 * t]))  # noqa: E731
    xd = lambda t: jnp.stack([jnp.cos(t), jnp.sin(2 * t), -1.0 + 0.1 * t])  # noqa: E731
    return gq.Maneuver(
        [
            gq.Segment(0.0, gq.VelocityCommand(vd=vd)),
            gq.Segment(0.008, gq.AttitudeCommand(Rd=Rd, thrust="eq15", x3d=-0.5)),
            gq.Segment(0.016, gq.PositionCommand(xd=xd, b1d=(0.0, 1.0, 0.0))),
        ]
    )


def _states(B, seed):
    rng = np.random.default_rng(seed)
    R = jnp.stack([gq.so3.exp(jnp.asarray(rng.normal(size=3))) for _ in range(B)], axis=-1)
    return gq.State(
        x=jnp.asarray(rng.normal(size=(3, B))),
        v=jnp.asarray(rng.normal(size=(3, B))),
        R=R,
        omega=jnp.asarray(rng.normal(size=(3, B))),
    )


def _max_diff(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    out = 0.0
    for x, y in zip(la, lb):
        assert jnp.shape(x) == jnp.shape(y)
        out = max(out, float(jnp.max(jnp.abs(jnp.asarray(x, float) - jnp.asarray(y, float)))))
    return out


def _per_vehicle(B, seed):
    """Per-vehicle params and gains, batch last (kx as a diagonal gain, shape (3, B))."""
    r = np.random.default_rng(seed)
    J = np.stack([np.diag(r.uniform(0.05, 0.15, 3)) for _ in range(B)], -1)
    p = gq.QuadParams(m=jnp.asarray(r.uniform(1, 5, B)), J=jnp.asarray(J), d=jnp.full((B,), 0.3),
                      c_tf=jnp.full((B,), 0.008), g=jnp.full((B,), 9.81))
    k = gq.Gains(kx=jnp.asarray(r.uniform(5, 80, (3, B))), kv=jnp.asarray(r.uniform(2, 25, B)),
                 kR=jnp.asarray(r.uniform(1, 9, B)), kOmega=jnp.asarray(r.uniform(0.5, 3, B)))
    return p, k


@pytest.fixture(scope="module")
def setup():
    """The three-mode maneuver, B = 3, and one compiled reference jax.vmap(simulate) over
    (s0, params, gains) that every test reuses."""
    man = _three_mode_maneuver()
    B = 3
    p1 = gq.QuadParams.paper()
    k1 = gq.Gains.paper(p1)
    bc = lambda a: jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (B,))  # noqa: E731
    p = jax.tree_util.tree_map(bc, p1)
    k = jax.tree_util.tree_map(bc, k1).replace(kx=jnp.full((3, B), k1.kx))
    ref_fn = jax.jit(jax.vmap(lambda s, pp, kk: gq.simulate(s, man, pp, kk, DT, 0.024, "rk4"), in_axes=-1, out_axes=-1))
    s0 = _states(B, 0)
    return dict(man=man, p1=p1, k1=k1, p=p, k=k, s0=s0, ref_fn=ref_fn, ref=ref_fn(s0, p, k))


def test_trajectory_equals_vmap_simulate(setup):
    """All three modes and both switches; chunk 2 with B = 3: two chunks, one padded vehicle."""
    S = setup
    tr = simulate_batch(S["s0"], S["man"], S["p1"], S["k1"], DT, 0.024, "rk4", outputs="trajectory", chunk_size=2)
    assert isinstance(tr, gq.Trajectory)
    assert tr.state.R.shape == (25, 3, 3, 3)
    assert _max_diff(tr, S["ref"]) < 1e-10
    assert set(np.unique(np.asarray(tr.mode))) == {0, 1, 2}


def test_final_with_per_vehicle_gains_params_and_no_recompilation(setup):
    """Per-vehicle gains and params against vmap(simulate) over (s0, params, gains); then new
    states, gains and params reuse the executable (the jit cache does not grow)."""
    S = setup
    man, B = S["man"], 3
    kw = dict(params_batched=True, gains_batched=True)
    fin = simulate_batch(S["s0"], man, S["p"], S["k"], DT, 0.024, "rk4", **kw)
    assert isinstance(fin, BatchFinal)
    last = jax.tree_util.tree_map(lambda a: a[-1], S["ref"])
    assert _max_diff(fin.state, last.state) < 1e-10
    assert _max_diff(fin.out, last.out) < 1e-10
    np.testing.assert_array_equal(np.asarray(fin.flags), np.asarray(last.flags))

    n_compiled = _batch._simulate_batch._cache_size()
    s1 = _states(B, 2)
    p1, k1 = _per_vehicle(B, 1)
    fin1 = simulate_batch(s1, man, p1, k1, DT, 0.024, "rk4", **kw)
    assert _batch._simulate_batch._cache_size() == n_compiled
    ref1 = jax.tree_util.tree_map(lambda a: a[-1], S["ref_fn"](s1, p1, k1))
    assert _max_diff(fin1.state, ref1.state) < 1e-10
    assert _max_diff(fin1.out, ref1.out) < 1e-10


def test_soa_vmap_matches_vmap():
    """The component-wise transformation agrees with jax.vmap on dot_general, reductions,
    transposes, Rodrigues' exp; an unsupported primitive (the argmax-indexed gather in so3.log) raises cleanly."""

    def f(w, A):
        R = gq.so3.exp(w)
        return R @ A @ R.T, jnp.max(R, axis=0), jnp.trace(A), gq.so3.vee(R - R.T)

    rng = np.random.default_rng(3)
    w = jnp.asarray(rng.normal(size=(3, 4)))
    A = jnp.asarray(rng.normal(size=(3, 3, 4)))
    want = jax.vmap(f, in_axes=-1, out_axes=-1)(w, A)
    got = soa_vmap(f, (True, True))(w, A)
    assert _max_diff(got, want) < 1e-12
    got = jax.jit(_batch.soa_batch(f, (True, True)), compiler_options=_batch.COMPILER_OPTIONS)(w, A)
    assert _max_diff(got, want) < 1e-12
    with pytest.raises(_batch.Unsupported, match="primitive"):
        soa_vmap(gq.so3.log, (True,))(A)


def test_errors(setup):
    man, p, k, s0 = setup["man"], setup["p1"], setup["k1"], setup["s0"]
    with pytest.raises(ValueError, match="batch LAST"):
        simulate_batch(gq.State.hover(), man, p, k, DT, 0.024)
    with pytest.raises(ValueError, match="outputs"):
        simulate_batch(s0, man, p, k, DT, 0.024, outputs="all")
    with pytest.raises(ValueError, match="layout"):
        simulate_batch(s0, man, p, k, DT, 0.024, layout="aos")
    with pytest.raises(ValueError, match="LAST axis"):
        simulate_batch(s0, man, p, k.replace(kx=jnp.ones(4)), DT, 0.024, gains_batched=True)
    with pytest.raises(ValueError, match="chunk_size"):
        simulate_batch(s0, man, p, k, DT, 0.024, chunk_size=0)
    with pytest.raises(TypeError):
        simulate_batch(s0, man, p, "gains", DT, 0.024)
