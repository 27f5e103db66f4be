"""Tests of geoquad_jax.basin (issue 3): sampling, classification, certified regions,
the chunked/resumable/sharded runner, CLI and figures.

Compiled study functions are cached by config and chunk size, so the tests share a few
small configs (module-scoped fixtures) to keep compile time down.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import basin

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------------
# Kolmogorov-Smirnov, written here (no scipy)
def ks_statistic(x, cdf):
    x = np.sort(np.asarray(x, float))
    n = len(x)
    F = cdf(x)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - F), np.max(F - (i - 1) / n)))


def ks_pvalue(d, n):
    """Asymptotic p-value, Kolmogorov distribution with Stephens' small-n correction."""
    lam = (math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d
    if lam < 1e-3:
        return 1.0
    s = sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))
    return float(min(max(2.0 * s, 0.0), 1.0))


def test_ks_helpers_reject_and_accept():
    rng = np.random.default_rng(0)
    u = rng.uniform(size=2000)
    assert ks_pvalue(ks_statistic(u, lambda t: t), 2000) > 0.01
    assert ks_pvalue(ks_statistic(u**1.2, lambda t: t), 2000) < 1e-4
    # known value: D = 0.05, n = 400 -> lambda ~ 1.0 -> p ~ 0.27
    assert abs(ks_pvalue(0.05, 400) - 0.27) < 0.01


# ------------------------------------------------------------------------------------------
# sampling
N_SAMPLE = 4000


@pytest.fixture(scope="module")
def haar_ics():
    cfg = basin.BasinConfig(mode="attitude", n_samples=N_SAMPLE, seed=3, omega_max=5.0, dtype="float64")
    return cfg, basin.sample_initial_conditions(cfg)


def test_haar_angle_distribution_ks(haar_ics):
    _, ic = haar_ics
    R = np.asarray(ic.state.R)
    # angle from the matrix itself, not from the sampler's bookkeeping
    th = np.asarray(jax.vmap(gq.so3.rotation_angle)(jnp.asarray(R)))
    np.testing.assert_allclose(th, np.asarray(ic.theta), atol=1e-7)
    cdf = lambda t: (t - np.sin(t)) / np.pi  # noqa: E731
    d = ks_statistic(th, cdf)
    assert ks_pvalue(d, len(th)) > 0.01, d
    # the same test rejects a wrong law: theta uniform on [0, pi]
    assert ks_pvalue(ks_statistic(th, lambda t: t / np.pi), len(th)) < 1e-6
    # rotations, and deterministic per index
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_haar_axis_uniform_on_sphere(haar_ics):
    _, ic = haar_ics
    axis = np.asarray(ic.axis)
    R = np.asarray(ic.state.R)
    np.testing.assert_allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-9)
    # the axis is R's fixed direction: R a = a (away from theta = 0)
    sel = np.asarray(ic.theta) > 0.1
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R[sel], axis[sel]), axis[sel], atol=1e-9)
    z = axis[:, 2]
    assert ks_pvalue(ks_statistic(z, lambda t: (t + 1) / 2), len(z)) > 0.01
    phi = np.mod(np.arctan2(axis[:, 1], axis[:, 0]), 2 * np.pi)
    assert ks_pvalue(ks_statistic(phi, lambda t: t / (2 * np.pi)), len(phi)) > 0.01
    # angular velocity: direction uniform, magnitude uniform on [0, omega_max]
    w = np.asarray(ic.state.omega)
    mag = np.linalg.norm(w, axis=1)
    np.testing.assert_allclose(mag, np.asarray(ic.omega_norm), rtol=1e-9)
    assert ks_pvalue(ks_statistic(mag, lambda t: t / 5.0), len(mag)) > 0.01
    assert ks_pvalue(ks_statistic(w[:, 2] / mag, lambda t: (t + 1) / 2), len(mag)) > 0.01


def test_sampling_deterministic_per_index(haar_ics):
    cfg, ic = haar_ics
    sub = basin.sample_initial_conditions(cfg, [7, 1234, 3999])
    for a, b in zip(jax.tree_util.tree_leaves(sub), jax.tree_util.tree_leaves(ic)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[[7, 1234, 3999]])
    other = basin.sample_initial_conditions(cfg.replace(seed=4), [7])
    assert not np.allclose(np.asarray(other.state.R[0]), np.asarray(ic.state.R[7]))


def test_stratified_sampling_and_haar_reweighting():
    K = 12
    cfg = basin.BasinConfig(
        mode="attitude", n_samples=6000, sampling="stratified", n_strata=K, dtype="float64", omega_magnitudes=(0.0, 3.0)
    )
    ic = basin.sample_initial_conditions(cfg)
    th = np.asarray(ic.theta)
    j = np.asarray(ic.stratum)
    np.testing.assert_array_equal(j, np.arange(6000) % K)
    assert np.all((th >= np.pi * j / K) & (th <= np.pi * (j + 1) / K))
    assert ks_pvalue(ks_statistic(th, lambda t: t / np.pi), len(th)) > 0.01  # sampling density 1/pi
    th_R = np.asarray(jax.vmap(gq.so3.rotation_angle)(ic.state.R))
    np.testing.assert_allclose(th_R, th, atol=1e-7)
    w = np.asarray(ic.weight)
    np.testing.assert_allclose(w, 1 - np.cos(th))
    # the Haar-weighted empirical CDF matches (theta - sin theta)/pi
    for t in (0.5, 1.5, 2.5):
        est = np.sum(w * (th <= t)) / np.sum(w)
        assert abs(est - (t - np.sin(t)) / np.pi) < 0.02
    # the omega grid is cycled per angle sweep
    np.testing.assert_allclose(np.asarray(ic.omega_norm), np.where((np.arange(6000) // K) % 2, 3.0, 0.0))


# ------------------------------------------------------------------------------------------
# classification on hand-made error trajectories
def _errs(psi, eom=None, ex=None, ev=None, omega=None, finite=None):
    n = len(psi)
    z = np.zeros(n)
    return basin.StepErrors(
        psi=jnp.asarray(psi, float),
        eomega=jnp.asarray(z if eom is None else eom, float),
        ex=jnp.asarray(z if ex is None else ex, float),
        ev=jnp.asarray(z if ev is None else ev, float),
        omega=jnp.asarray(z if omega is None else omega, float),
        finite=jnp.asarray(np.ones(n, bool) if finite is None else finite),
        flags=jnp.zeros(n, jnp.int32),
    )


def _cls(cfg, e):
    s = basin.summarize_errors(e, cfg)
    n_final = len(e.psi) - 1
    cls, tc = basin.classify(s, n_final, cfg.dt)
    return int(cls), float(tc), s


def test_classify_hand_made_trajectories():
    cfg = basin.BasinConfig(mode="position", n_samples=1, t_final=0.1, dt=0.01)  # 10 steps, 11 samples
    t = np.arange(11) * 0.01
    decay = np.exp(-100 * t)
    # converged: every error under tolerance from sample 6 on (exp(-6) < 1e-2, psi^2 < 1e-4)
    e = _errs(decay**2 * 0.5, eom=decay, ex=decay * 0.5, ev=decay * 0.5)
    c, tc, s = _cls(cfg, e)
    assert c == basin.CONVERGED
    last = max(np.flatnonzero(decay > 1e-2).max(), np.flatnonzero(decay**2 * 0.5 > 1e-4).max())
    assert tc == pytest.approx((last + 1) * 0.01)
    assert float(s.max_eomega) == pytest.approx(1.0)
    # an excursion above tolerance late: convergence time moves past it
    ex = np.zeros(11)
    ex[8] = 0.5
    c2, tc2, _ = _cls(cfg, _errs(np.zeros(11), ex=ex))
    assert c2 == basin.CONVERGED and tc2 == pytest.approx(0.09)
    # a tracked error ev that is above tolerance at t_final: not yet converged
    c3, tc3, _ = _cls(cfg, _errs(np.zeros(11), ev=np.full(11, 0.02)))
    assert c3 == basin.NOT_CONVERGED and math.isnan(tc3)
    # velocity mode does not track e_x: the same e_x excursion at the end does not count
    cfg_v = cfg.replace(mode="velocity", command=None)
    c4, _, _ = _cls(cfg_v, _errs(np.zeros(11), ex=np.full(11, 5.0)))
    assert c4 == basin.CONVERGED
    c4p, _, _ = _cls(cfg, _errs(np.zeros(11), ex=np.full(11, 5.0)))
    assert c4p == basin.NOT_CONVERGED
    # diverged: ||Omega|| beyond omega_div; the summary freezes there
    om = np.concatenate([np.zeros(4), np.full(7, 2e3)])
    eom = np.concatenate([np.zeros(4), [9.0], np.full(6, 100.0)])
    c5, _, s5 = _cls(cfg, _errs(np.zeros(11), omega=om, eom=eom))
    assert c5 == basin.DIVERGED and int(s5.stop_step) == 4 and float(s5.max_eomega) == 9.0
    # e_x blow-up diverges in position mode
    c6, _, _ = _cls(cfg, _errs(np.zeros(11), ex=np.full(11, 2e4)))
    assert c6 == basin.DIVERGED
    # non-finite: flagged, frozen, never propagated into the maxima, even if finite again later
    psi = np.full(11, 0.0)
    psi[5] = np.nan
    fin = np.ones(11, bool)
    fin[5] = False
    c7, _, s7 = _cls(cfg, _errs(psi, finite=fin))
    assert c7 == basin.NONFINITE and int(s7.stop_step) == 5 and np.isfinite(float(s7.max_psi))
    # non-finite beats diverged
    om2 = np.full(11, 2e3)
    fin2 = np.ones(11, bool)
    fin2[0] = False
    assert _cls(cfg, _errs(np.zeros(11), omega=om2, finite=fin2))[0] == basin.NONFINITE


def test_classify_dict_precedence():
    summ = {
        "last_bad": np.array([-1, 10, 3, 3]),
        "diverged": np.array([False, False, True, True]),
        "nonfinite": np.array([False, False, False, True]),
    }
    cls, tc = basin.classify(summ, 10, 0.5)
    np.testing.assert_array_equal(cls, [basin.CONVERGED, basin.NOT_CONVERGED, basin.DIVERGED, basin.NONFINITE])
    assert tc[0] == 0.0 and np.isnan(tc[1:]).all()


def test_certified_region_formulas():
    lam, kR = 0.1377, 8.81
    c = 2 * kR / lam
    psi = np.array([0.0, 0.5, 0.5, 1.5, 1.99, 2.0, 0.5])
    w = np.sqrt(np.array([0.99 * c * 2, 0.99 * c * 1.5, 1.01 * c * 1.5, 0.99 * c * 0.5, 0.0, 0.0, 0.99 * c * 0.4]))
    r1 = basin.certified_regions("attitude", psi, w, lam, kR, 0.9)["prop1"]
    np.testing.assert_array_equal(r1, [True, True, False, True, True, False, True])
    rp = basin.certified_regions("position", psi, w, lam, kR, 0.9)
    np.testing.assert_array_equal(rp["prop3"], [False, False, False, False, False, False, True])
    np.testing.assert_array_equal(rp["prop4"], [False, False, False, True, True, False, False])
    rv = basin.certified_regions("velocity", psi, w, lam, kR, 0.9)
    np.testing.assert_array_equal(rv["prop6"], rp["prop3"])
    np.testing.assert_array_equal(rv["prop6|prop7"], rp["prop3"] | rp["prop4"])
    # diagonal kR: the smallest entry (conservative)
    r_diag = basin.certified_regions("attitude", psi, w, lam, np.array([kR, 2 * kR, 3 * kR]), 0.9)["prop1"]
    np.testing.assert_array_equal(r_diag, r1)
    assert basin.prop1_omega_bound(0.0, lam, kR) == pytest.approx(math.sqrt(2 * c))
    with pytest.raises(ValueError, match="psi1"):
        basin.certified_regions("position", psi, w, lam, kR, 1.0)


# ------------------------------------------------------------------------------------------
# every certified sample converges (Props. 1, 3/4, 6/7), per mode, in float32
# the attitude case shares its compiled chunk function with the runner tests below (SMALL)
SMALL = dict(mode="attitude", n_samples=96, t_final=3.0, dt=2e-3, omega_max=12.0, seed=11)
MODE_CASES = {
    "attitude": dict(n_samples=160, t_final=3.0, dt=2e-3, omega_max=12.0),
    "position": dict(n_samples=128, t_final=4.0, dt=2e-3, omega_max=6.0),
    "velocity": dict(n_samples=128, t_final=4.0, dt=2e-3, omega_max=6.0),
}


# flags under which the attitude error dynamics are no longer the exact J eOmega' = -kR eR - kOmega eOmega
# (a fallback R_c, a guarded thrust) or the integration is not trusted (near-degenerate heading: Omega_c
# ~ 1/sin is large; R drifting off SO(3); non-finite)
_NOT_EXACT = (
    gq.FLAG_THRUST_DEGENERATE
    | gq.FLAG_HEADING_DEGENERATE
    | gq.FLAG_ATTITUDE_THRUST_GUARD
    | gq.FLAG_HEADING_NEAR_DEGENERATE
    | gq.FLAG_NONFINITE
    | gq.FLAG_R_NOT_ROTATION
)
_CERTIFIED = {"attitude": "prop1", "position": "prop3|prop4", "velocity": "prop6|prop7"}
Z999 = 3.29  # two-sided 99.9 % normal quantile


def _prop1_probability(omega_max, kR, lam):
    """P(Prop. 1's region) under the attitude study's default sampling (R_d = I, Omega_d = 0):
    theta Haar, density (1 - cos theta)/pi, Psi(0) = 1 - cos theta, ||eOmega(0)|| = ||Omega(0)||
    uniform on [0, omega_max]; the region is ||Omega||^2 < (2 kR / lam) (2 - Psi) = c (1 + cos theta)."""
    th = np.linspace(0.0, np.pi, 200_001)
    c = 2 * kR / lam
    integrand = (1 - np.cos(th)) / np.pi * np.minimum(1.0, np.sqrt(c * (1 + np.cos(th))) / omega_max)
    return float(np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(th)))


@pytest.mark.slow  # a study per mode; Prop. 1's decay per sample is in test_simulate's default tier
@pytest.mark.parametrize("mode", list(MODE_CASES))
def test_certified_samples_converge(mode):
    """What holds for any seed and sample count:

    * deterministic, per sample (the proof of Prop. 1, and the attitude part of Props. 3/4, 6/7):
      V = eOmega.J eOmega / 2 + kR Psi never increases, so max_t Psi <= V(0)/kR <= Psi(0) +
      lam_max ||eOmega(0)||^2 / (2 kR) for every sample whose R_c stays exact and well-conditioned;
      in attitude mode a certified sample (V(0) < 2 kR) can therefore never diverge;
    * statistical, with Wilson intervals at 99.9 %: the certified samples that converge within
      t_final are consistent with a rate >= 95 % (the propositions promise convergence, t_final
      bounds the time we wait); in attitude mode the certified fraction matches the region's
      probability computed here by quadrature.
    """
    from geoquad_jax.basin import wilson_interval

    cfg = basin.BasinConfig(mode=mode, seed=11, **MODE_CASES[mode])
    chunk = 32 if mode == "attitude" else cfg.n_samples
    res = basin.run_study(cfg, None, chunk_size=chunk, progress=False)
    d = res.data
    assert res.n == cfg.n_samples
    np.testing.assert_array_equal(d["index"], np.arange(cfg.n_samples))
    s = res.summary()
    regions = res.regions()
    conv = d["cls"] == basin.CONVERGED
    for name, inside in regions.items():
        assert s["regions"][name]["certified"] == int(inside.sum())
        assert s["regions"][name]["certified_converged"] == int((inside & conv).sum())
    # the Lyapunov bound, sample by sample
    kR = float(np.min(np.asarray(cfg.kR)))
    bound = d["psi0"] + cfg.lam_max * d["eomega0"].astype(np.float64) ** 2 / (2 * kR)
    exact = ((d["flags"] & _NOT_EXACT) == 0) & np.isin(d["cls"], [basin.CONVERGED, basin.NOT_CONVERGED])
    assert exact.mean() > 0.8, exact.mean()  # the check covers most samples
    slack = bound - d["max_psi"]
    assert np.all(slack[exact] > -1e-4), (d["index"][exact][slack[exact] <= -1e-4], slack[exact].min())
    cert = regions[_CERTIFIED[mode]]
    if mode == "attitude":
        assert np.all(d["max_psi"][cert] < 2.0)
        assert not np.isin(d["cls"][cert], [basin.DIVERGED, basin.NONFINITE]).any()
        p_region = _prop1_probability(cfg.omega_max, kR, cfg.lam_max)
        lo, hi = wilson_interval(cert.mean(), cert.size, z=3.89)  # 1e-4 two-sided
        assert lo <= p_region <= hi, (p_region, cert.mean(), lo, hi)
    # enough certified samples for the rate statement to have power (~60 % of the samples are
    # certified: fewer than 30 of 128 would be ~8 standard deviations out)
    n_cert, k_conv = int(cert.sum()), int((cert & conv).sum())
    assert n_cert >= 30, n_cert
    _, hi = wilson_interval(k_conv / n_cert, n_cert, z=Z999)
    assert hi >= 0.95, (k_conv, n_cert, hi)
    for name, inside in regions.items():
        # the smallest region (Psi(0) < psi1, Props. 3 / 6) holds ~12 % of the samples (Wilson 99.9 %
        # lower bound ~6 %): P(empty at 128 samples) < (1 - 0.06)^128 < 4e-4
        assert inside.sum() > 0, name
    # Psi(0), eOmega(0) are the controller's at t = 0 on the initial state
    i = 5
    ic = basin.sample_initial_conditions(cfg, [i])
    s0 = jax.tree_util.tree_map(lambda a: a[0], ic.state)
    p, k = (jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), t) for t in (cfg.params, cfg.gains))
    out0 = cfg.command.control(s0, jnp.float32(0.0), 0, p, k)
    assert float(out0.Psi) == pytest.approx(float(d["psi0"][i]), abs=1e-5)
    assert float(jnp.linalg.norm(out0.eOmega)) == pytest.approx(float(d["eomega0"][i]), rel=1e-4, abs=1e-5)
    # converged samples end under tolerance; fractions are consistent
    conv = d["cls"] == basin.CONVERGED
    assert np.all(d["final_psi"][conv] <= cfg.psi_tol) and np.all(d["final_eomega"][conv] <= cfg.omega_tol)
    assert np.all(d["t_conv"][conv] <= cfg.t_final)
    assert s["converged_fraction"] == pytest.approx(conv[d["cls"] != basin.NONFINITE].mean())
    assert "certified regions" in res.summary_table()
    if mode == "attitude":
        # the summary carry agrees with the core's simulate on a replayed sample
        rows = np.flatnonzero(conv)[:2]
        traj = basin.sample_trajectories(cfg, rows)
        psi_t = np.asarray(traj.Psi)
        np.testing.assert_allclose(psi_t[:, -1], d["final_psi"][rows], atol=2e-6)
        np.testing.assert_allclose(psi_t.max(axis=1), d["max_psi"][rows], atol=2e-6)
        eom_t = np.linalg.norm(np.asarray(traj.eOmega), axis=-1)
        t = np.asarray(traj.t[0])
        for j, row in enumerate(rows):
            bad = (psi_t[j] > cfg.psi_tol) | (eom_t[j] > cfg.omega_tol)
            # saved every few steps: the convergence time lies within one saving interval
            t_last_bad = t[np.flatnonzero(bad).max()] if bad.any() else -np.inf
            assert t_last_bad < d["t_conv"][row] <= t_last_bad + (t[1] - t[0]) + 1e-6


# ------------------------------------------------------------------------------------------
# runner: chunks, resume, devices, processes


@pytest.fixture(scope="module")
def small_cfg():
    return basin.BasinConfig(**SMALL)


@pytest.fixture(scope="module")
def reference(small_cfg, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ref"))
    res = basin.run_study(small_cfg, out, chunk_size=32, progress=False)
    return out, res


def _files(out):
    names = sorted(f for f in os.listdir(out) if f.startswith("chunk_") or f.startswith("manifest"))
    return {f: open(os.path.join(out, f), "rb").read() for f in names}


def test_chunk_files_and_manifest(reference, small_cfg):
    out, res = reference
    files = _files(out)
    assert sorted(files) == ["chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz", "manifest.json"]
    m = json.loads(files["manifest.json"])
    assert m["config"] == small_cfg.to_dict() and m["seed"] == 11 and m["chunk_size"] == 32
    assert sorted(m["chunks"]) == ["0", "1", "2"] and m["versions"]["jax"] == jax.__version__
    assert not [f for f in os.listdir(out) if f.endswith(".tmp")]
    loaded = basin.load_study(out)
    for k, v in res.data.items():
        np.testing.assert_array_equal(loaded.data[k], v, err_msg=k)
    assert loaded.config.key() == small_cfg.key()


def test_resume_after_interruption_gives_identical_files(reference, small_cfg, tmp_path):
    ref_out, _ = reference
    out = str(tmp_path / "s")
    part = basin.run_study(small_cfg, out, chunk_size=32, progress=False, max_chunks=1)  # "crash" after a chunk
    assert part.n == 32 and sorted(json.load(open(os.path.join(out, "manifest.json")))["chunks"]) == ["0"]
    # debris of a crash mid-write: a temporary file, and a chunk file without a manifest entry
    open(os.path.join(out, ".chunk_000001.npz.123.tmp"), "wb").write(b"partial")
    open(os.path.join(out, "chunk_000002.npz"), "wb").write(b"garbage")
    with pytest.raises(ValueError, match="resume"):
        basin.run_study(small_cfg, out, chunk_size=32, progress=False)
    res = basin.run_study(small_cfg, out, chunk_size=32, progress=False, resume=True)
    assert res.timing["chunks"] == 2  # chunk 0 was not recomputed
    assert res.n == 96
    os.unlink(os.path.join(out, ".chunk_000001.npz.123.tmp"))
    assert _files(out) == _files(ref_out)
    # nothing left to do: a second resume computes nothing and loses nothing
    again = basin.run_study(small_cfg, out, chunk_size=32, progress=False, resume=True)
    assert again.timing["chunks"] == 0 and again.n == 96
    assert _files(out) == _files(ref_out)
    # a changed config, or chunk size, in the same folder is refused
    with pytest.raises(ValueError, match="different config.*psi_tol"):
        basin.run_study(small_cfg.replace(psi_tol=1e-3), out, chunk_size=32, progress=False, resume=True)
    with pytest.raises(ValueError, match="chunk_size"):
        basin.run_study(small_cfg, out, chunk_size=48, progress=False, resume=True)


@pytest.mark.slow
@pytest.mark.usefixtures("users_fusion_emitters")
def test_chunk_size_does_not_change_results():
    """Other chunk boundaries: sample i sits in another lane of another block.  Bit for bit
    between two programs, so under the compiler options users get (tests/conftest.py): under
    the suite's older fusion emitters the final_* of samples decided early differed in the last
    float32 bit between chunks of 32 and 96.  Its own seed: programs of its own (the compiled-
    program cache does not key on compiler options)."""
    cfg = basin.BasinConfig(**{**SMALL, "seed": 12})
    ref = basin.run_study(cfg, None, chunk_size=32, progress=False)
    res = basin.run_study(cfg, None, chunk_size=96, progress=False)
    assert (ref.data["decided_step"] >= 0).sum() >= 32  # lanes that refill, with early decisions
    for k, v in ref.data.items():
        np.testing.assert_array_equal(res.data[k], v, err_msg=k)


def test_process_partition(reference, small_cfg, tmp_path):
    """Two processes' shares (chunks i % 2 == r) in one folder gather to the one-process study."""
    _, ref = reference
    out = str(tmp_path / "mp")
    a = basin.run_study(small_cfg, out, chunk_size=32, progress=False, process_index=0, process_count=2)
    assert a.n == 64  # chunks 0 and 2
    with pytest.raises(ValueError, match="incomplete"):
        basin.load_study(out)
    basin.run_study(small_cfg, out, chunk_size=32, progress=False, process_index=1, process_count=2, resume=True)
    got = basin.load_study(out)
    for k, v in ref.data.items():
        np.testing.assert_array_equal(got.data[k], v, err_msg=k)


@pytest.mark.slow
def test_two_host_devices_identical(reference, tmp_path):
    """2 host devices (shard_map over the batch) in a subprocess write byte-identical files."""
    ref_out, _ = reference
    out = str(tmp_path / "dev2")
    script = textwrap.dedent(
        f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        assert jax.local_device_count() == 2, jax.devices()
        from geoquad_jax import basin
        cfg = basin.BasinConfig(**{SMALL!r})
        basin.run_study(cfg, {out!r}, chunk_size=32, progress=False)
        """
    )
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _files(out) == _files(ref_out)


# ------------------------------------------------------------------------------------------
def test_cli_and_figures(reference, tmp_path, capsys):
    from geoquad_jax import cli

    _, ref = reference
    out = str(tmp_path / "cli")
    argv = [
        "basin",
        "--mode",
        "attitude",
        "--samples",
        "96",
        "--t-final",
        "3",
        "--dt",
        "2e-3",
        "--seed",
        "11",
        "--chunk-size",
        "32",
        "--out",
        out,
        "--no-progress",
        "--omega-max",
        "12",
    ]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "certified regions" in text and "prop1" in text
    for f in basin._plots.FIGURES:
        p = os.path.join(out, f)
        assert os.path.getsize(p) > 1000
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    got = basin.load_study(out)
    np.testing.assert_array_equal(got.data["cls"], ref.data["cls"])
    # the same folder without --resume: refused with a clear message (exit code 2)
    assert cli.main(argv) == 2
    assert "resume" in capsys.readouterr().err
    assert cli.main(argv + ["--resume", "--no-plots"]) == 0
    # a bad option value: a clear message, exit code 2, nothing computed
    with pytest.raises(SystemExit) as ei:  # argparse's type check: usage + one line, exit code 2
        cli.main(["basin", "--samples", "0", "--out", str(tmp_path / "bad"), "--no-progress"])
    assert ei.value.code == 2
    assert "must be a positive integer" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "bad")


def test_bad_config_errors():
    B = basin.BasinConfig
    with pytest.raises(ValueError, match="n_samples"):
        B(n_samples=0)
    with pytest.raises(ValueError, match="mode"):
        B(mode="acrobatic")
    for name in ("psi_tol", "omega_tol", "x_tol", "v_tol", "omega_div"):
        with pytest.raises(ValueError, match=name):
            B(**{name: -1e-3})
    with pytest.raises(ValueError, match="dt"):
        B(dt=0.0)
    with pytest.raises(ValueError, match="whole number"):
        B(t_final=1.0, dt=0.003)
    with pytest.raises(ValueError, match="psi1"):
        B(psi1=1.5)
    with pytest.raises(ValueError, match="sampling"):
        B(sampling="sobol")
    with pytest.raises(ValueError, match="omega_max"):
        B(omega_max=-1.0)
    with pytest.raises(ValueError, match="motor_limit"):
        B(motor_limit=0.0)
    with pytest.raises(ValueError, match="do not match"):
        B(mode="attitude", command=gq.maneuvers.hover())
    with pytest.raises(ValueError, match="dtype"):
        B(dtype="float16")
    with pytest.raises(TypeError, match="BasinConfig"):
        basin.run_study({"mode": "attitude"})
    with pytest.raises(ValueError, match="chunk_size"):
        basin.run_study(B(n_samples=4), None, chunk_size=0)
    with pytest.raises(ValueError, match="gains"):
        B(gains=gq.Gains(kx=1.0, kv=1.0, kR=-1.0, kOmega=1.0))


@pytest.mark.slow
def test_two_processes_jax_distributed(reference, tmp_path):
    """Two local processes under jax.distributed.initialize (127.0.0.1) share one study:
    each takes the chunks i % 2 == rank; the gathered chunk files equal one process's."""
    import socket

    ref_out, ref = reference
    out = str(tmp_path / "dist")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    script = textwrap.dedent(
        f"""
        import sys, jax
        jax.config.update("jax_enable_x64", True)
        jax.distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id=int(sys.argv[1]),
                                   initialization_timeout=120)
        assert jax.process_count() == 2 and jax.local_device_count() == 1
        from geoquad_jax import basin
        cfg = basin.BasinConfig(**{SMALL!r})
        res = basin.run_study(cfg, {out!r}, chunk_size=32, progress=False)
        print("rank", jax.process_index(), "samples", res.n)
        """
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    # the parent's XLA flags (the suite's code generation: the bytes must match the in-process run) without a device count
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(r)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for r in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    assert "rank 0 samples 64" in outs[0][0] and "rank 1 samples 32" in outs[1][0]
    assert sorted(f for f in os.listdir(out) if f.startswith("manifest")) == [
        "manifest.p0of2.json",
        "manifest.p1of2.json",
    ]
    ref_files = _files(ref_out)
    got = _files(out)
    for name in ("chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz"):
        assert got[name] == ref_files[name], name
    gathered = basin.load_study(out)
    for k, v in ref.data.items():
        np.testing.assert_array_equal(gathered.data[k], v, err_msg=k)


def test_regions_agree_with_certificates_module():
    from geoquad_jax import certificates as C

    rng = np.random.default_rng(1)
    psi = rng.uniform(0, 2, 500)
    w = rng.uniform(0, 20, 500)
    p = gq.QuadParams.paper()
    k = gq.Gains.paper(p)
    J = np.asarray(p.J)
    lam = float(np.linalg.eigvalsh(J).max())
    mine = basin.certified_regions("position", psi, w, lam, float(k.kR), 0.7)
    e = np.stack([w, np.zeros(500), np.zeros(500)], axis=1)
    np.testing.assert_array_equal(mine["prop3"], np.asarray(C.prop3_region_contains(psi, e, k.kR, J, 0.7)))
    p1 = basin.certified_regions("attitude", psi, w, lam, float(k.kR), 0.7)["prop1"]
    np.testing.assert_array_equal(p1, np.asarray(C.prop1_contains(psi, e, k.kR, J)))


def test_summary_on_hand_made_results():
    cfg = basin.BasinConfig(mode="position", n_samples=4, sampling="stratified", n_strata=4)
    d = dict(
        cls=np.array([0, 1, 2, 3], np.int8),
        index=np.arange(4),
        weight=np.array([1.0, 3.0, 0.5, 2.0]),
        psi0=np.array([0.1, 0.5, 1.5, 1.9]),
        eomega0=np.array([0.1, 0.2, 3.0, 40.0]),
        bad_set=np.zeros(4, bool),
        t_conv=np.array([1.0, np.nan, np.nan, np.nan]),
        ev0=np.zeros(4),
    )
    s = basin.summarize(basin.StudyResult(config=cfg, data=d))
    assert s["counts"] == {"converged": 1, "not converged": 1, "diverged": 1, "non-finite": 1, "fell": 0}
    assert s["converged_fraction"] == pytest.approx(1.0 / 4.5)  # Haar-weighted, non-finite excluded
    assert s["nonfinite_indices"] == [3]
    r3 = s["regions"]["prop3"]
    assert (r3["certified"], r3["certified_converged"], r3["certified_not_converged"]) == (2, 1, 1)
    assert s["regions"]["prop4"]["certified_diverged_or_nonfinite_indices"] == [2]
    # the paper's gains do not satisfy (27)-(32): the table says so
    assert s["gain_certificate"]["certified"] is False
    assert "do NOT hold" in basin.summary_table(basin.StudyResult(config=cfg, data=d))
    lo, hi = basin.wilson_interval(0.5, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)


@pytest.mark.slow
def test_struct_of_arrays_study_equals_vmap_of_single_sample(small_cfg):
    """The study runs the single-sample rollout batched struct-of-arrays (make_chunk_fn);
    in float64 it must equal jax.vmap of the readable single-sample function to 1e-10 (the
    full horizon: the single-sample function has no lanes; tests/test_lanes.py compares them)."""
    from geoquad_jax.basin import _study

    cfg = small_cfg.replace(dtype="float64", early_decisions=False)
    p, k = _study.cast_params(cfg)
    idx = jnp.arange(16, dtype=jnp.int32)
    soa = jax.jit(_study.make_chunk_fn(cfg, layout="soa"))(idx, p, k)
    ref = jax.jit(jax.vmap(_study.make_sample_fn(cfg), in_axes=(0, None, None), out_axes=-1))(idx, p, k)
    assert sorted(soa) == sorted(ref)
    for name, want in ref.items():
        got, want = np.asarray(soa[name]), np.asarray(want)
        assert got.shape == want.shape, name
        if want.dtype.kind == "f":
            fin = np.isfinite(want)
            np.testing.assert_array_equal(np.isfinite(got), fin, err_msg=name)
            np.testing.assert_allclose(got[fin], want[fin], rtol=1e-10, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(got, want, err_msg=name)
