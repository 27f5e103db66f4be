"""The stability atlas (basin.sweep, geoquad sweep): every cell is the basin study of its gains
on common random numbers, one compiled program for the grid, resume/refusal, bad grids, and
sweep.json's statistics against the basin analysis and certificates.py."""

import argparse
import json
import os

import numpy as np
import pytest

from geoquad_jax import basin, cli
from geoquad_jax import certificates as C
from geoquad_jax._jsonio import to_json
from geoquad_jax._parallel import compile_count
from geoquad_jax.basin._analysis import gain_certificate, wilson_interval

N = 48
GRID = (("kR", (3.0, 12.0)), ("kOmega", (1.5, 4.0)))
# t_final 4 s, Euler at 10 ms: the samples converge, fail and fall in useful proportions
BASE = dict(mode="attitude", n_samples=N, t_final=4.0, dt=1e-2, integrator="euler", motor_limit=15.0, dtype="float64")
FIELDS = ("cls", "last_bad", "t_conv", "theta0", "axis0", "omega0", "psi0", "eomega0", "final_psi", "max_eomega")


# the cells' bitwise identity with run_study holds for the code XLA:CPU generates by default; the
# suite's older loop emitters (tests/conftest.py) differ in the last bit between the sweep's
# per-cell and the study's shared params
pytestmark = pytest.mark.usefixtures("users_fusion_emitters")


@pytest.fixture(scope="module")
def base():
    return basin.BasinConfig(**BASE)


@pytest.fixture(scope="module")
def swept(base, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "atlas"
    res = basin.sweep(base, GRID, out=str(out), chunk_size=64, progress=False, plots=False)
    return res, str(out)


def _cell(res, c):
    n = res.config.samples_per_cell
    return {k: np.asarray(v)[c * n : (c + 1) * n] for k, v in res.study.data.items()}


def test_every_cell_is_the_basin_study_of_its_gains(swept):
    res, _ = swept
    cfg = res.config
    assert cfg.n_cells == 4 and cfg.n_samples == 4 * N
    classes = set()
    for c in range(cfg.n_cells):
        ccfg = cfg.cell_config(c)
        vals = cfg.cell_values(c)
        assert float(ccfg.gains.kR) == vals["kR"] and float(ccfg.gains.kOmega) == vals["kOmega"]
        one = basin.run_study(ccfg, progress=False)
        got = _cell(res, c)
        for k in FIELDS:
            np.testing.assert_array_equal(got[k], one.data[k], err_msg=f"cell {c} {k}")
        assert np.array_equal(got["sample"], np.arange(N)) and np.all(got["cell"] == c)
        classes |= set(np.unique(got["cls"]).tolist())
    assert len(classes) >= 2  # the comparison sees more than one class


def test_common_random_numbers(swept):
    # every cell starts from the same initial conditions (and cell 0's are the base study's:
    # the test above, since sampling does not depend on the gains)
    res, _ = swept
    first = _cell(res, 0)
    for c in range(1, res.config.n_cells):
        d = _cell(res, c)
        for k in ("theta0", "axis0", "omega0", "psi0", "weight"):
            np.testing.assert_array_equal(d[k], first[k], err_msg=k)
        assert not np.array_equal(d["last_bad"], first["last_bad"])


def test_new_gains_reuse_the_compiled_program(swept, base):
    res, _ = swept
    before = compile_count()
    other = basin.sweep(base, (("kR", (4.0, 10.0)), ("kOmega", (2.0, 3.0))), chunk_size=64, progress=False)
    assert compile_count() == before
    assert not np.array_equal(other.study.data["last_bad"], res.study.data["last_bad"])


def test_sweep_json(swept, base):
    res, out = swept
    with open(os.path.join(out, "sweep.json"), encoding="utf-8") as f:
        doc = json.loads(f.read(), parse_constant=lambda s: pytest.fail(f"non-strict JSON {s}"))
    assert doc["format"] == "geoquad_jax.sweep" and "nonfinite_values" in doc
    assert doc["command_fingerprint"] == base.to_dict()["command_fingerprint"]
    assert doc["vehicle"]["motor_limit"] == 15.0 and doc["vehicle"]["label"]
    assert doc["shape"] == [2, 2] and [a["values"] for a in doc["axes"]] == [list(v) for _, v in GRID]
    assert doc["marks"] == {"base config": {"kR": 8.81, "kOmega": 2.54}}
    for c, cell in enumerate(doc["cells"]):
        d = _cell(res, c)
        assert cell["values"] == res.config.cell_values(c)
        cls = d["cls"]
        counts = np.bincount(cls, minlength=len(basin.CLASS_NAMES))
        assert cell["counts"] == {n: int(counts[i]) for i, n in enumerate(basin.CLASS_NAMES)}
        assert cell["fractions"] == pytest.approx({n: counts[i] / N for i, n in enumerate(basin.CLASS_NAMES)})
        f = np.mean(cls[cls != basin.NONFINITE] == basin.CONVERGED)
        assert cell["converged_fraction"] == pytest.approx(f, abs=1e-15)
        lo, hi = wilson_interval(f, np.sum(cls != basin.NONFINITE))
        assert cell["converged_fraction_wilson"] == pytest.approx([lo, hi], abs=1e-15)
        tc = d["t_conv"][cls == basin.CONVERGED]
        if tc.size:
            assert cell["t_conv_median"] == pytest.approx(np.median(tc))
            assert cell["t_conv_p95"] == pytest.approx(np.percentile(tc, 95))
        lam = np.linalg.eigvalsh(np.asarray(base.params.J)).max()
        inside = C.certified_regions("attitude", d["psi0"], d["eomega0"], lam, cell["values"]["kR"], 0.9)["prop1"]
        assert cell["regions"]["prop1"]["certified"] == int(inside.sum())
        assert cell["regions"]["prop1"]["certified_converged"] == int(np.sum(inside & (cls == basin.CONVERGED)))
        assert cell["gains_certified"] == {"prop1": True}  # Prop. 1: any kR, kOmega > 0
    loaded = basin.load_sweep(out)
    # the folder verifies and reproduces the cells
    assert to_json({"cells": loaded.cells}) == to_json({"cells": res.cells})


def test_resume_keeps_chunks_and_refuses_another_grid(swept, base, tmp_path):
    res, _ = swept
    out = str(tmp_path / "resume")
    part = basin.sweep(base, GRID, out=out, chunk_size=64, progress=False, plots=False, max_chunks=1)
    assert part.cells == [] and not os.path.exists(os.path.join(out, "sweep.json"))
    peek = basin.load_sweep(out, allow_partial=True)  # a sweep under way: its finished cells
    assert [bool(c.get("missing")) for c in peek.cells] == [False, True, True, True]
    assert to_json(peek.cells[0]) == to_json(res.cells[0])
    first = os.stat(os.path.join(out, "chunk_000000.npz"))
    full = basin.sweep(base, GRID, out=out, chunk_size=64, progress=False, plots=False, resume=True)
    assert full.study.timing["chunks_intact"] == 1 and full.study.timing["chunks"] == 2
    again = os.stat(os.path.join(out, "chunk_000000.npz"))
    assert (again.st_ino, again.st_mtime_ns) == (first.st_ino, first.st_mtime_ns)  # not written twice
    np.testing.assert_array_equal(full.study.data["cls"], res.study.data["cls"])
    with pytest.raises(ValueError, match="different config.*grid"):
        basin.sweep(base, (("kR", (3.0, 13.0)), GRID[1]), out=out, chunk_size=64, progress=False, resume=True)
    with pytest.raises(ValueError, match="already holds"):
        basin.sweep(base, GRID, out=out, chunk_size=64, progress=False)


def test_basin_cli_reruns_one_cell(swept, tmp_path, capsys):
    res, _ = swept
    c = 3
    v = res.config.cell_values(c)
    out = str(tmp_path / "cell")
    argv = ["basin", "--x64", "--mode", "attitude", "--samples", str(N), "--t-final", "4", "--dt", "0.01"]
    argv += ["--integrator", "euler", "--motor-limit", "15", "--kR", repr(v["kR"]), "--kOmega", repr(v["kOmega"])]
    assert cli.main(argv + ["--out", out, "--no-progress", "--no-plots", "--host-devices", "1"]) == 0
    capsys.readouterr()
    one = basin.load_study(out)
    for k in FIELDS:
        np.testing.assert_array_equal(one.data[k], _cell(res, c)[k], err_msg=k)


BAD_GRIDS = [
    ("kR=", "empty"),
    ("kR=1:2", "START:STOP:N"),
    ("kR=0:5:3", "> 0"),
    ("kR=5:1:3", "below STOP"),
    ("kR=1:5:0", "N must be"),
    ("kR=1:5:x", "integer N"),
    ("kR=1:5:1", "N = 1"),
    ("foo=1,2", "unknown grid axis"),
    ("kR.4=1,2", "unknown grid axis"),
    ("kR=-1,2", "> 0"),
    ("kOmega=1,1", "repeated"),
    ("m=nan,2", "> 0"),
    ("kR", "NAME="),
]


@pytest.mark.parametrize("spec,msg", BAD_GRIDS)
def test_bad_grid_is_a_value_error(spec, msg):
    with pytest.raises(ValueError, match=msg):
        basin.parse_grid(spec)


def test_bad_grids_in_the_library(base):
    with pytest.raises(ValueError, match="log spacing needs START > 0"):
        basin.grid_values(-1.0, 5.0, 3, log=True, name="kR")
    with pytest.raises(ValueError, match="empty grid"):
        basin.SweepConfig(base, ())
    with pytest.raises(ValueError, match="overlaps"):
        basin.SweepConfig(base, (("kR", (1.0, 2.0)), ("kR.3", (1.0,))))
    with pytest.raises(ValueError, match="no values"):
        basin.SweepConfig(base, (("kR", ()),))
    big = base.replace(n_samples=2**20)
    with pytest.raises(ValueError, match="int32"):
        basin.SweepConfig(big, (("kR", tuple(range(1, 3000))),))


@pytest.mark.parametrize(
    "grid,msg",
    [
        (["kR=0:5:3"], "> 0"),
        (["foo=1,2"], "unknown grid axis"),
        (["kR=1:5:0"], "N must be"),
        (["kR="], "empty"),
        (["kR=1,2", "kR=3,4"], "overlaps"),
        ([], "no --grid"),
    ],
)
def test_bad_grids_are_one_line_cli_errors(grid, msg, tmp_path, capsys):
    argv = ["sweep", "--out", str(tmp_path / "o"), "--no-progress"]
    for g in grid:
        argv += ["--grid", g]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("geoquad sweep: error:") and msg in err, err
    assert not os.path.exists(tmp_path / "o" / "manifest.json")


def test_log_grid_and_per_axis_cells(base):
    name, vals = basin.parse_grid("kR=1:30:20", log=True)
    assert name == "kR" and len(vals) == 20 and vals[0] == 1.0 and vals[-1] == pytest.approx(30.0)
    assert np.allclose(np.diff(np.log(vals)), np.log(30.0) / 19)
    cfg = basin.SweepConfig(base, (("kR.3", (1.0, 2.0)), ("m", (4.0,)), ("J_scale", (2.0,))))
    c = cfg.cell_config(1)
    np.testing.assert_array_equal(np.asarray(c.gains.kR), [8.81, 8.81, 2.0])
    assert np.ndim(c.gains.kOmega) == 0 and float(c.params.m) == 4.0
    np.testing.assert_array_equal(np.asarray(c.params.J), 2.0 * np.asarray(base.params.J))
    assert cfg.batched == (True, True)


def test_mass_inertia_options():
    from geoquad_jax._cli_options import add_vehicle_options, vehicle_from_args

    p = argparse.ArgumentParser()
    add_vehicle_options(p)
    params, gains, _, rec = vehicle_from_args(p.parse_args(["--mass", "5", "--inertia-scale", "2"]))
    ref, _, _, _ = vehicle_from_args(p.parse_args([]))
    assert float(params.m) == 5.0 and float(gains.kx) == 16.0 * 4.34  # the gains are not rescaled
    np.testing.assert_array_equal(params.J, 2.0 * np.asarray(ref.J))
    assert rec["m"] == 5.0 and rec["sources"]["m"] == "--mass"
    params, _, _, _ = vehicle_from_args(p.parse_args(["--inertia", "0.1,0.2,0.3"]))
    np.testing.assert_array_equal(params.J, np.diag([0.1, 0.2, 0.3]))
    with pytest.raises(cli.CLIError, match="positive definite"):
        vehicle_from_args(p.parse_args(["--inertia", "0.1,0.2,-0.3"]))


# ------------------------------------------------------------------------------ slow tier

EXACT = ("cls", "last_bad", "theta0", "axis0", "omega0")


def _close(a, b, err_msg=""):
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12, err_msg=err_msg)


@pytest.mark.slow
def test_vehicle_and_rotor_limit_axes_match_run_study(base, tmp_path, capsys):
    grid = (("motor_limit", (12.0, 20.0)), ("m", (4.0, 5.0)), ("J_scale", (1.5,)), ("kR.3", (2.0, 6.0)))
    out = str(tmp_path / "veh")
    res = basin.sweep(base, grid, out=out, chunk_size=128, progress=False, formats=("png", "svg"))
    assert res.document["programs"] == 2  # one per rotor limit; the 8 cells of each share it
    assert os.path.exists(os.path.join(out, "atlas.svg"))
    for c in range(res.config.n_cells):
        one = basin.run_study(res.config.cell_config(c), progress=False)
        for k in FIELDS:  # per-vehicle params round in another order than shared ones: floats to rounding
            same = np.testing.assert_array_equal if k in EXACT else _close
            same(_cell(res, c)[k], one.data[k], err_msg=f"cell {c} {k}")
    c = 5
    v = res.config.cell_values(c)
    argv = ["basin", "--x64", "--mode", "attitude", "--samples", str(N), "--t-final", "4", "--dt", "0.01"]
    argv += ["--integrator", "euler", "--motor-limit", repr(v["motor_limit"]), "--mass", repr(v["m"])]
    argv += ["--inertia-scale", repr(v["J_scale"]), "--kR", f"8.81,8.81,{v['kR.3']!r}"]
    assert cli.main(argv + ["--out", str(tmp_path / "cell"), "--no-progress", "--no-plots"]) == 0
    capsys.readouterr()
    one = basin.load_study(str(tmp_path / "cell"))
    np.testing.assert_array_equal(one.data["cls"], _cell(res, c)["cls"])
    np.testing.assert_array_equal(one.data["last_bad"], _cell(res, c)["last_bad"])


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["position", "velocity"])
def test_gain_certificates_against_certificates_py(mode):
    from geoquad_jax import Gains, QuadParams

    p = QuadParams.paper(np.float64)
    k = Gains.paper(p, dtype=np.float64)
    big = Gains(*(1000.0 * np.asarray(getattr(k, n)) for n in ("kx", "kv", "kR", "kOmega")))
    base = basin.BasinConfig(mode=mode, n_samples=4, dtype="float64", psi1=0.01, gains=big if mode == "position" else k)
    axis = ("kOmega", (2.54, 2540.0)) if mode == "position" else ("kv", (24.304, 2.4304e4))
    cfg = basin.SweepConfig(base, (axis, ("m", (4.34, 5.0))))
    results = []
    for c in range(cfg.n_cells):  # the certificates need a cell's config and its ||e_v(0)|| only
        results.append(basin.StudyResult(config=cfg.cell_config(c), data={"ev0": np.full(4, 0.0 if c % 2 else 0.01)}))
    verdicts = set()
    for r, got in zip(results, basin._sweep.gain_certificates(results, 0.01)):
        ref = gain_certificate(r, 0.01)
        assert got["certified"] == ref["certified"] and got["B"] == pytest.approx(ref["B"], rel=1e-12)
        assert got["margin"] == pytest.approx(ref["margin"], rel=1e-9)
        verdicts.add(ref["certified"])
    assert verdicts == {True, False}


@pytest.mark.slow
def test_one_axis_position_atlas(tmp_path):
    base = basin.BasinConfig(
        mode="position", n_samples=32, t_final=2.0, dt=1e-2, integrator="euler", dtype="float64", x_radius=1.0
    )
    out = str(tmp_path / "one")
    res = basin.sweep(base, ["kv=10,24.304,60"], out=out, chunk_size=64, progress=False, formats=("png", "pdf"))
    assert [os.path.basename(p) for p in res.paths] == ["sweep.json", "atlas.png", "atlas.pdf"]
    assert [c["gains_certified"] for c in res.cells] == [
        {"prop3": c["gain_certificate"]["certified"]} for c in res.cells
    ]
    for c in range(3):
        one = basin.run_study(res.config.cell_config(c), progress=False)
        np.testing.assert_array_equal(_cell(res, c)["cls"], one.data["cls"])


def test_sweep_command_line_round_trips():
    import shlex

    from geoquad_jax.cli import build_parser, command_line

    argv = ["sweep", "--grid", "kR=1:30:20", "--grid", "kOmega=0.5,1", "--log", "--mark", "tuned gains:kR=7.1"]
    args = build_parser().parse_args(argv + ["--kR", "1,2,3", "--mass", "5", "--out", "x"])
    line = command_line(args)
    assert line.count("--grid") == 2 and "'tuned gains:kR=7.1'" in line and "--out" not in line
    again = build_parser().parse_args(shlex.split(line)[1:] + ["--out", "x"])
    assert {k: v for k, v in vars(again).items() if k != "func"} == {k: v for k, v in vars(args).items() if k != "func"}
