"""Your vehicle and your gains, everywhere (issue 19): presets, vehicle files, the one option
set of every sub-command, the record every artifact stores, the FELL class, the tuner with a
rotor limit.

Cheap by construction: the JSON / option tests touch no JAX; the closed-loop tests share one
compiled program per (vehicle rotor limit, horizon); the CLI tests run ``geoquad_jax.cli.main``
in-process with tiny sizes.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import basin, vehicles
from geoquad_jax._types import _CF_J_FLU, _FLU_TO_FRD, x_frame_inertia
from geoquad_jax.cli import main

G = 9.81


# --------------------------------------------------------------------------------------
# presets


def test_g_has_a_default():
    p = gq.QuadParams(m=1.0, J=np.eye(3), d=0.2, c_tf=0.01)
    assert float(p.g) == 9.81
    assert float(vehicles.from_dict({"m": 1.0, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01}).params.g) == 9.81


def test_paper_preset_is_section7():
    p = gq.QuadParams.paper(jnp.float64)
    np.testing.assert_array_equal(np.diag(np.asarray(p.J)), [0.0820, 0.0845, 0.1377])
    assert (float(p.m), float(p.d), float(p.c_tf), float(p.g)) == (4.34, 0.315, 8.004e-3, 9.81)
    k, kp = gq.Gains.preset("paper", dtype=jnp.float64), gq.Gains.paper(p)
    for n in vehicles.GAIN_NAMES:
        np.testing.assert_allclose(getattr(k, n), getattr(kp, n), rtol=1e-15)
    # the scaling rule reproduces the paper's gains on the paper's vehicle
    kf = gq.Gains.for_vehicle(p, dtype=jnp.float64)
    for n in vehicles.GAIN_NAMES:
        np.testing.assert_allclose(getattr(kf, n), getattr(kp, n), rtol=1e-15)
    assert vehicles.preset("paper").motor_limit is None


def test_gain_scaling_keeps_the_papers_closed_loop_frequencies():
    """kx/m, kv/m and kR/tr(J), kOmega/tr(J) of Gains.for_vehicle equal the paper's (Section 7)."""
    pp = gq.QuadParams.paper(jnp.float64)
    kp = gq.Gains.paper(pp)
    for name in ("crazyflie", "fdcl"):
        p = gq.QuadParams.preset(name, jnp.float64)
        k = gq.Gains.for_vehicle(p, dtype=jnp.float64)
        np.testing.assert_allclose(float(k.kx) / float(p.m), float(kp.kx) / float(pp.m), rtol=1e-14)
        np.testing.assert_allclose(float(k.kv) / float(p.m), float(kp.kv) / float(pp.m), rtol=1e-14)
        trJ, trJp = float(jnp.trace(p.J)), float(jnp.trace(pp.J))
        np.testing.assert_allclose(float(k.kR) / trJ, float(kp.kR) / trJp, rtol=1e-14)
        np.testing.assert_allclose(float(k.kOmega) / trJ, float(kp.kOmega) / trJp, rtol=1e-14)


def test_fdcl_preset_is_the_authors_configuration():
    v = vehicles.preset("fdcl")
    np.testing.assert_array_equal(v.params.J, np.diag([0.02, 0.02, 0.04]))
    assert (float(v.params.m), float(v.params.d), float(v.params.c_tf)) == (1.95, 0.23, 0.0135)
    np.testing.assert_array_equal(v.gains.kR, [1.6, 1.6, 0.6])
    np.testing.assert_array_equal(v.gains.kOmega, [0.4, 0.4, 0.1])
    assert (float(v.gains.kx), float(v.gains.kv)) == (16.0, 13.0)
    assert v.motor_limit == pytest.approx(2.2 * 1.95 * G / 4)  # thrust-to-weight 2.2 per rotor


def _rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_x_frame_is_the_plus_mixer_in_a_turned_body_frame():
    """An 'x' airframe with arm L (rotors at 45 deg between the body axes) produces, in the
    body frame turned 45 deg about b3, exactly the wrench of eq. (1) with d = L; J maps as a
    tensor (eigenvalues kept).  The rotor order is the preset's: front-left, front-right,
    back-right, back-left, with the yaw signs (-c, +c, -c, +c) of eq. (1)."""
    L, c = 0.046, 0.006
    phis = np.radians([-45.0, 45.0, 135.0, 225.0])  # in the airframe's axes (x forward, y right, z down)
    rng = np.random.default_rng(0)
    p = gq.QuadParams(m=0.03, J=np.eye(3), d=L, c_tf=c)
    Q = _rotz(-math.pi / 4)  # columns: b1' = (e1 - e2)/sqrt 2, b2' = (e1 + e2)/sqrt 2, e3
    np.testing.assert_allclose(Q.T @ np.diag([1.0, 2.0, 3.0]) @ Q, x_frame_inertia(np.diag([1.0, 2.0, 3.0])))
    for _ in range(5):
        f = rng.uniform(0.0, 0.2, 4)
        M = np.zeros(3)
        for fk, phi, sgn in zip(f, phis, (-1.0, 1.0, -1.0, 1.0)):
            r = L * np.array([math.cos(phi), math.sin(phi), 0.0])
            M += np.cross(r, [0.0, 0.0, -fk]) + sgn * c * fk * np.array([0.0, 0.0, 1.0])
        f_mix, M_mix = gq.wrench_from_thrusts(jnp.asarray(f), p)
        np.testing.assert_allclose(float(f_mix), f.sum(), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(M_mix), Q.T @ M, rtol=1e-10, atol=1e-15)
    # the Crazyflie preset: Foerster's tensor (z up) expressed with z down, then turned
    J = np.asarray(gq.QuadParams.crazyflie(jnp.float64).J)
    np.testing.assert_allclose(J, Q.T @ _FLU_TO_FRD @ _CF_J_FLU @ _FLU_TO_FRD @ Q, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(J), np.linalg.eigvalsh(_CF_J_FLU), rtol=1e-12)
    assert float(gq.QuadParams.crazyflie().d) == pytest.approx(0.046)


def _tilts(n_extra=()):
    """Starts at rest at the origin, tilted 90 deg about e1 and about (e1 + e2)/sqrt 2 (batch last),
    then the rotations ``n_extra``."""
    axes = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]) / np.array([[1.0], [math.sqrt(2.0)]])
    Rs = [np.asarray(gq.so3.exp(jnp.asarray(a * math.pi / 2))) for a in axes] + list(n_extra)
    R = np.stack(Rs, -1)
    z = np.zeros((3, R.shape[-1]))
    return gq.State(x=jnp.asarray(z), v=jnp.asarray(z), R=jnp.asarray(R), omega=jnp.asarray(z))


INVERTED = np.diag([1.0, -1.0, -1.0])  # exp(pi hat e1)


@pytest.fixture(scope="module")
def cf_study():
    """The Crazyflie preset, position mode, 7 s at dt = 1e-2 under its rotor limit: one compiled
    rollout with the basin study's summary, batched over starts (reused for the tuned gains)."""
    v = vehicles.preset("crazyflie")
    cfg = basin.BasinConfig(mode="position", n_samples=1, t_final=7.0, dt=1e-2, params=v.params, gains=v.gains)
    p = v.params.astype(jnp.float64)
    run = jax.jit(
        lambda s0, k: gq.rollout(
            cfg.command,
            s0,
            p,
            k,
            basin.basin_summary(cfg),
            dt=cfg.dt,
            n_steps=cfg.n_steps,
            motor_limit=v.motor_limit,
            batch=gq.Batch(layout="vmap"),
        )
    )
    return v, cfg, run


@pytest.mark.slow  # a basin study of the Crazyflie; the vehicle-file CLI study below is in the default tier
def test_crazyflie_recovers_from_90_degrees_and_falls_from_inverted_under_its_rotor_limit(cf_study):
    """The Crazyflie with its preset gains hovers again after a 90-degree tilt under its 0.159 N
    rotor limit (the basin study classes it converged).  Exactly inverted at rest, the thrust of
    eq. (19) is -m g and e_R = e_Omega = 0, so every rotor clips to 0 and it free-falls:
    ||e_x(T)|| = g T^2 / 2, ||e_v(T)|| = g T (analytic); it is classed FELL, where without the
    workspace rule it would be only 'not converged'."""
    v, cfg, run = cf_study
    summ, eN = run(_tilts([INVERTED]), v.gains.astype(jnp.float64))
    summ = jax.tree_util.tree_map(np.asarray, summ)
    cls = basin.classify(summ, cfg.n_steps)
    np.testing.assert_array_equal(cls, [basin.CONVERGED, basin.CONVERGED, basin.FELL])
    assert np.all(summ.flags & gq.FLAG_MOTOR_SATURATED)  # the limit was active: recovery under saturation
    T = cfg.t_final
    np.testing.assert_allclose(float(np.asarray(eN.ex)[2]), G * T**2 / 2, rtol=1e-9)
    np.testing.assert_allclose(float(np.asarray(eN.ev)[2]), G * T, rtol=1e-9)
    assert float(summ.ex0[2]) == 0.0 and float(summ.ev0[2]) == 0.0
    no_rule = summ.replace(outside=np.zeros_like(summ.outside))
    assert basin.classify(no_rule, cfg.n_steps)[2] == basin.NOT_CONVERGED


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "fdcl"])
def test_preset_gains_recover_from_90_degrees_under_the_rotor_limit(name):
    """The paper's and the lab vehicle with their preset gains hover again after a 90-degree tilt
    (position mode, hover at the origin), each rotor clipped to the preset's limit (none for the
    paper's vehicle).  (The Crazyflie: the test above.)"""
    v = vehicles.preset(name)
    p, k = v.params.astype(jnp.float64), v.gains.astype(jnp.float64)
    fin = gq.simulate_batch(
        _tilts(), gq.maneuvers.hover(), p, k, dt=1e-2, t_final=7.0, motor_limit=v.motor_limit, layout="vmap"
    )
    ex = np.linalg.norm(np.asarray(fin.out.ex), axis=0)
    psi = np.asarray(fin.out.Psi)
    assert np.all(ex < 1e-2) and np.all(psi < 1e-4), (name, ex, psi)
    if v.motor_limit is not None:  # the limit was active: this is a recovery under saturation
        assert np.all(np.asarray(fin.flags) & gq.FLAG_MOTOR_SATURATED), fin.flags


# --------------------------------------------------------------------------------------
# vehicle files and the record


BAD_FILES = [
    ({"J": [1, 1, 1], "d": 0.2, "c_tf": 0.01}, "'m'"),
    ({"m": -1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01}, "'m'"),
    ({"m": 1, "J": [1, 1], "d": 0.2, "c_tf": 0.01}, "'J'"),
    ({"m": 1, "J": [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "d": 0.2, "c_tf": 0.01}, "positive definite"),
    ({"m": 1, "J": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]], "d": 0.2, "c_tf": 0.01}, "symmetric"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.0, "c_tf": 0.01}, "'d'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": "x"}, "'c_tf'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "g": -9.81}, "'g'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "frame": "h"}, "'frame'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "motor_limit": 0}, "'motor_limit'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "gains": {"kq": 1}}, "'kq'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "gains": {"kR": [1, 2]}}, "'kR'"),
    ({"m": 1, "J": [1, 1, 1], "d": 0.2, "c_tf": 0.01, "mass": 2}, "'mass'"),
]


@pytest.mark.parametrize("d, needle", BAD_FILES, ids=[n for _, n in BAD_FILES])
def test_bad_vehicle_file_one_line_error_naming_the_field(d, needle, tmp_path, capsys):
    path = tmp_path / "v.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        vehicles.load(str(path))
    # through the CLI: one line, exit code 2, before any computation (certify computes nothing else)
    assert main(["certify", "--vehicle", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("geoquad certify: error: --vehicle") and needle in err[0]


def test_vehicle_file_gains_partly_given_and_x_frame(tmp_path):
    d = {"name": "cf_like", "m": 0.027, "J": [1.4e-5, 1.5e-5, 2.17e-5], "d": 0.046, "c_tf": 0.006}
    d.update(frame="x", motor_limit=0.15, gains={"kR": [0.002, 0.002, 0.001]})
    path = tmp_path / "cf.json"
    path.write_text(json.dumps(d))
    v = vehicles.load(str(path))
    np.testing.assert_allclose(v.params.J, x_frame_inertia(np.diag(d["J"])))
    assert v.params.J[0, 1] != 0  # Jxx != Jyy: the turned tensor has a product of inertia
    np.testing.assert_array_equal(v.gains.kR, [0.002, 0.002, 0.001])
    ref = gq.Gains.for_vehicle(gq.QuadParams(m=0.027, J=v.params.J, d=0.046, c_tf=0.006), dtype=np.float64)
    for n in ("kx", "kv", "kOmega"):
        np.testing.assert_allclose(getattr(v.gains, n), getattr(ref, n), rtol=1e-12)
        assert v.sources[n].startswith("Gains.for_vehicle")
    assert str(path) in v.sources["kR"] and v.motor_limit == 0.15
    # the record is itself a vehicle file: the same vehicle back, exactly
    rec = v.record()
    assert rec["name"] == "cf_like" and "frame" not in rec and json.loads(json.dumps(rec)) == rec
    v2 = vehicles.from_dict(rec)
    for a, b in ((v.params, v2.params), (v.gains, v2.gains)):
        for leaf_a, leaf_b in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(leaf_a, leaf_b)
    assert v2.motor_limit == v.motor_limit


def test_resolve_names_the_source_of_every_gain():
    v = vehicles.resolve("crazyflie", {"kR": 0.004, "kx": None}, motor_limit=None, given_by={"kR": "--kR"})
    assert float(v.gains.kR) == 0.004 and v.motor_limit is None
    assert v.sources["kR"] == "--kR" and v.sources["kx"] == "preset crazyflie"
    assert float(v.gains.kx) == pytest.approx(16 * 0.027)
    rec = v.record()
    assert rec["gains"]["kR"] == 0.004 and rec["motor_limit"] is None and "rotor limit none" in rec["label"]
    assert vehicles.identify(gq.QuadParams.crazyflie()) == "crazyflie"  # float32 copy: still the preset
    assert vehicles.identify(gq.QuadParams(m=1.0, J=np.eye(3), d=0.2, c_tf=0.01)) == "custom"


# --------------------------------------------------------------------------------------
# the FELL class: fell / left the workspace, apart from slow but still converging


def _errors(ex, ev, psi=None):
    n = len(ex)
    f = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
    return basin.StepErrors(
        psi=f(np.full(n, 0.5) if psi is None else psi),
        eomega=f(np.zeros(n)),
        ex=f(ex),
        ev=f(ev),
        omega=f(np.zeros(n)),
        finite=jnp.ones(n, bool),
        flags=jnp.zeros(n, jnp.int32),
    )


def test_fell_rule_on_hand_made_errors():
    """FELL = not converged and, at t_final, a tracked error beyond its initial value plus the
    workspace (x_fall, v_fall); slow samples, and samples that left and came back, stay NOT_CONVERGED."""
    cfg = basin.BasinConfig(mode="position", n_samples=1, x_fall=10.0, v_fall=10.0)
    t = np.linspace(0.0, 1.0, 11)
    cases = {
        "slow": (_errors(5.0 - 4.5 * t, 1.0 - 0.9 * t), basin.NOT_CONVERGED),
        "left and came back": (_errors(3.0 + 20.0 * np.sin(np.pi * t), 0.5 * np.ones(11)), basin.NOT_CONVERGED),
        "ended outside (x)": (_errors(3.0 + 10.5 * t, 0.5 * np.ones(11)), basin.FELL),
        "ended outside (v)": (_errors(np.ones(11), 2.0 + 10.5 * t), basin.FELL),
        "just inside": (_errors(3.0 + 9.99 * t, 2.0 + 9.99 * t), basin.NOT_CONVERGED),
        "converged": (_errors(np.where(t < 0.5, 30.0, 0.0), np.where(t < 0.5, 30.0, 0.0), np.where(t < 0.5, 1, 0)), 0),
    }
    for name, (e, want) in cases.items():
        s = basin.summarize_errors(e, cfg)
        assert int(basin.classify(s, 10)) == want, name
        assert float(s.ex0) == float(e.ex[0]) and float(s.ev0) == float(e.ev[0])
    # velocity mode tracks e_v only: a large final e_x alone is not a fall there
    vcfg = basin.BasinConfig(mode="velocity", n_samples=1)
    assert int(basin.classify(basin.summarize_errors(cases["ended outside (x)"][0], vcfg), 10)) == basin.NOT_CONVERGED
    assert int(basin.classify(basin.summarize_errors(cases["ended outside (v)"][0], vcfg), 10)) == basin.FELL
    assert basin.CLASS_NAMES[basin.FELL] == "fell" and (basin.CONVERGED, basin.NONFINITE) == (0, 3)


# --------------------------------------------------------------------------------------
# a non-paper vehicle through every sub-command; the vehicle and gains in every artifact


def _check_record(rec, name, gains=None, motor_limit="any"):
    assert rec["schema"] == vehicles.SCHEMA and rec["name"] == name and name in rec["label"]
    for n, want in (gains or {}).items():
        np.testing.assert_allclose(rec["gains"][n], want, rtol=1e-12)
    if motor_limit != "any":
        assert rec["motor_limit"] == motor_limit
    assert set(rec["sources"]) == {"kx", "kv", "kR", "kOmega", "motor_limit"}


@pytest.fixture(scope="module")
def custom_vehicle(tmp_path_factory):
    """A vehicle file of the issue's Crazyflie-class vehicle, with one gain of its own."""
    d = {"name": "cf_issue19", "m": 0.027, "J": [1.4e-5, 1.4e-5, 2.17e-5], "d": 0.046, "c_tf": 0.006}
    d.update(motor_limit=0.15, gains={"kOmega": 6e-4})
    path = tmp_path_factory.mktemp("veh") / "cf_issue19.json"
    path.write_text(json.dumps(d))
    return str(path), d


def test_certify_partial_gains_say_where_each_came_from(tmp_path, capsys):
    """Issue 23: `certify --paper --kx 200` used to mix given and paper gains silently."""
    out = tmp_path / "c"
    assert main(["certify", "--paper", "--kx", "200", "--scale", "none", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "kx: --kx; kv, kR, kOmega: preset paper" in text and "kx = 200," in text
    c = json.load(open(out / "certificate.json"))
    assert c["gains"] == {"kx": 200.0, "kv": 5.6 * 4.34, "kR": 8.81, "kOmega": 2.54}
    _check_record(c["vehicle"], "paper", c["gains"], motor_limit=None)
    assert c["vehicle"]["sources"]["kx"] == "--kx" and c["vehicle"]["sources"]["kv"] == "preset paper"


def test_certify_with_a_vehicle_file(custom_vehicle, tmp_path, capsys):
    path, d = custom_vehicle
    out = tmp_path / "c"
    assert main(["certify", "--vehicle", path, "--kR", "0.003", "--scale", "none", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "vehicle cf_issue19" in text and "rotor limit 0.15 N" in text
    c = json.load(open(out / "certificate.json"))
    _check_record(c["vehicle"], "cf_issue19", {"kR": 0.003, "kOmega": 6e-4, "kx": 16 * 0.027}, motor_limit=0.15)
    assert c["vehicle"]["J"] == np.diag(d["J"]).tolist() and c["vehicle"]["sources"]["kR"] == "--kR"
    assert c["rotor_limit"]["motor_limit"] == 0.15 and c["B"] == pytest.approx(1.01 * 0.027 * G)


@pytest.mark.slow
def test_maneuver_with_a_preset_vehicle(tmp_path, capsys):
    out = tmp_path / "m"
    argv = ["maneuver", "paper", "--vehicle", "fdcl", "--t-final", "0.04", "--dt", "1e-2", "--format", "png,svg"]
    assert main(argv + ["--out", str(out)]) == 0
    rep = json.load(open(out / "maneuver_paper.json"))
    _check_record(rep["vehicle"], "fdcl", {"kx": 16.0, "kR": [1.6, 1.6, 0.6]}, motor_limit=2.2 * 1.95 * G / 4)
    assert "--vehicle fdcl" in rep["command"] and "--format png,svg" in rep["command"]
    svg = (out / "maneuver_paper.svg").read_text()
    assert "vehicle fdcl" in svg and (out / "maneuver_paper.png").stat().st_size > 1000


@pytest.mark.slow  # a study compile; the vehicle file through the CLI: test_certify_with_a_vehicle_file
def test_basin_with_a_vehicle_file(custom_vehicle, tmp_path, capsys):
    path, d = custom_vehicle
    out = tmp_path / "b"
    argv = ["basin", "--mode", "attitude", "--samples", "8", "--t-final", "0.2", "--dt", "0.05", "--chunk-size", "8"]
    argv += ["--integrator", "euler"]  # what is recorded does not depend on the integrator
    argv += ["--host-devices", "1", "--no-progress", "--vehicle", path, "--kx", "0.5", "--format", "svg"]
    assert main(argv + ["--out", str(out)]) == 0
    man = json.load(open(out / "manifest.json"))
    _check_record(man["vehicle"], "cf_issue19", {"kx": 0.5, "kOmega": 6e-4}, motor_limit=0.15)
    assert man["vehicle"]["sources"]["kx"] == "--kx" and path in man["vehicle"]["sources"]["kOmega"]
    assert man["config"]["params"]["m"] == 0.027 and man["config"]["motor_limit"] == 0.15
    summary = (out / "summary.txt").read_text()
    assert "vehicle cf_issue19" in summary and "kx = 0.5" in summary and "rotor limit 0.15 N" in summary
    assert "fell=" in summary
    for f in basin._plots.FIGURES:
        svg = (out / f.replace(".png", ".svg")).read_text()
        assert "vehicle cf_issue19" in svg and "rotor limit 0.15 N" in svg and "[0, 20] rad/s" in svg
    # run_study(..., out=DIR) writes the same summary.txt the CLI printed (one writer)
    res = basin.load_study(str(out))
    assert summary.strip().splitlines()[0] == basin.summary_table(res).splitlines()[0]


@pytest.fixture(scope="module")
def falsified(tmp_path_factory):
    """A falsifier run with a non-paper vehicle, its own kR and a non-default command (position
    mode, --heading-tol), 2 starts x 2 iterations over a 0.2 s horizon (nothing converges in
    0.2 s: every worst start is a failure, 'not converged')."""
    out = tmp_path_factory.mktemp("falsify")
    argv = ["falsify", "--mode", "position", "--region", "box", "--angle-max", "120", "--omega-max", "5"]
    argv += ["--starts", "2", "--iterations", "2", "--t-final", "0.2", "--dt", "0.05", "--heading-tol", "0.1"]
    argv += ["--vehicle", "crazyflie", "--kR", "0.003", "--format", "svg", "--out", str(out)]
    assert main(argv) == 0
    return out, json.load(open(out / "result.json"))


@pytest.mark.slow
def test_falsify_with_a_preset_vehicle(falsified):
    out, r = falsified
    ml = vehicles.PRESETS["crazyflie"].motor_limit
    _check_record(r["vehicle"], "crazyflie", {"kR": 0.003}, motor_limit=ml)
    assert r["config"]["params"]["m"] == 0.027 and r["config"]["gains"]["kR"] == 0.003
    assert r["config"]["motor_limit"] == ml and r["config"]["command"][0]["heading_tol"] == 0.1
    svg = (out / "falsify.svg").read_text()
    assert "vehicle crazyflie" in svg and "kR = 0.003" in svg and "||Omega(0)|| &lt;= 5 rad/s" in svg


@pytest.mark.slow
def test_falsifier_replay_of_a_non_paper_vehicle_reproduces_the_failure(falsified, capsys):
    """Every replay line carries the vehicle, gains, command, rotor limit and dtype of the run:
    the Python snippet and ``--replay`` both reproduce the stored failure's class and start
    (Psi(0), ||e_Omega(0)||).  (The snippet used to rebuild the paper's vehicle and gains, and
    --replay refused the --heading-tol command.)"""
    out, r = falsified
    w = r["worst"][0]
    assert w["class_name"] != "converged"
    snippet = w["replay"]
    for text in ("m=0.027", "kR=0.003", "heading_tol=0.1", f"motor_limit={r['config']['motor_limit']!r}"):
        assert text in snippet, text
    assert "dtype='float32'" in snippet and "integrator='rk4'" in snippet and "COMMAND" not in snippet
    ns: dict = {}
    exec(snippet.replace("print(", "_out = ("), ns)  # noqa: S102  (the snippet the tool prints, run as printed)
    got = ns["_out"]
    assert got["class"] == w["class"] and got["class_name"] == w["class_name"]
    np.testing.assert_allclose(got["psi0"], w["psi0"], rtol=1e-6)
    np.testing.assert_allclose(got["eomega0"], w["eomega0"], rtol=1e-6)
    # the command line: the same class and start, the vehicle named
    capsys.readouterr()
    assert main(["falsify", "--replay", f"{out / 'result.json'}:0"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["stored_class"] == w["class_name"] == rep["class_name"]
    np.testing.assert_allclose([rep["psi0"], rep["eomega0"]], [w["psi0"], w["eomega0"]], rtol=1e-6)
    assert "vehicle crazyflie" in rep["vehicle"] and "kR = 0.003" in rep["vehicle"]
    assert rep["final_ex"] == pytest.approx(got["final_ex"], rel=1e-6)


@pytest.mark.slow
def test_tune_with_motor_limit_tuned_gains_do_not_fall(cf_study, tmp_path, capsys):
    """`geoquad tune --vehicle crazyflie --motor-limit F`: every training and evaluation rollout
    clips the rotors; the result reports the rotor thrusts against the limit, and the tuned
    gains, re-simulated under the limit from 90-degree tilts, hover again (do not fall)."""
    ml = vehicles.PRESETS["crazyflie"].motor_limit  # the preset's: the compiled re-simulation of cf_study
    out = tmp_path / "t"
    argv = ["tune", "--task", "hover", "--vehicle", "crazyflie", "--motor-limit", repr(ml), "--hover-n", "2"]
    argv += ["--max-deg", "60", "--t-final", "1", "--dt", "0.02", "--iterations", "2", "--no-figures"]
    assert main(argv + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "rotor thrust, held-out rollouts, tuned gains: demanded" in text
    r = json.load(open(out / "result.json"))
    _check_record(r["vehicle"], "crazyflie", motor_limit=ml)
    assert r["vehicle"]["sources"]["motor_limit"] == "--motor-limit" and r["config"]["motor_limit"] == ml
    for which in ("initial", "tuned"):
        fz = r["rotor_feasibility"][which]
        lim = fz["limited"]
        assert fz["motor_limit"] == ml and lim["fell"] == 0 and lim["instances"] == 2
        assert 0.0 <= lim["rotor_thrust_min"] and lim["rotor_thrust_max"] <= ml * (1 + 1e-6)  # clipped
        dm = fz["demand"]
        assert dm["feasible"] == (dm["rotor_thrust_min"] >= 0 and dm["rotor_thrust_max"] <= ml)
    k = gq.Gains(**{n: jnp.asarray(v, jnp.float64) for n, v in r["tuned"]["gains"].items()})
    assert float(k.kR) != pytest.approx(float(vehicles.preset("crazyflie").gains.kR), rel=1e-9)  # it moved
    _, cfg, run = cf_study
    summ, _ = run(_tilts(), k)
    summ = jax.tree_util.tree_map(np.asarray, summ)
    np.testing.assert_array_equal(basin.classify(summ, cfg.n_steps), [basin.CONVERGED, basin.CONVERGED])
    assert np.all(summ.flags & gq.FLAG_MOTOR_SATURATED)
