"""simulate_batch (the batched entry point) against jax.vmap(simulate), in float64 to 1e-10:
integrators, motor limit, save_every, layouts, per-vehicle params and gains, float32, and
bitwise independence of the device count and chunk size (2 host devices, in a subprocess).

(The struct-of-arrays transformation itself is tested in tests/test_soa.py; outputs="final" against
simulate in tests/test_rollout.py and below.)"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import simulate_batch
from geoquad_jax._parallel import compile_count

DT = 1e-3
T = 0.024
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _three_mode_maneuver():
    """Velocity -> attitude -> position inside 24 steps, so every mode and both switches run."""
    vd = lambda t: jnp.stack([0.5 + t, 0.3 * jnp.sin(3 * t), -0.2 + 0.0 * t])  # noqa: E731
    Rd = lambda t: gq.so3.exp(jnp.stack([0.4 * t, 0.2 + 0.0 * t, -0.3 * t]))  # noqa: E731
    xd = lambda t: jnp.stack([jnp.cos(t), jnp.sin(2 * t), -1.0 + 0.1 * t])  # noqa: E731
    return gq.Maneuver(
        [
            gq.Segment(0.0, gq.VelocityCommand(vd=vd)),
            gq.Segment(0.008, gq.AttitudeCommand(Rd=Rd, x3d=-0.5)),  # default law: eq. (15)
            gq.Segment(0.016, gq.PositionCommand(xd=xd, b1d=(0.0, 1.0, 0.0))),
        ]
    )


def _states(B, seed, dtype=jnp.float64):
    rng = np.random.default_rng(seed)
    R = jnp.stack([gq.so3.exp(jnp.asarray(rng.normal(size=3))) for _ in range(B)], axis=-1)
    s = gq.State(
        x=jnp.asarray(rng.normal(size=(3, B))),
        v=jnp.asarray(rng.normal(size=(3, B))),
        R=R,
        omega=jnp.asarray(rng.normal(size=(3, B))),
    )
    return s.astype(dtype)


def _max_rel(a, b):
    """max over leaves of max |a - b| / max(1, max |b|) (relative to each leaf's scale)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    out = 0.0
    for x, y in zip(la, lb):
        assert jnp.shape(x) == jnp.shape(y)
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        out = max(out, float(np.max(np.abs(x - y)) / max(1.0, float(np.max(np.abs(y))))))
    return out


def _flags_equal(a, b):
    np.testing.assert_array_equal(np.asarray(a.flags), np.asarray(b.flags))


def _per_vehicle(B, seed):
    """Per-vehicle params and gains, batch last (kx as a diagonal gain, shape (3, B))."""
    r = np.random.default_rng(seed)
    J = np.stack([np.diag(r.uniform(0.05, 0.15, 3)) for _ in range(B)], -1)
    # (numpy-built, strongly typed: jnp.full would give weak-typed arrays, whose eager casts compile once)
    p = gq.QuadParams(
        m=jnp.asarray(r.uniform(1, 5, B)),
        J=jnp.asarray(J),
        d=jnp.asarray(np.full(B, 0.3)),
        c_tf=jnp.asarray(np.full(B, 0.008)),
        g=jnp.asarray(np.full(B, 9.81)),
    )
    k = gq.Gains(
        kx=jnp.asarray(r.uniform(5, 80, (3, B))),
        kv=jnp.asarray(r.uniform(2, 25, B)),
        kR=jnp.asarray(r.uniform(1, 9, B)),
        kOmega=jnp.asarray(r.uniform(0.5, 3, B)),
    )
    return p, k


def _vmap_sim(man, **kw):
    """jit(vmap(simulate)) over (s0, params, gains), batch last: the reference."""
    return jax.jit(jax.vmap(lambda s, pp, kk: gq.simulate(s, man, pp, kk, DT, T, **kw), in_axes=-1, out_axes=-1))


@pytest.fixture(scope="module")
def setup():
    """The three-mode maneuver, B = 3, and one compiled reference jax.vmap(simulate) over
    (s0, params, gains) that the tests reuse."""
    man = _three_mode_maneuver()
    B = 3
    p1 = gq.QuadParams.paper()
    k1 = gq.Gains.paper(p1)
    bc = lambda a: jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (B,))  # noqa: E731
    p = jax.tree_util.tree_map(bc, p1)
    k = jax.tree_util.tree_map(bc, k1).replace(kx=jnp.full((3, B), k1.kx))
    ref_fn = _vmap_sim(man, integrator="euler")  # the batching identities do not depend on the integrator
    s0 = _states(B, 0)
    return dict(man=man, p1=p1, k1=k1, p=p, k=k, s0=s0, ref_fn=ref_fn, ref=ref_fn(s0, p, k))


def test_trajectory_equals_vmap_simulate_and_no_recompilation(setup):
    """All three modes and both switches, per-vehicle params and gains; chunk 2 with B = 3 (rounded
    up to one chunk of 64, 61 padded).  Then new states, gains and params reuse the executable
    (nothing is compiled) and still equal vmap(simulate)."""
    S = setup
    man, B = S["man"], 3
    kw = dict(outputs="trajectory", params_batched=True, gains_batched=True, chunk_size=2)
    tr = simulate_batch(S["s0"], man, S["p"], S["k"], DT, T, "euler", **kw)
    assert isinstance(tr, gq.Trajectory)
    assert tr.state.R.shape == (25, 3, 3, 3)
    assert _max_rel(tr, S["ref"]) < 1e-10
    _flags_equal(tr, S["ref"])
    assert set(np.unique(np.asarray(tr.mode))) == {0, 1, 2}

    s1 = _states(B, 2)
    p1, k1 = _per_vehicle(B, 1)
    n_compiled = compile_count()
    tr1 = simulate_batch(s1, man, p1, k1, DT, T, "euler", **kw)
    assert compile_count() == n_compiled
    ref1 = S["ref_fn"](s1, p1, k1)
    assert _max_rel(tr1, ref1) < 1e-10
    _flags_equal(tr1, ref1)
    assert _max_rel(tr1.state.x[-1], tr.state.x[-1]) > 1e-3  # the new values were used


def _circle(t):
    return jnp.stack([jnp.cos(2.0 * t) - 1.0, jnp.sin(2.0 * t), -0.2 * t])


OPT_MAN = gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=_circle, b1d=(0.0, 1.0, 0.0)))])
OPTS = dict(integrator="rkmk4", save_every=4, motor_limit=12.0)


@pytest.fixture(scope="module")
def options_ref():
    """rkmk4, a motor limit that saturates, save_every = 4, per-vehicle params and gains, on a
    one-segment maneuver (the options do not depend on the mode; it compiles faster): the
    jax.vmap(simulate) reference with the same options."""
    B = 5
    s0 = _states(B, 7)
    p, k = _per_vehicle(B, 3)
    ref = jax.jit(jax.vmap(lambda s, pp, kk: gq.simulate(s, OPT_MAN, pp, kk, DT, T, **OPTS), in_axes=-1, out_axes=-1))(
        s0, p, k
    )
    return dict(s0=s0, p=p, k=k, ref=ref, B=B)


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["soa", "vmap"])
def test_options_and_layouts_equal_vmap_simulate(options_ref, layout):
    O = options_ref
    tr = simulate_batch(
        O["s0"],
        OPT_MAN,
        O["p"],
        O["k"],
        DT,
        T,
        outputs="trajectory",
        params_batched=True,
        gains_batched=True,
        layout=layout,
        **OPTS,
    )
    assert tr.state.x.shape == (T / DT / 4 + 1, 3, O["B"])  # save_every = 4: 6 samples + t = 0
    np.testing.assert_allclose(np.asarray(tr.t[:, 0]), np.arange(7) * 4 * DT, atol=1e-15)
    assert _max_rel(tr, O["ref"]) < 1e-10, layout  # (so the two layouts agree to 2e-10 with each other)
    _flags_equal(tr, O["ref"])
    # the motor limit is active (else this would not test it), and rkmk4 keeps R on SO(3)
    assert np.any(np.asarray(tr.flags) & gq.FLAG_MOTOR_SATURATED)
    R = np.moveaxis(np.asarray(tr.state.R), -1, 1)  # (N, B, 3, 3)
    np.testing.assert_allclose(np.einsum("nbji,nbjk->nbik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-13)


@pytest.mark.slow
def test_float32(options_ref):
    """float32 in, float32 out; the same options and per-vehicle params and gains agree with the
    float64 reference to float32 accuracy (24 steps: a few hundred roundings of 6e-8)."""
    O = options_ref
    f32 = jnp.float32
    tr = simulate_batch(
        O["s0"].astype(f32),
        OPT_MAN,
        O["p"].astype(f32),
        O["k"].astype(f32),
        DT,
        T,
        outputs="trajectory",
        params_batched=True,
        gains_batched=True,
        **OPTS,
    )
    assert tr.state.x.dtype == jnp.float32 and tr.out.M.dtype == jnp.float32 and tr.t.dtype == jnp.float32
    err = _max_rel(tr.state, O["ref"].state)
    assert err < 2e-5, err
    assert _max_rel(tr.out.f, O["ref"].out.f) < 2e-5


def test_errors(setup):
    man, p, k, s0 = setup["man"], setup["p1"], setup["k1"], setup["s0"]
    with pytest.raises(ValueError, match="batch LAST"):
        simulate_batch(gq.State.hover(), man, p, k, DT, T)
    with pytest.raises(ValueError, match="outputs"):
        simulate_batch(s0, man, p, k, DT, T, outputs="all")
    with pytest.raises(ValueError, match="layout"):
        simulate_batch(s0, man, p, k, DT, T, layout="aos")
    with pytest.raises(ValueError, match="LAST axis"):
        simulate_batch(s0, man, p, k.replace(kx=jnp.ones(4)), DT, T, gains_batched=True)
    with pytest.raises(ValueError, match="chunk_size"):
        simulate_batch(s0, man, p, k, DT, T, chunk_size=0)
    with pytest.raises(ValueError, match="save_every"):
        simulate_batch(s0, man, p, k, DT, T, save_every=5)
    with pytest.raises(ValueError, match="motor_limit"):
        simulate_batch(s0, man, p, k, DT, T, motor_limit=-1.0)
    with pytest.raises(ValueError, match="integrator"):
        simulate_batch(s0, man, p, k, DT, T, integrator="rk45")
    with pytest.raises(ValueError, match="devices"):
        simulate_batch(s0, man, p, k, DT, T, devices=jax.local_device_count() + 1)
    with pytest.raises(TypeError):
        simulate_batch(s0, man, p, "gains", DT, T)


# ---- devices and chunks: bitwise ----------------------------------------------------------
# The claim (geoquad_jax/_parallel.py): one single-device executable per device, chunks whole
# multiples of 64, so a sample's bits depend on neither the device count nor the chunk size.

_DEVICES_SCRIPT = textwrap.dedent(
    """
    import json
    import jax, numpy as np
    assert jax.local_device_count() == 2, jax.devices()
    import geoquad_jax as gq
    from geoquad_jax import simulate_batch

    B = 200  # not a multiple of 64: padding in every configuration
    r = np.random.default_rng(5)
    w = r.normal(size=(B, 3)) * 1.2
    R = np.stack([np.asarray(gq.so3.exp(jax.numpy.asarray(a, np.float32))) for a in w], -1)
    s0 = gq.State(x=np.float32(r.normal(size=(3, B))), v=np.float32(r.normal(size=(3, B))), R=R,
                  omega=np.float32(r.normal(size=(3, B))))
    p = gq.QuadParams.paper(np.float32)
    k = gq.Gains.paper(p, dtype=np.float32)
    man = gq.maneuvers.hover((0.5, -0.5, -1.0))  # position mode ("euler": the smallest program)
    runs = {}
    for layout, configs in (("soa", ((1, 64), (1, 128), (1, 4096), (2, 64), (2, 4096))),
                            ("vmap", ((1, 64), (1, 4096)))):
        for dev, chunk in configs:
            fin = simulate_batch(s0, man, p, k, 2e-3, 0.02, "euler", devices=dev, chunk_size=chunk, layout=layout)
            runs[f"{layout}:{dev}x{chunk}"] = [np.asarray(a) for a in jax.tree_util.tree_leaves(fin)]
    eq = {f"{a}={b}": all(np.array_equal(x, y) for x, y in zip(runs[a], runs[b])) for a in runs for b in runs}
    rel = max(float(np.max(np.abs(x.astype(float) - y.astype(float))) / max(1.0, float(np.max(np.abs(y)))))
              for a in runs for b in runs for x, y in zip(runs[a], runs[b]))
    finite = all(np.all(np.isfinite(a)) for v in runs.values() for a in v if a.dtype.kind == "f")
    print("VERDICT " + json.dumps({"equal": eq, "maxrel": rel, "finite": finite,
                                   "B": int(runs["soa:1x64"][0].shape[-1])}))
    """
)


@pytest.fixture(scope="module")
def devices_verdict():
    """devices=1 vs 2 (host devices are fixed when JAX starts: a subprocess) and chunk_size 64 /
    128 / 4096, float32, B = 200; the subprocess compares the results bit for bit."""
    env = dict(os.environ)
    # the bits as users get them: XLA's default code generation (not the suite's), 2 host devices
    suite = ("xla_backend_optimization_level", "xla_cpu_use_fusion_emitters")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not any(s in f for s in suite)]
    env["XLA_FLAGS"] = " ".join([*flags, "--xla_force_host_platform_device_count=2"])
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_ENABLE_X64", None)
    r = subprocess.run([sys.executable, "-c", _DEVICES_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("VERDICT ")]
    assert line, r.stdout[-2000:]
    v = json.loads(line[-1][len("VERDICT ") :])
    assert v["B"] == 200 and v["finite"]
    return v


@pytest.mark.slow
def test_device_count_and_chunk_sizes_are_bitwise_identical(devices_verdict):
    """The default layout ("soa"): 1 vs 2 devices, chunk_size 64 / 128 / 4096, the same bits."""
    eq = devices_verdict["equal"]
    base = "soa:1x64"
    for other in ("soa:1x128", "soa:1x4096", "soa:2x64", "soa:2x4096"):
        assert eq[f"{base}={other}"], (other, eq)
    # whatever the configuration or layout, the results agree to float32 rounding
    assert devices_verdict["maxrel"] < 1e-6


@pytest.mark.xfail(
    strict=True,
    reason=(
        "library bug: with layout='vmap' the per-sample bits depend on the chunk width on XLA:CPU (float32, "
        "B=200: chunk_size=64 vs 4096, i.e. vector loops of 64 vs 256, differ by 4.6e-5 in some leaf), "
        "contrary to geoquad_jax/_parallel.py and the simulate_batch docstring ('Results do not depend on it')"
    ),
)
@pytest.mark.slow
def test_vmap_layout_chunk_sizes_are_bitwise_identical(devices_verdict):
    eq = devices_verdict["equal"]
    assert eq["vmap:1x64=vmap:1x4096"], eq
