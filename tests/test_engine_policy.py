"""The engine's single policies: the struct-of-arrays fallback (one place, a warning, the
same results), the fast path being taken for the library's own steps, and compile caches
that neither recompile for new values nor confuse two maneuvers."""

import gc
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax._parallel import compile_count
from geoquad_jax._soa import is_soa_compatible

P = gq.QuadParams.paper(jnp.float64)
K = gq.Gains.paper(P, dtype=jnp.float64)
B = 8


def _batch(seed=0, b=B):
    R = jax.vmap(lambda kk: gq.so3.random_rotation(kk, jnp.float64))(jax.random.split(jax.random.PRNGKey(seed), b))
    z = jnp.zeros((3, b))
    return gq.State(x=z, v=z, R=jnp.moveaxis(R, 0, -1), omega=0.3 * jnp.ones((3, b)))


def _cumsum_summary():
    """A summary whose update uses a primitive the struct-of-arrays pass cannot batch (cumsum)."""
    return gq.Summary(
        init=lambda s0: jnp.zeros((), s0.x.dtype),
        update=lambda a, info: a + jnp.cumsum(info.out.M)[-1],
        finalize=lambda a, fin, _: a,
    )


@pytest.mark.slow
def test_soa_fallback_warns_and_matches_vmap():
    S = _batch()
    kw = dict(dt=1e-2, n_steps=5, integrator="euler")  # the fallback does not depend on the integrator
    with pytest.warns(gq.SoAFallbackWarning, match="cumsum"):
        got = gq.rollout(gq.maneuvers.hover(), S, P, K, _cumsum_summary(), batch=gq.Batch(layout="soa"), **kw)
    ref = gq.rollout(gq.maneuvers.hover(), S, P, K, _cumsum_summary(), batch=gq.Batch(layout="vmap"), **kw)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-12)


@pytest.mark.parametrize("name", ["position", "velocity", "attitude"])
def test_fast_path_taken_for_library_steps(name):
    """The rollout body of each flight mode's default control law transforms struct-of-arrays."""
    from geoquad_jax._rollout import final_summary, make_body

    man = {
        "position": gq.maneuvers.hover(),
        "section7": gq.maneuvers.paper_section7(),
        "velocity": gq.VelocityCommand(vd=(1.0, 0.0, 0.0)),
        "attitude": gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3)), gq.AttitudeControl("hover")),
    }[name]
    man = gq._maneuver.as_maneuver(man)
    body = make_body(final_summary(), dt=1e-3, n_steps=10)[0]
    S = _batch()
    ok, why = is_soa_compatible(
        body, (True, True, True, False, False, False, False), S, jnp.zeros(B, jnp.int32), (), jnp.int32(0), man, P, K
    )
    assert ok, why


@pytest.mark.slow
def test_no_recompile_for_new_values_and_no_stale_program():
    S = _batch(1)
    hover = gq.maneuvers.hover()
    new = lambda i: (_batch(10 + i), P.replace(m=jnp.asarray(4.0 + i)), K.replace(kR=jnp.asarray(8.0 + i)))  # noqa: E731
    # Euler: what is cached does not depend on the integrator, and it compiles fastest
    f1 = gq.simulate_batch(
        *new(0)[:1], hover, *new(0)[1:], 1e-2, 0.05, "euler"
    )  # warms the rollout and the eager casts
    args = new(1)
    n = compile_count()
    f2 = gq.simulate_batch(args[0], hover, args[1], args[2], 1e-2, 0.05, "euler")
    assert compile_count() == n, "new states, params or gains recompiled simulate_batch"
    assert not np.array_equal(np.asarray(f1.state.x), np.asarray(f2.state.x))
    # a new command built from a new callable, after the old one is gone: never the stale program
    x3 = []
    for h in (-1.0, -2.0):
        cmd = gq.PositionCommand(xd=lambda t, h=h: jnp.stack([0 * t, 0 * t, h + 0 * t]))
        x3.append(np.asarray(gq.simulate_batch(S, cmd, P, K, 1e-2, 0.05, "euler").state.x[2]))
        del cmd
        gc.collect()
    # a higher target (x3d = -2, e3 down) asks for more thrust: every vehicle rises faster (x3 smaller)
    assert np.all(x3[1] < x3[0])


@pytest.mark.slow  # (values under an outer jit: test_simulate.py's slow tier)
def test_simulate_under_outer_jit():
    s0 = gq.State.hover(dtype=jnp.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = jax.jit(
            lambda kR: gq.simulate(s0, gq.maneuvers.hover((0.0, 0.0, -0.1)), P, K.replace(kR=kR), 1e-2, 0.1).Psi[-1]
        )
        assert np.isfinite(float(f(8.81)))


_BITS_CHILD = r"""
import numpy as np, jax
from geoquad_jax import basin
cfg = basin.BasinConfig(mode="position", n_samples=300, t_final=0.1, dt=2e-3, omega_max=10.0)
a = basin.run_study(cfg, chunk_size=128, progress=False, devices=jax.local_devices()[:1]).data
b = basin.run_study(cfg, chunk_size=300, progress=False, devices=jax.local_devices()[:2]).data
bad = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=True)]
print("DEVICES", len(jax.local_devices()), "DIFFER", ",".join(bad) or "none")
"""


@pytest.mark.slow
def test_basin_bit_identical_across_devices_and_chunk_sizes():
    """The basin study's per-sample results (initial errors, summaries, final values) are
    bitwise the same on 1 device with chunks of 128 and on 2 devices with one chunk of 300."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _BITS_CHILD], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("DEVICES")][-1]
    assert line == "DEVICES 2 DIFFER none", line
