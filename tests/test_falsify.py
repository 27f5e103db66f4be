"""The falsifier (geoquad_jax.falsify): projection keeps every iterate in the region, and the
gradient search finds a failure that a same-budget random search misses."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoquad_jax import falsify as F
from geoquad_jax.certificates import certified_regions

# Prop. 1 region, attitude mode, the paper's gains, a horizon too short for starts near the bad
# set Psi = 2 (the saddle exp(pi hat v) of Sec. 4): escaping from pi - phi takes ~ ln(1/phi)/3 s
SHORT = dict(mode="attitude", t_final=3.5, dt=1e-2)


def _cfg(**kw):
    d = dict(SHORT, region=F.Region("prop1", psi_margin=1e-6), n_starts=16, iterations=9, lr=0.1, seed=3)
    d.update(kw)
    return F.FalsifyConfig(**d)


def test_projection_keeps_points_in_every_certified_region():
    """Random points far outside, projected: inside by the study's own test (certified_regions)."""
    rng = np.random.default_rng(0)
    for mode, kind in (("attitude", "prop1"), ("position", "prop3"), ("position", "prop4"), ("velocity", "prop7")):
        prob = F.make_problem(
            F.FalsifyConfig(
                mode=mode, region=F.Region(kind, x_radius=0.5, v_radius=0.5), t_final=0.1, dt=1e-2, n_starts=1
            )
        )
        z = (
            F.uniform_starts(prob, 256, 1)
            + rng.normal(size=(12, 256)) * np.r_[[1.0] * 3, [8.0] * 3, [1.0] * 6][:, None]
        )
        zp = jax.jit(jax.vmap(prob.project1, in_axes=-1, out_axes=-1))(jnp.asarray(z, jnp.float32))
        psi0, eom0 = jax.vmap(prob.initial_errors1, in_axes=-1)(zp)
        ins = certified_regions(mode, np.asarray(psi0), np.asarray(eom0), prob.lam_max, prob.bc.kR, 0.9)[kind]
        assert ins.all(), (kind, int((~ins).sum()))
        zp = np.asarray(zp)
        assert np.all(np.linalg.norm(zp[6:9], axis=0) <= 0.5 + 1e-5)
        assert np.all(np.linalg.norm(zp[9:12], axis=0) <= 0.5 + 1e-5)
    box = F.make_problem(
        F.FalsifyConfig(
            mode="attitude", region=F.Region("box", angle_min=0.5, angle_max=2.0, omega_max=3.0), t_final=0.1, dt=1e-2
        )
    )
    z = rng.normal(size=(12, 256)) * 3
    zp = np.asarray(jax.vmap(box.project1, in_axes=-1, out_axes=-1)(jnp.asarray(z, jnp.float32)))
    assert box.inside_box_host(zp).all()


@pytest.mark.slow
def test_every_iterate_inside_and_falsifier_beats_random_search():
    cfg = _cfg()
    res = F.falsify(cfg, keep_iterates=True)
    # every iterate (the starts too) lies in Prop. 1's region by the study's test, none reverted
    assert res.inside_all and all(all(row) for row in res.history["inside"])
    prob = F.make_problem(cfg)
    ie = jax.jit(jax.vmap(prob.initial_errors1, in_axes=-1))
    for z in res.history["z"]:
        psi0, eom0 = ie(jnp.asarray(z, jnp.float32))
        assert certified_regions("attitude", np.asarray(psi0), np.asarray(eom0), prob.lam_max, prob.bc.kR, 0.9)[
            "prop1"
        ].all()
    assert res.history["reverted_total"] == 0
    # the search finds failing (not converged) starts; the worst is classified by the study's rules
    assert res.failures and res.worst[0]["class"] != 0
    assert res.worst[0]["score"] > 0.0
    # the replay of the worst start reproduces its class
    w = res.worst[0]
    import geoquad_jax as gq

    s0 = gq.State(**{k: np.asarray(v, np.float32) for k, v in w["state"].items()})
    rp = F.replay(s0, **SHORT)
    assert rp["class"] == w["class"] and "prop1" in rp["regions"]
    # a random search with the same number of rollouts, uniform in the region, finds none
    rnd = F.random_search(cfg, res.rollouts, seed=11)
    assert rnd["rollouts"] == res.rollouts and rnd["outside"] == 0
    assert rnd["n_fail"] == 0
    assert res.worst[0]["score"] > rnd["best"] + 1.0


def test_region_validation():
    with pytest.raises(ValueError):
        F.Region("prop9")
    with pytest.raises(ValueError):
        F.FalsifyConfig(mode="attitude", region=F.Region("prop4"))
    with pytest.raises(ValueError):
        F.Region("box", angle_min=2.0, angle_max=1.0)
    d = F.distinct_failures(
        np.stack([np.eye(3)] * 3), np.array([[0, 0, 0], [0.1, 0, 0], [3.0, 0, 0]]), np.ones(3, bool)
    )
    assert d.tolist() == [0, 2]
    assert math.isclose(F.Region("prop4").psi_range(0.9)[0], 1.0)
