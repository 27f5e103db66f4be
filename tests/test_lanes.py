"""Lanes that refill (issue 16, part B): a study with early decisions gives a decided lane
the next sample; every stored field but the ``final_*`` of a sample decided early equals the
full-horizon run's, bit for bit, whatever the lane count, chunk or resume."""

import json

import numpy as np
import pytest

from geoquad_jax.basin import BasinConfig, run_study
from geoquad_jax.basin._study import early_rule

# attitude mode, small initial rates: most samples are decided well before t_final
STUDY = dict(mode="attitude", n_samples=48, t_final=3.0, dt=5e-3, omega_max=4.0, seed=3)
LANES = 8  # < the samples of a chunk: lanes refill
CHUNK = 20  # 48 = 2 x 20 + 8: the last chunk is padded (on 2 devices, one share all padding)
FINAL = ("final_psi", "final_eomega", "final_ex", "final_ev", "final_omega")
# bit for bit between two programs: under the compiler options users get (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("users_fusion_emitters")


def _equal(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and (
        np.array_equal(a, b, equal_nan=True) if a.dtype.kind == "f" else np.array_equal(a, b)
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    full_cfg = BasinConfig(**STUDY, early_decisions=False)
    early_cfg = BasinConfig(**STUDY)
    full = run_study(full_cfg, chunk_size=CHUNK, progress=False)
    out = str(tmp_path_factory.mktemp("lanes"))
    # one chunk, then a resume: the early study is written incrementally like any other
    run_study(early_cfg, out, chunk_size=CHUNK, progress=False, max_chunks=1, lanes=LANES)
    early = run_study(early_cfg, out, chunk_size=CHUNK, progress=False, resume=True, lanes=LANES)
    return full_cfg, early_cfg, full, early, out


def test_rule_is_on_for_the_study():
    rule, reason = early_rule(BasinConfig(**STUDY))
    assert rule is not None and reason == "on"
    assert early_rule(BasinConfig(**STUDY, early_decisions=False))[0] is None
    # a horizon of one decision period decides nothing early: the plain rollout runs
    assert early_rule(BasinConfig(**{**STUDY, "t_final": 0.1}))[0] is None


def test_every_field_but_final_equals_the_full_horizon(runs):
    full_cfg, early_cfg, full, early, _ = runs
    a, b = full.data, early.data
    assert set(b) == set(a)
    decided = b["decided_step"] >= 0
    assert decided.sum() >= len(decided) // 2, "the study should decide most samples early"
    assert np.all(a["decided_step"] == -1) and np.all(a["steps_run"] == full_cfg.n_steps)
    for name in a:
        if name in FINAL:
            assert _equal(a[name][~decided], b[name][~decided]), name
        elif name not in ("decided_step", "steps_run"):
            assert _equal(a[name], b[name]), name
    # a decided sample: decided after it last left the tolerances, at a decision period, and its
    # final_* (taken at the decision) inside the tolerances
    n_dec = b["decided_step"][decided]
    assert np.all(n_dec > b["last_bad"][decided]) and np.all(n_dec < early_cfg.n_steps)
    assert np.all(b["steps_run"][decided] == n_dec)
    assert np.all(b["steps_run"][~decided] <= early_cfg.n_steps)
    assert np.all(b["final_psi"][decided] <= early_cfg.psi_tol)
    assert np.all(b["final_eomega"][decided] <= early_cfg.omega_tol)
    assert b["steps_run"].sum() < 0.9 * len(decided) * early_cfg.n_steps


def test_manifest_records_the_rule_and_the_config_key(runs):
    full_cfg, early_cfg, _, early, out = runs
    with open(f"{out}/manifest.json") as fh:
        man = json.load(fh)
    assert man["early_decisions"]["on"] is True and man["early_decisions"]["rule"]["mode"] == "attitude"
    assert man["config"]["early_decisions"] is True
    # a full-horizon config keeps the key it had before early decisions existed; a manifest
    # without the field is a full-horizon study
    assert "early_decisions" not in full_cfg.to_dict()
    assert BasinConfig.from_dict(full_cfg.to_dict()).early_decisions is False
    assert BasinConfig.from_dict(early_cfg.to_dict()).key() == early_cfg.key()
    with pytest.raises(TypeError, match="early_decisions"):
        BasinConfig(**STUDY, early_decisions="yes")


def test_resume_with_the_other_horizon_policy_is_refused(runs):
    full_cfg, _, _, _, out = runs
    with pytest.raises(ValueError):
        run_study(full_cfg, out, chunk_size=CHUNK, progress=False, resume=True)


@pytest.mark.slow
def test_results_do_not_depend_on_the_lane_count(runs):
    _, early_cfg, _, early, _ = runs
    other = run_study(early_cfg, chunk_size=2 * CHUNK, progress=False, lanes=3)
    for name in early.data:
        assert _equal(early.data[name], other.data[name]), name


def test_bad_lanes_refused():
    with pytest.raises(ValueError, match="lanes"):
        run_study(BasinConfig(**STUDY), chunk_size=CHUNK, progress=False, lanes=0)


def test_cli_full_horizon_flag():
    from geoquad_jax.basin._cli import study_config
    from geoquad_jax.cli import build_parser

    for extra, on in (([], True), (["--full-horizon"], False)):
        args = build_parser().parse_args(["basin", "--out", "x", "--samples", "8", *extra])
        assert study_config(args, None, None, None).early_decisions is on


def test_summary_reports_the_decisions(runs):
    _, early_cfg, full, early, out = runs
    s = early.summary()
    assert s["decided_early"] == int((early.data["decided_step"] >= 0).sum())
    frac = early.data["steps_run"].sum() / (early.n * early_cfg.n_steps)
    assert s["steps_computed_fraction"] == pytest.approx(frac) and frac < 0.9
    assert full.summary()["steps_computed_fraction"] == 1.0 and full.summary()["decided_early"] == 0
    table = early.summary_table()
    assert "early decisions on:" in table and f"{100 * frac:.1f} %" in table
    assert "early decisions off" in full.summary_table()


def test_padding_takes_no_lane(runs):
    """The runner pads the last chunk with index -1: a lane never runs it (steps_run 0,
    decided_step -1), and the valid samples' results are the study's."""
    from geoquad_jax.basin import compile_chunk

    _, early_cfg, _, early, _ = runs
    run, padded = compile_chunk(early_cfg, CHUNK, lanes=LANES)  # the study's program (cached)
    idx = np.full(padded, -1, np.int64)
    idx[:8] = np.arange(40, 48)
    res = run(idx)
    assert np.all(res["steps_run"][8:] == 0) and np.all(res["decided_step"][8:] == -1)
    for name in ("decided_step", "steps_run", "last_bad", "max_psi", "final_psi", "flags"):
        assert _equal(res[name][:8], early.data[name][40:48]), name


def test_default_chunk_size(runs):
    from geoquad_jax.basin import DEFAULT_CHUNK, EARLY_CHUNK, default_chunk_size

    full_cfg, early_cfg, _, early, out = runs
    assert default_chunk_size(early_cfg) == EARLY_CHUNK and default_chunk_size(full_cfg) == DEFAULT_CHUNK
    assert default_chunk_size(early_cfg, out, resume=True) == CHUNK  # a resume takes the folder's
    again = run_study(early_cfg, out, progress=False, resume=True, lanes=LANES)  # all chunks intact
    assert again.timing["chunks"] == 0 and _equal(again.data["t_conv"], early.data["t_conv"])
