"""--task basin (geoquad_tuning.basin_task): the surrogate's gradient, an ascent step, the CLI checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax.cli import UsageExit, main
from geoquad_tuning import basin_task as BT
from geoquad_tuning.loss import gains_to_theta


@pytest.mark.slow  # reverse mode through a basin rollout: one ~40 s compile
def test_surrogate_gradient_matches_float64_finite_difference():
    cfg = BT.BasinTaskConfig(motor_limit=15.0, t_final=0.2, dt=1e-2, n_train=4, tail=0.5, tau=2.0)
    s0, P = BT.basin_samples(cfg, "train", dtype=jnp.float64)
    S = BT.make_surrogate(cfg, remat=False, layout="vmap")
    p = gq.QuadParams.paper(jnp.float64)
    th = gains_to_theta(gq.Gains.paper(p), dtype=jnp.float64)
    f = jax.jit(lambda t: S(t, s0, P)[0])
    g = jax.jit(jax.grad(f))(th)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0
    h = 1e-6
    fd = np.array([(float(f(th + h * e)) - float(f(th - h * e))) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-4, atol=1e-8)
    # the rotor limit is active on this case at t = 0 (the clip is exercised, not bypassed)
    step = gq.make_step(BT.default_command("attitude"), cfg.dt)
    out, _, _ = jax.vmap(lambda s: step.sample(s, 0, p, gq.Gains.paper(p)), in_axes=-1)(s0)
    thrusts = jax.vmap(lambda f_, M_: gq.thrusts_from_wrench(f_, M_, p))(out.f, out.M)
    assert np.any(np.asarray(thrusts) > cfg.motor_limit) or np.any(np.asarray(thrusts) < 0)


@pytest.mark.slow
def test_two_adam_steps_increase_the_training_surrogate():
    cfg = BT.BasinTaskConfig(motor_limit=15.0, t_final=1.5, dt=1e-2, n_train=8, n_val=2, iterations=2, lr=0.1)
    res = BT.tune_basin(cfg, progress=False, layout="vmap")
    tr = res["history"]["train"]
    assert np.all(np.isfinite(tr)) and tr[-1] > tr[0]


@pytest.mark.parametrize(
    "argv, code",
    [
        (["tune", "--task", "basin"], 2),  # no --motor-limit
        (["tune", "--task", "basin", "--motor-limit", "none"], 2),  # no rotor limit (the paper's vehicle has none)
        (["tune", "--task", "basin", "--motor-limit", "15", "--t-final", "1", "--dt", "0.3"], 2),  # not a whole number
    ],
)
def test_cli_task_basin_validates(argv, code, tmp_path, capsys):
    assert main(argv + ["--out", str(tmp_path / "o")]) == code
    assert "error" in capsys.readouterr().err


def test_cli_task_basin_rejects_bad_limit(tmp_path):
    with pytest.raises(UsageExit):
        main(["tune", "--task", "basin", "--motor-limit", "-3", "--out", str(tmp_path)])
