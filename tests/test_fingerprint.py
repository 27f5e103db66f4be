"""A study folder never mixes two experiments (issue 22; issue 23's edited manifest config).

Command fingerprints (``geoquad_jax.command_fingerprint``) tell commands apart by what they
compute, not by their readable labels: two lambdas with different constants, two functions
of one name in different modules, a closure over a changed value.  Resume and multi-process
merging refuse a folder of another command; ``accept_command_change`` keeps one on purpose and
records it; the same command rebuilt in a fresh process is accepted; chunks carry the config
that computed them, so a manifest config edited by hand is refused by ``load_study``.

The fingerprint tests trace commands only (no rollout).  The study tests share one tiny
attitude-mode study (64 samples, chunks of 32, the chunk size and horizon of
tests/test_basin_store.py) compiled once for the module's command; the override test
compiles the default command (shared with test_basin_store.py in a full run).
"""

from __future__ import annotations

import importlib
import json
import os
import re
import shutil
import subprocess
import sys
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq
from geoquad_jax import basin
from geoquad_jax.basin import _store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STUDY = dict(mode="attitude", n_samples=64, t_final=0.1, dt=5e-3, omega_max=5.0)
CHUNK = 32

# A module of commands; written twice under other names (the same code, and the same names
# with another constant) to test functions of one name in different modules.
_MODULE = """
import jax.numpy as jnp
import numpy as np
import geoquad_jax as gq

YAW = {yaw!r}


def Rd(t):
    return gq.so3.exp(jnp.stack([0.0 * t, 0.0 * t, YAW + 0.0 * t]))


def make():
    return gq.Segment(0.0, gq.AttitudeCommand(Rd=Rd), gq.AttitudeControl(thrust="hover"))


def make_lambda():
    return gq.Segment(
        0.0,
        gq.AttitudeCommand(Rd=lambda t: gq.so3.exp(jnp.stack([0.0 * t, 0.0 * t, {yaw!r} + 0.0 * t]))),
        gq.AttitudeControl(thrust="hover"),
    )


def make_closure(k):
    axis = np.asarray([0.0, 0.0, 1.0])
    return gq.Segment(
        0.0, gq.AttitudeCommand(Rd=lambda t: gq.so3.exp(k * axis + 0.0 * t)), gq.AttitudeControl(thrust="hover")
    )


def position_xd(t):
    return jnp.stack([YAW + 0.0 * t, 0.0 * t, 0.0 * t])
"""


@pytest.fixture(scope="module")
def mods(tmp_path_factory):
    """Three modules: ``one`` and ``same`` hold the same code, ``two`` the same names with
    another constant."""
    d = tmp_path_factory.mktemp("cmdmods")
    for name, yaw in (("gq_fp_one", 0.3), ("gq_fp_same", 0.3), ("gq_fp_two", 0.5)):
        (d / f"{name}.py").write_text(_MODULE.format(yaw=yaw))
    sys.path.insert(0, str(d))
    try:
        yield {k: importlib.import_module(f"gq_fp_{k}") for k in ("one", "same", "two")}, str(d)
    finally:
        sys.path.remove(str(d))


def _fp(cmd, dtype="float32"):
    return gq.command_fingerprint(cmd, dtype)


# ------------------------------------------------------------------------------------------
# fingerprints (no rollout)


def test_the_issue_lambdas_have_equal_labels_and_different_fingerprints():
    cmdA = gq.PositionCommand(xd=lambda t: jnp.stack([1.0 + 0 * t, 0 * t, 0 * t]))
    cmdB = gq.PositionCommand(xd=lambda t: jnp.stack([5.0 + 0 * t, 0 * t, 0 * t]))
    cmdA2 = gq.PositionCommand(xd=lambda t: jnp.stack([1.0 + 0 * t, 0 * t, 0 * t]))  # rebuilt: another object
    a, b = (basin.BasinConfig(mode="position", command=c).to_dict() for c in (cmdA, cmdB))
    strip = lambda d: [{k: v for k, v in s.items() if not k.startswith("fingerprint")} for s in d["command"]]  # noqa: E731
    assert strip(a) == strip(b)  # the readable labels alone cannot tell them apart
    assert a["command_fingerprint"] != b["command_fingerprint"]
    assert a["command_fingerprint"] == _fp(cmdA) == _fp(cmdA2) != _fp(cmdB)
    assert a["command"][0]["fingerprint_parts"]["xd"] != b["command"][0]["fingerprint_parts"]["xd"]
    assert a["command"][0]["fingerprint_parts"]["b1d"] == b["command"][0]["fingerprint_parts"]["b1d"]
    assert re.fullmatch("[0-9a-f]{64}", a["command_fingerprint"])
    # another dtype computes something else
    assert _fp(cmdA, "float64") != _fp(cmdA) and _fp(cmdA, "float64") == _fp(cmdA2, "float64")


def test_functions_of_one_name_in_different_modules(mods):
    m, _ = mods
    one, same, two = (_fp(m[k].make()) for k in ("one", "same", "two"))
    assert one == same  # the same code in another module: the module name is not part of it
    assert one != two  # same names (module, function, label "...Rd"), another constant
    assert _fp(m["one"].make_lambda()) == _fp(m["same"].make_lambda()) != _fp(m["two"].make_lambda())
    d = gq.segment_fingerprints(m["one"].make())[0]["parts"], gq.segment_fingerprints(m["two"].make())[0]["parts"]
    assert [k for k in d[0] if d[0][k] != d[1][k]] == ["Rd", "sample"]


def test_closures_and_constants(mods):
    m, _ = mods
    mk = m["one"].make_closure
    assert _fp(mk(0.3)) == _fp(mk(0.3)) != _fp(mk(0.3001))  # a closure over a changed value
    assert _fp(mk(0.3)) == _fp(mk(0.30000001))  # the same float32 number: the same float32 command
    assert _fp(mk(0.3), "float64") != _fp(mk(0.30000001), "float64")
    c1 = gq.PositionCommand(xd=gq.Constant((1.0, 0.0, 0.0)))
    c2 = gq.PositionCommand(xd=gq.Constant((1.0, 0.0, 1e-12)))
    assert _fp(c1) == _fp(gq.PositionCommand(xd=(1.0, 0.0, 0.0))) != _fp(c2)
    arr = np.array([1.0, 2.0, 3.0])
    f = lambda t: arr * (1.0 + 0.0 * t)  # noqa: E731  (closes over an array: a jaxpr constant)
    before = _fp(gq.PositionCommand(xd=f))
    arr[2] = 3.5
    assert _fp(gq.PositionCommand(xd=f)) != before


def test_params_controller_and_schedule_are_part_of_it():
    xd = lambda t, p: p["r"] * jnp.stack([jnp.cos(p["w"] * t), jnp.sin(p["w"] * t), 0.0 * t])  # noqa: E731
    cmd = lambda r, w=1.0: gq.PositionCommand(xd=xd, params={"r": jnp.asarray(r), "w": jnp.asarray(w)})  # noqa: E731
    assert _fp(cmd(1.0)) == _fp(cmd(1.0)) != _fp(cmd(1.5))
    ctrl = lambda tol: gq.Segment(0.0, cmd(1.0), gq.PositionControl(heading_tol=tol))  # noqa: E731
    assert _fp(ctrl(None)) == _fp(cmd(1.0)) != _fp(ctrl(0.1))
    hover = gq.PositionCommand(xd=(0.0, 0.0, 0.0))
    m = lambda t1: gq.Maneuver([gq.Segment(0.0, cmd(1.0)), gq.Segment(t1, hover)])  # noqa: E731
    assert _fp(m(2.0)) != _fp(m(2.5))
    diff = gq._fingerprint.fingerprint_differences(gq.segment_fingerprints(m(2.0)), gq.segment_fingerprints(m(2.5)))
    assert diff == ["segment 1: start time"]
    # a batch of instances (leading axis on the params leaves, as the tuner's groups): every value counts
    batch = lambda r: gq.PositionCommand(xd=xd, params={"r": jnp.asarray(r), "w": jnp.ones(2)})  # noqa: E731
    assert _fp_b(batch([1.0, 2.0])) == _fp_b(batch([1.0, 2.0])) != _fp_b(batch([1.0, 2.5]))


def _fp_b(cmd):
    return gq.command_fingerprint(cmd, "float32", batched=True)


_CHILD = """
import json, sys
sys.path.insert(0, {mods!r})  # (jax_enable_x64 left off, as the CLI runs float32; the tests run with it on)
import geoquad_jax as gq
from geoquad_jax import basin
import gq_fp_one as one
fps = {{
    "one": gq.command_fingerprint(one.make()),
    "lambda": gq.command_fingerprint(one.make_lambda()),
    "closure": gq.command_fingerprint(one.make_closure(0.3)),
    "section7": gq.command_fingerprint(gq.maneuvers.paper_section7(), "float64"),
    "hover": gq.command_fingerprint(basin.default_command("position")),
}}
cfg = basin.BasinConfig(**{study!r}, command=one.make())
res = basin.run_study(cfg, {out!r}, chunk_size={chunk}, progress=False, resume=True)
got = basin.load_study({out!r}, command=one.make())
print(json.dumps(dict(fps=fps, intact=res.timing["chunks_intact"], computed=res.timing["chunks"], n=got.n)))
"""


@pytest.mark.slow  # a second Python process that imports JAX and compiles the study
def test_fresh_process_rebuilds_the_same_command(mods, study, tmp_path):
    """A fresh interpreter (another hash seed, jax_enable_x64 off) rebuilds the commands from
    their modules: the same fingerprints, and the study folder resumes (nothing left to
    compute) and loads."""
    m, mod_dir = mods
    out = _copy(study["ref"], tmp_path)
    code = _CHILD.format(mods=mod_dir, study=STUDY, out=out, chunk=CHUNK)
    env = dict(os.environ, PYTHONHASHSEED="12345", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    child = json.loads(r.stdout.strip().splitlines()[-1])
    assert child["fps"] == {
        "one": _fp(m["one"].make()),
        "lambda": _fp(m["one"].make_lambda()),
        "closure": _fp(m["one"].make_closure(0.3)),
        "section7": _fp(gq.maneuvers.paper_section7(), "float64"),
        "hover": _fp(basin.default_command("position")),
    }
    assert (child["intact"], child["computed"], child["n"]) == (2, 0, 64)


# ------------------------------------------------------------------------------------------
# study folders


def _cfg(cmd=None, **kw):
    return basin.BasinConfig(**{**STUDY, **kw}, command=cmd)


def _run(cfg, out, **kw):
    return basin.run_study(cfg, out, chunk_size=CHUNK, progress=False, **kw)


def _copy(src, tmp_path, name="s"):
    out = str(tmp_path / name)
    shutil.copytree(src, out)
    return out


def _manifest(out, name="manifest.json"):
    with open(os.path.join(out, name)) as f:
        return json.load(f)


def _edit(out, fn, name="manifest.json"):
    m = fn(_manifest(out, name))
    with open(os.path.join(out, name), "w") as f:
        json.dump(m, f, indent=1, sort_keys=True)


@pytest.fixture(scope="module")
def study(mods, tmp_path_factory):
    """The module's command (module one's ``Rd``): a complete folder, a folder interrupted
    after chunk 0, and a two-process folder; one compilation."""
    m, _ = mods
    cfg = _cfg(m["one"].make())
    ref = str(tmp_path_factory.mktemp("ref"))
    res = _run(cfg, ref)
    part = str(tmp_path_factory.mktemp("part"))
    assert _run(cfg, part, max_chunks=1).n == 32
    mp = str(tmp_path_factory.mktemp("mp"))
    for r in range(2):
        _run(cfg, mp, process_index=r, process_count=2)
    return dict(cfg=cfg, ref=ref, res=res, part=part, mp=mp)


def _others(m):
    """Commands a resume must refuse: (what, command)."""
    return [
        ("a lambda with another constant", m["two"].make_lambda()),
        ("a function of the same name in another module", m["two"].make()),
        ("a closure over a changed value", m["one"].make_closure(0.31)),
    ]


def test_manifest_and_chunks_record_the_fingerprint(study):
    cfg, ref = study["cfg"], study["ref"]
    man = _manifest(ref)
    fp = cfg.to_dict()["command_fingerprint"]
    assert man["manifest_version"] == _store.MANIFEST_VERSION == 2
    assert man["config"]["command_fingerprint"] == fp and "fingerprint" in man["config"]["command"][0]
    assert man["config"]["command"][0]["Rd"] == "gq_fp_one.Rd"  # the readable label stays
    sha = _store.config_sha256(man["config"])
    for c in ("0", "1"):
        assert man["chunks"][c]["command_fingerprint"] == fp and man["chunks"][c]["config_sha256"] == sha
        with np.load(os.path.join(ref, f"chunk_00000{c}.npz")) as z:
            assert json.loads(z[_store.CONFIG_ARRAY].tobytes()) == man["config"]
    assert "accepted_command_changes" not in man


def test_resume_refuses_another_command(mods, study, tmp_path):
    m, _ = mods
    for what, cmd in _others(m):
        out = _copy(study["part"], tmp_path, what.replace(" ", "_"))
        before = sorted(os.listdir(out))
        with pytest.raises(ValueError, match=r"another command .*segment 0: Rd .*computes something else") as err:
            _run(_cfg(cmd), out, resume=True)
        assert "accept_command_change" in str(err.value), what
        assert sorted(os.listdir(out)) == before, what  # nothing written


def test_multi_process_folder_refuses_another_command(mods, study, tmp_path):
    m, _ = mods
    out = _copy(study["mp"], tmp_path)
    other = _cfg(m["two"].make())
    with pytest.raises(ValueError, match=r"another command \(manifest\.p0of2\.json: .*segment 0: Rd"):
        _run(other, out, process_index=1, process_count=2, resume=True)
    # a process that ran another command (its manifest written as the runner writes it): no merge
    _edit(out, lambda mm: {**mm, "config": other.to_dict()}, "manifest.p1of2.json")
    with pytest.raises(
        ValueError, match=r"disagree on config \(command \(fingerprint .*segment 0: Rd .*manifest.p1of2.json"
    ):
        basin.load_study(out, command=m["one"].make())


def test_load_study_checks_the_given_command(mods, study):
    m, _ = mods
    ref, res = study["ref"], study["res"]
    got = basin.load_study(ref, command=m["same"].make())  # the same code from another module
    for k, v in res.data.items():
        np.testing.assert_array_equal(got.data[k], v, err_msg=k)
    for _what, cmd in _others(m):
        with pytest.raises(ValueError, match=r"not the one the study ran .*segment 0: Rd .*computes something else"):
            basin.load_study(ref, command=cmd)
    with pytest.warns(UserWarning, match="another command than the default"):
        assert basin.load_study(ref).n == 64


def test_edited_manifest_config_is_refused(study, tmp_path):
    """Issue 23: old data never come back labelled with hand-edited config values."""
    out = _copy(study["ref"], tmp_path)

    def edit(mm):
        mm["config"].update(omega_max=7.0, psi_tol=1e-3)
        return mm

    _edit(out, edit)
    pattern = r"chunk_000000\.npz: computed with another config .*differs in: omega_max, psi_tol.*edited after"
    with pytest.raises(ValueError, match=pattern):
        basin.load_study(out, command=study["cfg"].command)
    with pytest.warns(UserWarning, match="treated as missing"):
        assert basin.load_study(out, command=study["cfg"].command, allow_partial=True).n == 0
    edited = study["cfg"].replace(omega_max=7.0, psi_tol=1e-3)  # the config the edited manifest claims
    with pytest.raises(ValueError, match=r"another config than its manifest's.*omega_max, psi_tol"):
        _run(edited, out, resume=True)


def test_accept_command_change_is_explicit_and_recorded(study, tmp_path):
    out = _copy(study["part"], tmp_path)
    fp_a = study["cfg"].to_dict()["command_fingerprint"]
    new = _cfg()  # the default command (R_d = I, hover thrust) instead of the module's yaw 0.3
    fp_new = new.to_dict()["command_fingerprint"]
    with pytest.raises(ValueError, match="another command"):
        _run(new, out, resume=True)
    res = _run(new, out, resume=True, accept_command_change=True)
    assert (res.timing["chunks_intact"], res.timing["chunks"]) == (1, 1)
    man = _manifest(out)
    assert [r["command_fingerprint"] for r in man["accepted_command_changes"]] == [fp_a]
    assert man["accepted_command_changes"][0]["command"][0]["Rd"] == "gq_fp_one.Rd"
    assert (man["chunks"]["0"]["command_fingerprint"], man["chunks"]["1"]["command_fingerprint"]) == (fp_a, fp_new)
    # load_study tells: a warning naming both, and the chunk entries
    with pytest.warns(UserWarning, match=r"mixes 2 commands .*" + fp_a[:16] + r"\.\.\.: chunks 0;"):
        got = basin.load_study(out)
    assert got.manifest["chunks"]["0"]["command_fingerprint"] == fp_a
    # chunk 0 is the old command's (kept, not recomputed), chunk 1 the new one's
    only_new = str(tmp_path / "new")
    ref_new = _run(new, only_new)
    for k, v in study["res"].data.items():
        np.testing.assert_array_equal(got.data[k][:32], v[:32], err_msg=k)
        np.testing.assert_array_equal(got.data[k][32:], ref_new.data[k][32:], err_msg=k)
    with pytest.raises(ValueError, match="not the one the study ran"):
        basin.load_study(out, command=study["cfg"].command)
    # the mix was accepted once: a plain resume of the same (new) command now goes through
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _run(new, out, resume=True).timing["chunks_intact"] == 2
    assert _manifest(out)["accepted_command_changes"] == man["accepted_command_changes"]
    # nothing but the command is accepted
    with pytest.raises(ValueError, match=r"different config \(differs in: omega_max"):
        _run(new.replace(omega_max=4.0), out, resume=True, accept_command_change=True)


def _make_legacy(out):
    """Rewrite a folder as geoquad_jax wrote it before fingerprints (manifest version 1)."""
    man = _manifest(out)
    man["manifest_version"] = 1
    man["config"] = _store.strip_fingerprints(man["config"])
    for c, e in man["chunks"].items():
        path = os.path.join(out, e["file"])
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != _store.CONFIG_ARRAY}
        raw = _store.npz_bytes(arrays)
        open(path, "wb").write(raw)
        man["chunks"][c] = {"file": e["file"], "n": e["n"], "sha256": _store.sha256(raw)}
    _edit(out, lambda _: man)


def test_old_folders_load_and_resume_with_a_warning(study, tmp_path):
    out = _copy(study["ref"], tmp_path)
    _make_legacy(out)
    with pytest.warns(UserWarning, match=r"2 chunk file\(s\) .*cannot be checked"):
        got = basin.load_study(out, command=study["cfg"].command)
    for k, v in study["res"].data.items():
        np.testing.assert_array_equal(got.data[k], v, err_msg=k)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = _run(study["cfg"], out, resume=True)
    said = " | ".join(str(w.message) for w in rec)
    assert "manifest.json in" in said and "predate command fingerprints" in said, said
    assert "2 chunk file(s)" in said and "cannot be checked" in said, said
    assert (res.timing["chunks_intact"], res.timing["chunks"]) == (2, 0)


def test_committed_basin_1e6_manifest_still_reads(tmp_path):
    """docs/results/basin_1e6 holds a version-1 manifest (its chunks are not committed)."""
    src = os.path.join(ROOT, "docs", "results", "basin_1e6", "manifest.json")
    man = _store.read_manifest(src)
    assert man["manifest_version"] == 1 and not _store.has_fingerprint(man["config"])
    cfg = basin.BasinConfig.from_dict(man["config"])  # the default position command, rebuilt
    assert _store.compare_configs(man["config"], cfg.to_dict()) == ([], True)
    out = tmp_path / "basin_1e6"
    out.mkdir()
    shutil.copy(src, out / "manifest.json")
    with pytest.raises(ValueError, match=r"chunk_000000\.npz: listed in a manifest but missing"):
        basin.load_study(str(out))


def test_cli_help_and_check(capsys, tmp_path):
    from geoquad_jax import cli

    with pytest.raises(SystemExit):
        cli.main(["basin", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--accept-command-change" in out and "fingerprint" in out
    assert cli.main(["basin", "--accept-command-change", "--out", str(tmp_path / "x")]) == 2
    assert "--accept-command-change applies to --resume only" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# the same fingerprint where other results name their command: falsifier, tuner


def test_falsifier_results_name_the_command_and_replay_checks_it(mods, tmp_path, capsys):
    from geoquad_jax import cli
    from geoquad_jax import falsify as F
    from geoquad_jax._fingerprint import CommandMismatchError

    m, _ = mods
    kw = dict(mode="attitude", t_final=0.02, dt=0.01)
    cfg = F.FalsifyConfig(region=F.Region("prop1"), **kw)
    d = cfg.to_dict()
    fp_default = _fp(basin.default_command("attitude"))
    assert d["command_fingerprint"] == fp_default
    state = {"x": [0.0] * 3, "v": [0.0] * 3, "R": np.eye(3).tolist(), "omega": [0.0] * 3}
    snippet = F.state_snippet(state, cfg)
    assert f"command_fingerprint={fp_default!r}" in snippet
    s0 = gq.State(**{k: np.asarray(v, np.float32) for k, v in state.items()})
    other = _fp(m["one"].make())
    with pytest.raises(CommandMismatchError, match="not the one the result names"):
        F.replay(s0, **kw, command_fingerprint=other)  # refused before anything runs
    # the CLI replay of a result that searched another command: refused, one line, exit 2
    other_cfg = F.FalsifyConfig(region=F.Region("box"), command=m["one"].make(), **kw).to_dict()
    assert other_cfg["command_fingerprint"] == other
    path = tmp_path / "result.json"
    path.write_text(json.dumps({"config": other_cfg, "worst": [{"state": state, "class_name": "converged"}]}))
    assert cli.main(["falsify", "--replay", f"{path}:0"]) == 2
    assert "searched another one" in capsys.readouterr().err


def test_tuner_groups_have_fingerprints():
    """The tuner's result.json names each scenario group's command by this fingerprint: the
    group's maneuver over its batch of instances (params batched on axis 0; here the circle
    group's structure, built without the group's bound computation)."""
    from geoquad_tuning.scenarios import _circle_xd

    def circles(w):
        prm = {"r": jnp.ones_like(jnp.asarray(w)), "w": jnp.asarray(w)}
        return gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=_circle_xd, b1d=(1.0, 0.0, 0.0), params=prm))])

    fp = lambda man: gq.command_fingerprint(man, "float32", batched=True)  # noqa: E731
    assert fp(circles([1.0, 2.0])) == fp(circles([1.0, 2.0])) != fp(circles([1.0, 2.2]))
    # a batch of instances hashes every instance: the first instance alone is another fingerprint
    assert gq.command_fingerprint(circles(1.0), "float32") != fp(circles([1.0, 2.0]))
