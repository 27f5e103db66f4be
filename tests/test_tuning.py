"""The tuner: loss gradients (forward vs finite differences vs reverse), finiteness from a
near-180 deg attitude, loss decrease, certified mode stays certified.

Short horizons and the Euler integrator keep compile time low; the identities tested do not
depend on the integrator."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_tuning import loss as L
from geoquad_tuning import optimize as O
from geoquad_tuning import scenarios as S

DT = 2.5e-3
INTEG = "euler"


@pytest.fixture(scope="module")
def task():
    groups = [
        # 5 instances that differ in command params (speeds), mass and inertia (robust = 0.2)
        S.circle_group((1.0, 1.5, 2.0, 2.5, 3.0), t_final=0.25, robust=0.2, seed=3),
        S.hover_group(fixed_angles=[179.0], t_final=0.25),  # near-180 deg initial attitude error
    ]
    f = L.make_task_loss(groups, DT, L.Weights(), integrator=INTEG)
    data = L.task_data(groups, jnp.float64)
    theta = L.gains_to_theta(gq.Gains.paper(), dtype=jnp.float64)
    vg = jax.jit(L.make_value_and_grad(f, "forward"))
    val, grad, aux = vg(theta, data)
    return dict(groups=groups, f=f, data=data, theta=theta, val=val, grad=grad, aux=aux)


@pytest.mark.slow  # the task's forward-mode compile (~45 s); gradients of simulate: tests/test_simulate.py
def test_forward_gradient_matches_central_differences(task):
    f, data, theta = task["f"], task["data"], task["theta"]
    prim = jax.jit(lambda th: f(th, data)[0])
    h = 1e-5
    fd = np.array([(float(prim(theta.at[i].add(h))) - float(prim(theta.at[i].add(-h)))) / (2 * h) for i in range(4)])
    g = np.asarray(task["grad"])
    assert float(prim(theta)) == pytest.approx(float(task["val"]), rel=1e-12)
    rel = np.abs(g - fd) / np.max(np.abs(fd))
    assert np.all(rel < 1e-5), (g, fd, rel)


@pytest.mark.slow
def test_gradients_finite_from_near_180_degrees(task):
    # the task includes a hover recovery from 179 deg; its loss and all four sensitivities are finite
    # (and the central-difference test above checks them on the same task)
    assert np.all(np.isfinite(np.asarray(task["grad"])))
    assert np.all(np.isfinite(np.asarray(task["aux"]["hover"])))
    assert np.all(np.abs(np.asarray(task["grad"])) > 0)


@pytest.mark.slow
def test_jacfwd_equals_jacrev(task):
    fr = L.make_task_loss(task["groups"], DT, L.Weights(), remat=True, integrator=INTEG)
    vr = jax.jit(L.make_value_and_grad(fr, "reverse"))
    val, grad, _ = vr(task["theta"], task["data"])
    assert float(val) == pytest.approx(float(task["val"]), rel=1e-12)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(task["grad"]), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_struct_of_arrays_loss_equals_vmap(task):
    """Groups are batched struct-of-arrays (the single-instance step transformed) or with jax.vmap;
    in float64 the loss, per-instance aux and forward-mode gradient of the two layouts agree.  The
    fixture's circle group has 5 instances that differ in command params (speeds), mass and inertia;
    "auto" ran the fixture with vmap (instances x parameters below AUTO_SOA_MIN_WORK)."""
    g = task["groups"][0]
    assert g.size == 5
    m = np.asarray(g.params.m)
    J = np.asarray(g.params.J)
    assert len(set(np.round(m, 9))) == 5 and len({tuple(np.round(np.diag(j), 9)) for j in J}) == 5
    assert all(gr.size * task["theta"].shape[0] < L.AUTO_SOA_MIN_WORK for gr in task["groups"])
    f_s = L.make_task_loss(task["groups"], DT, L.Weights(), integrator=INTEG, layout="soa")
    val, grad, aux = jax.jit(L.make_value_and_grad(f_s, "forward"))(task["theta"], task["data"])
    np.testing.assert_allclose(val, task["val"], rtol=1e-10)
    np.testing.assert_allclose(grad, task["grad"], rtol=1e-9, atol=1e-14)
    assert np.shape(aux["circle"]) == (5,) and len(set(np.round(np.asarray(aux["circle"]), 12))) == 5
    for name in task["aux"]:
        np.testing.assert_allclose(aux[name], task["aux"][name], rtol=1e-10, err_msg=name)
    with pytest.raises(ValueError, match="layout"):
        L.make_task_loss(task["groups"], DT, layout="aos")


def test_auto_grad_mode_rule():
    assert O.resolve_grad_mode("auto", 4, 10_000) == "forward"
    assert O.resolve_grad_mode("auto", 12, 3) == "forward"
    assert O.resolve_grad_mode("auto", 12, 256) == "reverse"
    assert O.resolve_grad_mode("forward", 12, 256) == "forward"
    with pytest.raises(ValueError, match="grad_mode"):
        O.resolve_grad_mode("sideways", 4, 1)


def test_theta_gain_maps():
    k = gq.Gains(jnp.array([1.0, 2.0, 3.0]), 4.0, 5.0, jnp.array([6.0, 7.0, 8.0]))
    th = L.gains_to_theta(k, per_axis=True)
    assert th.shape == (12,)
    k2 = L.theta_to_gains(th)
    np.testing.assert_allclose(np.asarray(k2.kOmega), [6.0, 7.0, 8.0], rtol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        L.theta_to_gains(jnp.zeros(5))
    with pytest.raises(ValueError, match="per_axis"):
        L.gains_to_theta(k)


@pytest.mark.slow
def test_tuner_lowers_loss(task):
    # 8 Adam iterations on the short circle from DiffTune's starting gains (kx = 16, kv = 5.6):
    # the training loss drops by at least 25 %
    groups = [S.circle_group((2.0,), t_final=0.25)]
    th0 = L.gains_to_theta(gq.Gains.paper(mass_scaled=False), dtype=jnp.float64)
    cfg = O.TuneConfig(iterations=8, lr=0.2, warmup=1, integrator=INTEG, progress=False)
    res = O.tune(th0, groups, None, cfg)
    l0 = res.history["loss"][0]
    assert res.train_loss < 0.75 * l0, (l0, res.train_loss)
    assert np.all(np.isfinite(res.theta))


@pytest.mark.slow
def test_certified_mode_never_returns_negative_margin():
    groups = [S.hover_group(fixed_angles=[30.0], t_final=0.05)]
    th0 = L.gains_to_theta(gq.Gains.paper(), dtype=jnp.float64)
    cfg = O.TuneConfig(
        iterations=4, lr=0.3, warmup=1, integrator=INTEG, progress=False, certified=True, psi1=0.05, dt=1e-4
    )
    res = O.tune(th0, groups, None, cfg)
    assert res.margin > 0
    assert min(res.history["margin"]) > 0
    assert res.config["start_scale"] > 1  # the paper's gains were moved into the certified set


def test_cli_tune_refuses_bad_options_before_compiling(tmp_path, capsys):
    """The tune CLI's error paths: a one-line usage error naming the option, exit 2, nothing
    written (the end-to-end run is in the slow tier)."""
    from geoquad_jax.cli import main

    out = str(tmp_path / "tune")
    for argv, what in (
        (["--iterations", "0"], "iterations"),
        (["--lr", "nan"], "--lr"),
        (["--speed", "1e30"], "speed"),
    ):
        try:
            rc = main(["tune", *argv, "--out", out])
        except SystemExit as exc:  # argparse's usage errors
            rc = exc.code
        assert rc == 2, argv
        assert what in capsys.readouterr().err.strip().splitlines()[-1]
    assert not os.path.exists(out) or not os.listdir(out)


@pytest.mark.slow
def test_cli_tune_writes_results_and_figures(tmp_path, capsys):
    """`geoquad tune` end to end on a tiny hover task (with the ES baseline): the tuned training
    loss is not above the initial one, the ES ran at the same rollout budget, files written."""
    import json

    from geoquad_jax.cli import main

    out = str(tmp_path / "tune")
    rc = main(
        [
            "tune",
            "--task",
            "hover",
            "--hover-n",
            "2",
            "--max-deg",
            "120",
            "--t-final",
            "0.2",
            "--dt",
            "0.01",
            "--iterations",
            "4",
            "--lr",
            "0.2",
            "--es",
            "--out",
            out,
        ]
    )
    assert rc == 0
    r = json.load(open(f"{out}/result.json"))
    assert r["tuned"]["train_loss"] <= r["initial"]["train_loss"]
    assert all(np.all(np.asarray(v) > 0) for v in r["tuned"]["gains"].values())
    assert r["es"]["budget_rollouts"] == r["history"]["rollouts"][-1] == 2 * len(r["history"]["iter"])
    for name in ("loss.png", "gains.png", "tracking_heldout.png", "grad_vs_es.png"):
        assert (tmp_path / "tune" / name).stat().st_size > 1000, name
    assert "ES baseline" in capsys.readouterr().out
