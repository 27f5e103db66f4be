"""No wrong answers (issue 23): each defect of the second QA pass as a test that fails on the
code before the fix.  Most need no rollout; the two that simulate use a few steps.

Certificates that validate their inputs (and never present NaN as a verdict), the state
checked after the cast to the rollout dtype, Haar weights of many strata, the tuner's library
entry points, commands with interpolation and branches (Taylor-mode fallback), honest
artifacts (strict JSON, the whole command line, non-finite runs), size guards and the
smaller input checks.
"""

from __future__ import annotations

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _shared import HOVER, HOVER_DT, HOVER_STEPS, HOVER_T
from jax import lax

import geoquad_jax as gq
from geoquad_jax import basin
from geoquad_jax import certificates as C
from geoquad_jax.cli import main

P = gq.QuadParams.paper()
K = gq.Gains.paper(P)
MG = 4.34 * 9.81


def _strict_loads(text):
    """json.loads that refuses NaN / Infinity (what strict parsers do)."""

    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


# ------------------------------------------------------------------------------------------
# 1. certificates validate their inputs


def test_prop6_negative_gain_is_refused():
    # was: certified=True with margin +2273.5
    with pytest.raises(ValueError, match="gains.kv"):
        C.prop6_certificate(K.replace(kv=-24.3), P)


@pytest.mark.parametrize(
    "kw, needle",
    [
        (dict(gains=K.replace(kx=0.0)), "gains.kx"),
        (dict(gains=K.replace(kR=-1.0)), "gains.kR"),
        (dict(gains=K.replace(kOmega=jnp.array([1.0, jnp.inf, 2.0]))), "gains.kOmega"),
        (dict(params=P.replace(J=-P.J)), "params.J"),
        (dict(params=P.replace(m=jnp.asarray(0.0))), "params.m"),
        (dict(B=math.inf), "B"),
        (dict(B=math.nan), "B"),
        (dict(ev0_norm=math.nan), "ev0_norm"),
        (dict(ev0_norm=-1.0), "ev0_norm"),
        (dict(psi1=math.nan), "psi1"),
    ],
)
def test_prop3_bad_inputs_raise(kw, needle):
    # was: margin NaN (or -inf) and nothing raised
    args = dict(gains=K, params=P)
    args.update(kw)
    g, p = args.pop("gains"), args.pop("params")
    with pytest.raises(ValueError, match=needle):
        C.prop3_certificate(g, p, **args)


def test_B_the_hypotheses_exclude_is_an_error():
    # eq. (25): ||-m g e3 + m xd''|| >= m (g - ||xd''||), so B <= m (g - accel_max) is impossible;
    # the default accel_max = 0 is hover, where (25) needs B > m g.  Was: certified with B = 1e-300.
    for fn in (C.prop3_certificate, C.prop6_certificate):
        with pytest.raises(ValueError, match="B = 1e-300"):
            fn(K, P, B=1e-300)
        with pytest.raises(ValueError, match="accel_max"):
            fn(K, P, B=0.99 * MG)
    # a command that accelerates (up to 5 m/s^2) admits a smaller B
    assert C.min_B(P, 5.0) == pytest.approx(4.34 * (9.81 - 5.0), rel=1e-12)
    jax.eval_shape(lambda: C.prop3_certificate(K, P, B=0.99 * MG, accel_max=5.0))  # checks pass (nothing runs)
    with pytest.raises(ValueError, match="accel_max"):
        C.prop3_certificate(K, P, accel_max=-1.0)


def test_traced_bad_inputs_give_not_certified_never_nan():
    """Under jit Python cannot raise: the margin is -inf (documented), valid False."""

    def both(kv, B, ev0, amax=0.0):
        c3 = C.prop3_certificate(K.replace(kv=kv), P, B=B, ev0_norm=ev0, accel_max=amax)
        m6 = C.prop6_certificate(K.replace(kv=kv), P, B=B, accel_max=amax).margin
        grad = jax.grad(lambda k_: C.prop3_certificate(K.replace(kv=k_), P, B=B, ev0_norm=ev0).margin)(kv)
        return c3, m6, grad

    f = jax.jit(both)
    for kv, B, ev0 in ((-24.3, 43.0, 0.0), (24.3, 1e-300, 0.0), (24.3, jnp.inf, 0.0), (24.3, 43.0, jnp.nan)):
        c, m6, grad = f(kv, B, ev0)
        assert float(c.margin) == -math.inf and not bool(c.valid) and not c.certified
        assert float(m6) == -math.inf or math.isnan(ev0)  # (Prop. 6 has no e_v(0))
        assert float(grad) == 0.0  # finite: the invalid inputs are replaced before any arithmetic
    # the valid case is unchanged (the paper's margin, test_certificates holds it against brute force)
    c, m6, grad = f(24.304, 43.0, 0.0)
    assert bool(c.valid) and -1.7e6 < float(c.margin) < -1.5e6
    assert float(m6) == pytest.approx(2.0083 - 4 * 43.0**2 / (24.304 * (1 - math.sqrt(0.75))), rel=1e-4)
    assert np.isfinite(float(grad)) and float(grad) != 0.0
    # a B below m g is valid for a command that accelerates (B > m (g - accel_max))
    c, m6, _ = f(24.304, 0.99 * MG, 0.0, 5.0)
    assert bool(c.valid) and np.isfinite(float(c.margin)) and np.isfinite(float(m6))
    assert float(f(24.304, 0.99 * MG, 0.0, 0.0)[0].margin) == -math.inf


def test_overflowing_margin_is_not_a_verdict():
    big = gq.Gains(1e300, 1e300, 1e300, 1e300)
    # certify_scale evaluates the certificate at lam = 1 first does not stop at a NaN (was: lam = 2.0 with margin nan)
    with pytest.raises(ValueError, match="cannot be evaluated"):
        C.certify_scale(big, P)
    lam, cert = C.certify_scale(K, P, B=1e300)  # (ev0_norm = 1e300 takes the same path: margins -inf)
    assert lam == math.inf and cert is None


def test_cli_certify_refuses_excluded_B(capsys):
    # was: a warning, then "verdict: CERTIFIED" and exit 0
    assert main(["certify", "--paper", "--B", "1e-300", "--scale", "none"]) == 2
    io = capsys.readouterr()
    assert "CERTIFIED" not in io.out and "B = 1e-300" in io.err


def test_cli_certify_no_nan_scale(tmp_path, capsys):
    # was: "certifying scale ... lam = 2 ... (margin nan)" and exit 0
    assert main(["certify", "--paper", "--B", "1e300", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert " nan" not in out and "lam = 2 " not in out and "no factor" in out
    d = _strict_loads((tmp_path / "certificate.json").read_text())
    assert d["certificate"]["margin"] is None and d["nonfinite_values"]["certificate.margin"] == "-inf"
    big = ["--kx", "1e300", "--kv", "1e300", "--kR", "1e300", "--kOmega", "1e300"]
    assert main(["certify", *big]) == 2
    io = capsys.readouterr()
    assert "cannot be evaluated" in io.err and "CERTIFIED" not in io.out


# ------------------------------------------------------------------------------------------
# 2. the state is validated after the cast to the rollout dtype


def _s0_overflow(batch=None):
    v = np.array([1e300, 0.0, 0.0])
    if batch is None:
        return gq.State(x=jnp.zeros(3, jnp.float32), v=v, R=jnp.eye(3, dtype=jnp.float32), omega=jnp.zeros(3))
    return gq.State(
        x=jnp.zeros((3, batch), jnp.float32),
        v=np.stack([v] * batch, -1),
        R=jnp.stack([jnp.eye(3, dtype=jnp.float32)] * batch, -1),
        omega=jnp.zeros((3, batch)),
    )


def test_state_overflowing_the_cast_is_refused():
    # was: ran, and the saved state held inf
    with pytest.raises(ValueError, match=r"s0\.v"):
        gq.simulate(_s0_overflow(), gq.maneuvers.hover(), P, K, dt=0.01, t_final=0.02)
    with pytest.raises(ValueError, match=r"s0\.v"):
        gq.simulate_batch(_s0_overflow(2), gq.maneuvers.hover(), P, K, dt=0.01, t_final=0.02)


# ------------------------------------------------------------------------------------------
# 3. stratified sampling with many strata


def test_stratified_weights_of_many_strata_float32():
    big = basin.BasinConfig(n_samples=100000, sampling="stratified", n_strata=100000, dtype="float32")
    idx = np.concatenate([np.arange(32), np.arange(32, 100000, 3121)])  # the lowest strata, then all of [0, pi]
    ic = basin.sample_initial_conditions(big, idx)
    w = np.asarray(ic.weight, np.float64)
    th = np.asarray(ic.theta, np.float64)
    assert np.all(w[th > 0] > 0)  # was: 0 in float32 (1 - cos theta), hence a NaN fraction
    # 1 - cos theta = 2 sin^2(theta / 2), to float32 precision even where 1 - cos rounds to 0
    np.testing.assert_allclose(w, 2 * np.sin(th / 2) ** 2, rtol=1e-5)


def test_fraction_is_never_nan():
    with pytest.raises(ValueError, match="weights"):
        basin.weighted_fraction([True, False], [0.0, 0.0])
    with pytest.raises(ValueError, match="weights"):
        basin.weighted_fraction([True, False], [1.0, np.nan])
    # fewer samples than strata: the strata above the samples would be empty (a fraction of
    # small angles only, labelled Haar-weighted)
    with pytest.raises(ValueError, match="n_strata"):
        basin.BasinConfig(n_samples=4, sampling="stratified", n_strata=100000)


# ------------------------------------------------------------------------------------------
# 4. the tuner's library entry points check what the CLI checks


@pytest.mark.parametrize(
    "kw, needle",
    [
        (dict(optimizer="lbfgs"), "optimizer"),
        (dict(lr=math.nan), "lr"),
        (dict(lr=-0.1), "lr"),
        (dict(iterations=0), "iterations"),
        (dict(iterations=2.5), "iterations"),
        (dict(psi1=1.5), "psi1"),
        (dict(dt=0.0), "dt"),
        (dict(grad_mode="sideways"), "grad_mode"),
    ],
)
def test_tune_config_validates(kw, needle):
    from geoquad_tuning.optimize import TuneConfig

    with pytest.raises(ValueError, match=needle):
        TuneConfig(**kw)


def test_make_task_and_es_search_validate():
    from geoquad_tuning.optimize import es_search
    from geoquad_tuning.scenarios import make_task

    for speed in (math.nan, -1.0, 0.0, 1e30):  # 1e30: the command overflows (was: NaN thrust, exit 0)
        with pytest.raises(ValueError, match="speed"):
            make_task("circle", speed)
    with pytest.raises(ValueError, match="robust"):
        make_task("hover", robust=1.5)
    theta0 = jnp.log(jnp.asarray([69.44, 24.304, 8.81, 2.54]))
    for pop in (0, 1, 3):  # was: IndexError for 0 (checked before the task is looked at)
        with pytest.raises(ValueError, match="popsize"):
            es_search(theta0, [], 100, popsize=pop, dt=0.01)


def test_cli_tune_speed_overflow(tmp_path, capsys):
    argv = ["tune", "--task", "circle", "--speed", "1e30", "--iterations", "1", "--t-final", "0.02", "--dt", "0.01"]
    assert main(argv + ["--no-figures", "--out", str(tmp_path)]) == 2
    assert "speed" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# 5. commands users write: interpolation and branches

KNOTS = jnp.array([0.0, 1.0, 2.5, 4.0])
WAY = jnp.array([[0.0, 2.0, 1.0, 3.0], [0.0, -1.0, 1.0, 1.0], [0.0, 0.0, -0.5, -1.0]])


def interp_xd(t):
    return jax.vmap(lambda w: jnp.interp(t, KNOTS, w))(WAY)


def cond_xd(t):
    # C^1 piecewise: t^3 / 3 before t = 1, then the tangent line continued by a quadratic
    return lax.cond(
        t < 1.0, lambda s: jnp.stack([s**3 / 3, s, 0 * s]), lambda s: jnp.stack([s**2 - s + 1 / 3, s, 0 * s]), t
    )


def where_xd(t):
    return jnp.where(t < 1.0, jnp.stack([t**3 / 3, t, 0 * t]), jnp.stack([t**2 - t + 1 / 3, t, 0 * t]))


def switch_xd(t):
    i = jnp.clip(jnp.floor(t), 0, 1).astype(jnp.int32)
    return lax.switch(
        i, [lambda s: jnp.stack([s**3 / 3, s, 0 * s]), lambda s: jnp.stack([s**2 - s + 1 / 3, s, 0 * s])], t
    )


def piecewise_x(t):
    return jnp.piecewise(t, [t < 1.0], [lambda s: s**3 / 3, lambda s: s**2 - s + 1 / 3])


def _cubic_derivs(t):
    """Analytic [x, x', x'', x''', x''''] of the first component of cond_xd."""
    if t < 1.0:
        return [t**3 / 3, t**2, 2 * t, 2.0, 0.0]
    return [t**2 - t + 1 / 3, 2 * t - 1, 2.0, 0.0, 0.0]


_SAMPLERS: dict = {}


def _sample(fn, t):
    """PositionCommand(xd=fn).sample(t), jitted once per fn (the tests share the compilations)."""
    if fn not in _SAMPLERS:
        _SAMPLERS[fn] = jax.jit(gq.PositionCommand(xd=fn).sample)
    return _SAMPLERS[fn](jnp.asarray(t))


@pytest.mark.parametrize("t", [0.3, 1.7, 3.2])
def test_interp_command_derivatives(t):
    # was: KeyError: scan from jax.experimental.jet
    ref = _sample(interp_xd, t)
    seg = int(np.searchsorted(np.asarray(KNOTS), t)) - 1
    slope = (np.asarray(WAY[:, seg + 1]) - np.asarray(WAY[:, seg])) / float(KNOTS[seg + 1] - KNOTS[seg])
    np.testing.assert_allclose(
        ref.xd, np.asarray(WAY[:, seg]) + slope * (t - float(KNOTS[seg])), rtol=1e-13, atol=1e-14
    )
    np.testing.assert_allclose(ref.xd_dot, slope, rtol=1e-13, atol=1e-14)
    for d in (ref.xd_ddot, ref.xd_dddot, ref.xd_ddddot):
        np.testing.assert_array_equal(np.asarray(d), 0.0)


@pytest.mark.parametrize("fn", [cond_xd, where_xd, switch_xd], ids=["cond", "where", "switch"])
@pytest.mark.parametrize("t", [0.4, 1.6])
def test_piecewise_command_derivatives(fn, t):
    # was: KeyError: cond (lax.cond), TypeError (lax.switch) from jax.experimental.jet
    ref = _sample(fn, t)
    got = [float(v[0]) for v in (ref.xd, ref.xd_dot, ref.xd_ddot, ref.xd_dddot, ref.xd_ddddot)]
    np.testing.assert_allclose(got, _cubic_derivs(t), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref.xd_dot[1:]), [1.0, 0.0], atol=1e-14)


def test_jnp_piecewise_and_user_errors_in_taylor():
    from geoquad_jax._commands import taylor

    f = jax.jit(lambda t: taylor(piecewise_x, t, 4))
    for t in (0.4, 1.6):
        got = [float(v) for v in f(jnp.asarray(t))]
        np.testing.assert_allclose(got, _cubic_derivs(t), rtol=1e-12, atol=1e-12)

    def broken(t):
        raise KeyError("my_table_entry")  # the user's own error is not swallowed by the fallback

    with pytest.raises(KeyError, match="my_table_entry"):
        taylor(broken, jnp.asarray(0.5), 2)


def mixed_xd(t):
    """x from the waypoint table (jnp.interp), y from the lax.cond piecewise cubic, z = 0."""
    return jnp.stack([interp_xd(t)[0], cond_xd(t)[0], 0 * t])


def _mixed_ref(t):
    """The analytic PositionRef of mixed_xd at t < 1 (first table piece; the cubic piece)."""
    slope = float(WAY[0, 1] - WAY[0, 0]) / float(KNOTS[1] - KNOTS[0])
    xs = [float(WAY[0, 0]) + slope * t, slope, 0.0, 0.0, 0.0]
    ys = _cubic_derivs(t)
    z, e1 = jnp.zeros(3), jnp.array([1.0, 0.0, 0.0])
    return gq.PositionRef(*[jnp.array([a, b, 0.0]) for a, b in zip(xs, ys)], b1d=e1, b1d_dot=z, b1d_ddot=z)


@pytest.mark.slow  # (a compile of ~10 s; the derivative tests above run the same sample() in the default tier)
def test_simulate_with_interpolated_and_branching_command():
    """One short rollout tracking a command built from jnp.interp and lax.cond: at every
    sample the control equals the controller's output for the analytic reference."""
    s0 = gq.State.hover(x=(0.1, -0.2, 0.05))
    tr = gq.simulate(s0, gq.PositionCommand(xd=mixed_xd), P, K, dt=0.01, t_final=0.08)
    assert int(tr.flags[-1]) == 0
    ctl = jax.jit(gq.PositionControl())
    for n, t in enumerate(np.asarray(tr.t)):
        s = jax.tree_util.tree_map(lambda a: a[n], tr.state)
        want = ctl(s, _mixed_ref(float(t)), P, K)
        for name in ("f", "M", "ex", "ev", "Omegac", "Omegac_dot"):
            np.testing.assert_allclose(getattr(tr, name)[n], getattr(want, name), rtol=1e-9, atol=1e-10, err_msg=name)


# ------------------------------------------------------------------------------------------
# 6. honest artifacts


def test_json_writer_nonfinite_to_null(tmp_path):
    from geoquad_jax import _jsonio

    obj = {"a": math.nan, "b": [1.0, math.inf, np.float32(-np.inf)], "c": {"d": np.array([1.0, np.nan])}, "e": 2}
    path = tmp_path / "x.json"
    _jsonio.write_json(str(path), obj)
    d = _strict_loads(path.read_text())
    assert d["a"] is None and d["b"] == [1.0, None, None] and d["c"]["d"] == [1.0, None] and d["e"] == 2
    assert d["nonfinite_values"] == {"a": "nan", "b[1]": "inf", "b[2]": "-inf", "c.d[1]": "nan"}
    assert "nonfinite_values" in _strict_loads(_jsonio.dumps({"x": 1.0}))  # always present
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # atomic, no leftovers


def test_maneuver_command_line_records_every_option():
    from geoquad_jax.cli import build_parser, command_line

    argv = ["maneuver", "paper", "--dt", "0.01", "--integrator", "euler", "--unscaled-gains", "--thrust", "eq15"]
    argv += ["--min-thrust", "0", "--heading-tol", "0.1", "--t-final", "6", "--x64"]
    args = build_parser().parse_args(argv + ["--out", "somewhere"])
    line = command_line(args)
    assert line.startswith("geoquad maneuver paper")
    again = build_parser().parse_args(line.split()[1:] + ["--out", "somewhere"])
    assert {k: v for k, v in vars(again).items() if k != "func"} == {k: v for k, v in vars(args).items() if k != "func"}
    assert "--out" not in line  # where the files went is not part of the run


@pytest.fixture(scope="module")
def blown_up():
    """A hover recovery from 1 rad spinning at 1000 rad/s, at dt = 5 ms: RK4 is unstable there
    (|Omega| dt = 5; the suite's shared program, tests/_shared.py; dt = 0.5 s: the CLI's slow test)."""
    s0 = gq.State.hover(R=gq.so3.exp(jnp.array([1.0, 0.0, 0.0]))).replace(omega=jnp.asarray([1e3, 0.0, 0.0]))
    return gq.simulate(s0, HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T)


def test_blown_up_run_is_reported(blown_up):
    probs = blown_up.problems()
    assert probs and any("SO(3)" in p or "non-finite" in p for p in probs)
    fl = int(blown_up.flags[-1])
    assert fl & (gq.FLAG_NONFINITE | gq.FLAG_R_NOT_ROTATION)
    ok = gq.simulate(gq.State.hover(), HOVER, P, K, dt=HOVER_DT, t_final=HOVER_T)
    assert ok.problems() == []


@pytest.mark.slow
def test_blown_up_maneuver_exits_1_and_writes_strict_json(tmp_path, capsys):
    # was: exit 0, "finite": true, Psi = 7e29 and bare Infinity in the JSON
    code = main(["maneuver", "paper", "--dt", "0.5", "--t-final", "3", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 1
    assert "NOT valid" in out.strip().splitlines()[-1]
    d = _strict_loads((tmp_path / "maneuver_paper.json").read_text())
    assert d["finite"] is False and "--dt 0.5" in d["command"] and d["problems"]
    assert d["flags"] & (gq.FLAG_NONFINITE | gq.FLAG_R_NOT_ROTATION)


# ------------------------------------------------------------------------------------------
# 7. size guards and the smaller items


def test_output_size_guard(monkeypatch):
    from geoquad_jax import _validate

    monkeypatch.setenv(_validate.MAX_OUTPUT_ENV, "1e6")
    with pytest.raises(ValueError, match="save_every"):
        gq.simulate(gq.State.hover(), gq.maneuvers.hover(), P, K, dt=1e-3, t_final=100.0)
    S = gq.State(
        x=jnp.zeros((3, 64)), v=jnp.zeros((3, 64)), R=jnp.stack([jnp.eye(3)] * 64, -1), omega=jnp.zeros((3, 64))
    )
    with pytest.raises(ValueError, match="outputs='final'"):
        gq.simulate_batch(S, gq.maneuvers.hover(), P, K, dt=1e-2, t_final=10.0, outputs="trajectory")
    monkeypatch.delenv(_validate.MAX_OUTPUT_ENV)
    # the default limit is a documented fraction of the physical memory
    phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert _validate.max_output_bytes() == pytest.approx(_validate.MAX_OUTPUT_FRACTION * phys)
    # 1e8 samples (the QA case, killed at 23 GB), measured against a 16 GB limit
    monkeypatch.setenv(_validate.MAX_OUTPUT_ENV, str(16e9))
    with pytest.raises(ValueError, match="GB"):
        gq.simulate(gq.State.hover(), gq.maneuvers.hover(), P, K, dt=1e-3, t_final=1e5, save_every=1)
    monkeypatch.setenv(_validate.MAX_OUTPUT_ENV, "many")
    with pytest.raises(ValueError, match=_validate.MAX_OUTPUT_ENV):
        _validate.max_output_bytes()


def test_output_size_estimate_is_exact(blown_up):
    from geoquad_jax import _validate

    got = sum(np.asarray(a).nbytes for a in jax.tree_util.tree_leaves(blown_up))
    assert _validate.trajectory_bytes(HOVER_STEPS + 1, 1, jnp.float64) == got


def test_controller_options_checked_at_construction():
    # was: accepted, then a TypeError inside jit
    for ctl in (gq.PositionControl, gq.VelocityControl):
        with pytest.raises(TypeError, match="heading_tol"):
            ctl(heading_tol="0.5")
        assert ctl(heading_tol=np.float32(0.25)).heading_tol == 0.25
    with pytest.raises(TypeError, match="c_min"):
        gq.AttitudeThrust(c_min="0.5")


def test_python_lists_as_leaves_are_named():
    # was: "Cannot determine dtype of [0.0, 0, 0]"
    s0 = gq.State(x=[0.0, 0, 0], v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    with pytest.raises(TypeError, match=r"s0\.x"):
        gq.simulate(s0, gq.maneuvers.hover(), P, K, dt=0.01, t_final=0.02)
    with pytest.raises(TypeError, match=r"params\.J"):
        gq.simulate(gq.State.hover(), gq.maneuvers.hover(), P.replace(J=np.eye(3).tolist()), K, dt=0.01, t_final=0.02)
    with pytest.raises(TypeError, match=r"gains\.kx"):
        gq.simulate(gq.State.hover(), gq.maneuvers.hover(), P, K.replace(kx=[1.0, 2.0, 3.0]), dt=0.01, t_final=0.02)
    S = gq.State(x=jnp.zeros((3, 2)), v=jnp.zeros((3, 2)), R=jnp.stack([jnp.eye(3)] * 2, -1), omega=jnp.zeros((3, 2)))
    Pb = jax.tree_util.tree_map(lambda a: jnp.stack([a, a], -1), P).replace(m=[4.34, 4.34])
    with pytest.raises(TypeError, match=r"params\.m"):
        gq.simulate_batch(S, gq.maneuvers.hover(), Pb, K, dt=0.01, t_final=0.02, params_batched=True)
    with pytest.raises(TypeError, match=r"s0\.v"):
        gq.simulate_batch(S.replace(v=np.zeros((3, 2)).tolist()), gq.maneuvers.hover(), P, K, dt=0.01, t_final=0.02)


def test_segment_start_beyond_the_step_counter():
    # was: OverflowError: Python integer 9999999990 out of bounds for int32
    man = gq.Maneuver(
        [gq.Segment(0.0, gq.PositionCommand(xd=(0.0, 0, 0))), gq.Segment(1e8, gq.PositionCommand(xd=(1.0, 0, 0)))]
    )
    with pytest.raises(ValueError, match="segment 1 starts at t = 1e"):
        gq.simulate(gq.State.hover(), man, P, K, dt=0.01, t_final=0.02)


def test_study_folder_that_is_a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    cfg = basin.BasinConfig(n_samples=4, t_final=0.02, dt=0.01)
    for call in (lambda p: basin.run_study(cfg, p), basin.load_study):
        for p in (f, f / "below"):
            with pytest.raises(NotADirectoryError, match="not a folder"):
                call(str(p))


def test_gravity_must_be_positive():
    for g in (-9.81, 0.0, math.inf):
        with pytest.raises(ValueError, match=r"params\.g"):
            gq.simulate(gq.State.hover(), gq.maneuvers.hover(), P.replace(g=jnp.asarray(g)), K, dt=0.01, t_final=0.02)
    from geoquad_jax._validate import input_flags, validate_params_batch

    Pb = jax.tree_util.tree_map(lambda a: jnp.stack([a, a], -1), P)
    with pytest.raises(ValueError, match="g <= 0"):
        validate_params_batch(Pb.replace(g=jnp.array([9.81, -9.81])))
    fl = jax.jit(lambda g: input_flags(gq.State.hover(), P.replace(g=g)))
    assert int(fl(-9.81)) & gq.FLAG_BAD_PARAMS and not int(fl(9.81)) & gq.FLAG_BAD_PARAMS


def test_numpy_integer_save_every_is_accepted():
    from geoquad_jax._validate import validate_options

    # was: "save_every must be a positive integer dividing n_steps = 4, got np.int64(2)"
    assert validate_options("rk4", np.int64(2), 4, np.float32(20.0)) == 20.0
    with pytest.raises(ValueError, match="save_every"):
        validate_options("rk4", np.int64(3), 4, None)


# ------------------------------------------------------------------------------------------
# 8. the falsifier: replay inputs checked as simulate checks them, regions the dtype can hold


def _falsify_start(R=None, omega=(0.0, 0.0, 0.0)):
    f32 = np.float32
    R = np.eye(3, dtype=f32) if R is None else np.asarray(R, f32)
    return gq.State(x=np.zeros(3, f32), v=np.zeros(3, f32), R=R, omega=np.asarray(omega, f32))


def test_replay_refuses_what_simulate_refuses():
    from geoquad_jax import falsify

    # was: replayed, final Psi = 3.0 (Psi <= 2 on SO(3)), and a NaN start classed "non-finite"
    with pytest.raises(ValueError, match=r"s0\.R is not a rotation"):
        falsify.replay(_falsify_start(R=2 * np.eye(3)), t_final=0.02, dt=0.01)
    with pytest.raises(ValueError, match=r"s0\.omega"):
        falsify.replay(_falsify_start(omega=(np.nan, 0.0, 0.0)), t_final=0.02, dt=0.01)
    with pytest.raises(ValueError, match=r"s0\.omega"):  # finite in float64, inf in float32
        falsify.replay(_falsify_start().replace(omega=np.array([1e300, 0.0, 0.0])), t_final=0.02, dt=0.01)


def test_cli_replay_of_an_edited_result(tmp_path, capsys):
    from geoquad_jax.falsify import FalsifyConfig, Region

    cfg = FalsifyConfig(mode="attitude", region=Region("box"), t_final=0.02, dt=0.01)
    d = {"config": cfg.to_dict(), "worst": [{"class_name": "converged", "state": {"x": [0.0] * 3, "v": [0.0] * 3}}]}
    d["worst"][0]["state"].update(R=(2 * np.eye(3)).tolist(), omega=[0.0] * 3)
    path = tmp_path / "result.json"
    path.write_text(json.dumps(d))
    assert main(["falsify", "--replay", f"{path}:0"]) == 2
    assert "s0.R is not a rotation" in capsys.readouterr().err
    d["worst"][0]["state"]["R"] = np.eye(3).tolist()
    for bad, needle in (([None, 0.0, 0.0], "s0.omega has non-finite"), (["fast", 0.0, 0.0], "not a state of numbers")):
        d["worst"][0]["state"]["omega"] = bad  # (None: what a strict writer makes of a NaN)
        path.write_text(json.dumps(d))
        assert main(["falsify", "--replay", f"{path}:0"]) == 2
        assert needle in capsys.readouterr().err


def test_falsify_region_the_dtype_cannot_hold():
    from geoquad_jax.falsify import FalsifyConfig, Region

    # was: every start inf, then "missing key 'score'" at the end of the search
    with pytest.raises(ValueError, match="omega_max"):
        FalsifyConfig(mode="attitude", region=Region("box", omega_max=1e300), dtype="float32")
    FalsifyConfig(mode="attitude", region=Region("box", omega_max=1e300), dtype="float64")  # representable


def test_subnormal_gains_are_refused_at_the_boundary_and_flagged_when_traced():
    """A subnormal gain is 0 where compiled code flushes denormals (XLA on GPUs, XLA:CPU's older
    emitters), so the boundary asks for a normal number, and the traced flag agrees."""
    import jax.numpy as jnp

    from geoquad_jax import FLAG_BAD_GAINS, Gains, QuadParams, State
    from geoquad_jax._validate import input_flags, validate_gains, validate_gains_batch

    p = QuadParams.paper(np.float64)
    good = Gains.paper(p, dtype=np.float64)
    sub = good.replace(kOmega=np.full(3, 5e-324))
    with pytest.raises(ValueError, match="normal number"):
        validate_gains(sub)
    batch = Gains(
        *(
            np.stack([np.asarray(getattr(g, f), np.float64) * np.ones(3) for g in (good, sub)], -1)
            for f in ("kx", "kv", "kR", "kOmega")
        )
    )
    with pytest.raises(ValueError, match="vehicle 1 .*normal number"):
        validate_gains_batch(batch)
    validate_gains(good.replace(kOmega=np.full(3, 2.3e-308)))  # the smallest normals are gains
    s = State(x=jnp.zeros(3), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    assert int(input_flags(s, p, sub)) & FLAG_BAD_GAINS
    assert not int(input_flags(s, p, good)) & FLAG_BAD_GAINS
