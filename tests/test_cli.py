"""Tests of the ``geoquad`` command line (issue 11): every bad argument gives a one-line
error (no traceback, non-zero exit) before anything is compiled or simulated.

The bad-argument cases run in-process through ``geoquad_jax.cli.main`` with a guard that
fails the test if any computation is reached (QuadParams.paper, simulate, run_study, the
tuner, jax.distributed, the host-device setup); three cases run in a subprocess (the real
exit code; the unreachable coordinator).  The whole file takes a few seconds.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys

import pytest

import geoquad_jax as gq
from geoquad_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# the shortest valid command line of each sub-command (before the option under test)
BASE = {
    "maneuver": ["maneuver", "paper"],
    "basin": ["basin", "--no-progress", "--no-plots"],
    "certify": ["certify"],
    "tune": ["tune", "--no-figures"],
}


class ComputeReached(BaseException):  # BaseException: main() does not turn it into a message
    pass


@pytest.fixture
def no_compute(monkeypatch):
    """Fail if a command gets past its validation to any computation."""

    def guard(what):
        def f(*a, **k):
            raise ComputeReached(what)

        return f

    import jax

    import geoquad_jax.basin as basin
    import geoquad_jax.basin._cli as basin_cli
    import geoquad_jax.certificates as C
    import geoquad_tuning.basin_task  # noqa: F401  (imported before the guards: it binds BasinConfig)

    monkeypatch.setattr(gq.QuadParams, "paper", guard("QuadParams.paper"))
    monkeypatch.setattr(gq, "simulate", guard("simulate"))
    monkeypatch.setattr(basin, "run_study", guard("run_study"))
    monkeypatch.setattr(basin, "BasinConfig", guard("BasinConfig"))
    monkeypatch.setattr(basin_cli, "_set_host_devices", guard("host devices"))
    monkeypatch.setattr(basin_cli, "_connect_distributed", guard("jax.distributed"))
    monkeypatch.setattr(jax.distributed, "initialize", guard("jax.distributed.initialize"))
    monkeypatch.setattr(C, "prop3_certificate", guard("prop3_certificate"))
    monkeypatch.setattr(C, "prop6_certificate", guard("prop6_certificate"))
    for mod, names in (("geoquad_tuning.scenarios", ("make_task",)), ("geoquad_tuning.optimize", ("tune", "evaluate"))):
        try:  # (the tuner's modules are imported by `geoquad tune` only after its checks)
            m = importlib.import_module(mod)
        except ImportError:
            continue
        for n in names:
            monkeypatch.setattr(m, n, guard(f"{mod}.{n}"))


def run_main(argv, capsys):
    """(exit code, stdout, stderr) of cli.main(argv); argparse's exits are caught."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def error_lines(err: str) -> list:
    """stderr without argparse's usage lines (``usage: ...`` and its indented continuations)."""
    return [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("usage:", " "))]


def assert_one_line_error(sub, code, out, err, needle):
    assert code not in (0, None), (code, out, err)
    assert "Traceback" not in out + err, err
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert lines[0].startswith(f"geoquad {sub}: error: "), lines[0]
    assert needle.lower() in lines[0].lower(), (needle, lines[0])
    return lines[0]


# --------------------------------------------------------------------------------------
# (extra argv, text the message must contain)
MANEUVER_BAD = [
    (["--dt", "0"], "--dt"),
    (["--dt", "-1e-3"], "--dt"),
    (["--dt", "nan"], "--dt"),
    (["--dt", "inf"], "--dt"),
    (["--dt", "fast"], "--dt"),
    (["--t-final", "0"], "--t-final"),
    (["--t-final", "-1"], "--t-final"),
    (["--t-final", "nan"], "--t-final"),
    (["--t-final", "1.0005"], "--t-final 1.0005 is not a whole number"),
    (["--t-final", "12", "--dt", "7e-3"], "whole number of steps --dt"),
    (["--t-final", "1e-4"], "--t-final"),  # shorter than one step
    (["--integrator", "rk5"], "rk5"),
    (["--heading-tol", "2"], "--heading-tol"),
    (["--heading-tol", "0"], "--heading-tol"),
    (["--heading-tol", "-0.1"], "--heading-tol"),
    (["--heading-tol", "nan"], "--heading-tol"),
    (["--thrust", "warp"], "--thrust"),
]

BASIN_BAD = [
    (["--samples", "0"], "--samples"),
    (["--samples", "-5"], "--samples"),
    (["--samples", "1.5"], "--samples"),
    (["--t-final", "0"], "--t-final"),
    (["--t-final", "-1"], "--t-final"),
    (["--dt", "0"], "--dt"),
    (["--dt", "nan"], "--dt"),
    (["--t-final", "0.201", "--dt", "2e-3"], "--t-final 0.201 is not a whole number"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**32)], "--seed"),
    (["--chunk-size", "0"], "--chunk-size"),
    (["--omega-max", "-1"], "--omega-max"),
    (["--omega-max", "nan"], "--omega-max"),
    (["--motor-limit", "0"], "--motor-limit"),
    (["--motor-limit", "inf"], "--motor-limit"),
    (["--n-strata", "0"], "--n-strata"),
    (["--psi1", "1"], "--psi1"),
    (["--psi1", "0"], "--psi1"),
    (["--x-radius", "-1"], "--x-radius"),
    (["--v-radius", "inf"], "--v-radius"),
    (["--integrator", "rk5"], "rk5"),
    (["--mode", "acrobatic"], "--mode"),
    (["--sampling", "sobol"], "--sampling"),
    (["--host-devices", "-3"], "--host-devices"),
    (["--resume", "--overwrite"], "--resume"),
    (["--coordinator", "127.0.0.1:12345"], "--num-processes"),
    (["--coordinator", "127.0.0.1:12345", "--num-processes", "2"], "--process-id"),
    (["--coordinator", "127.0.0.1:12345", "--process-id", "0"], "--num-processes"),
    (["--num-processes", "2"], "--coordinator"),
    (["--process-id", "1"], "--coordinator"),
    (["--num-processes", "2", "--process-id", "1"], "--coordinator"),
    (["--coordinator", "127.0.0.1:12345", "--num-processes", "2", "--process-id", "2"], "--process-id"),
    (["--coordinator", "127.0.0.1:12345", "--num-processes", "0", "--process-id", "0"], "--num-processes"),
    (["--coordinator", "127.0.0.1:12345", "--num-processes", "2", "--process-id", "-1"], "--process-id"),
    (["--coordinator", "127.0.0.1"], "--coordinator"),
    (["--coordinator", "127.0.0.1:0"], "--coordinator"),
    (["--coordinator", "127.0.0.1:99999"], "--coordinator"),
    (["--coordinator", ":12345"], "--coordinator"),
    (["--coordinator-timeout", "0"], "--coordinator-timeout"),
    (["--coordinator-timeout", "nan"], "--coordinator-timeout"),
]

CERTIFY_BAD = [
    (["--ev0", "nan"], "--ev0"),
    (["--ev0", "-1"], "--ev0"),
    (["--ev0", "inf"], "--ev0"),
    (["--kx", "0"], "--kx"),
    (["--kv", "-1"], "--kv"),
    (["--kR", "nan"], "--kR"),
    (["--kOmega", "inf"], "--kOmega"),
    (["--kx", "soft"], "--kx"),
    (["--kR", "1,2"], "--kR"),  # per axis takes three numbers (gains given partly are completed from the vehicle)
    (["--vehicle", "no_such_vehicle"], "--vehicle"),
    (["--paper", "--vehicle", "crazyflie"], "--paper"),
    (["--psi1", "0"], "--psi1"),
    (["--psi1", "1"], "--psi1"),
    (["--psi1", "nan"], "--psi1"),
    (["--B", "0"], "--B"),
    (["--B", "-1"], "--B"),
    (["--B", "nan"], "--B"),
    (["--mode", "attitude"], "--mode"),
    (["--scale", "huge"], "--scale"),
    (["--no-mass", "--kx", "1", "--kv", "1", "--kR", "1", "--kOmega", "1"], "--no-mass"),
]

TUNE_BAD = [
    (["--t-final", "0"], "--t-final"),
    (["--t-final", "-1"], "--t-final"),
    (["--t-final", "nan"], "--t-final"),
    (["--t-final", "1.0001"], "--t-final 1.0001 is not a whole number"),
    (["--t-final", "1e-3"], "--t-final"),  # shorter than one step
    (["--dt", "3e-3"], "--dt 0.003 does not divide"),  # the task's default horizon
    (["--task", "mixed", "--dt", "3e-3"], "--dt"),
    (["--dt", "0"], "--dt"),
    (["--dt", "-1"], "--dt"),
    (["--hover-n", "0"], "--hover-n"),
    (["--hover-n", "-2"], "--hover-n"),
    (["--max-deg", "nan"], "--max-deg"),
    (["--max-deg", "0"], "--max-deg"),
    (["--max-deg", "181"], "--max-deg"),
    (["--lr", "nan"], "--lr"),
    (["--lr", "-1"], "--lr"),
    (["--lr", "0"], "--lr"),
    (["--robust", "-1"], "--robust"),
    (["--robust", "2"], "--robust"),
    (["--robust", "1"], "--robust"),
    (["--speed", "0"], "--speed"),
    (["--speed", "-2"], "--speed"),
    (["--speed", "nan"], "--speed"),
    (["--speed", "1", "inf"], "--speed"),
    (["--iterations", "0"], "--iterations"),
    (["--patience", "0"], "--patience"),
    (["--psi1", "1.5"], "--psi1"),
    (["--seed", "-1"], "--seed"),
    (["--task", "backflip"], "--task"),
    (["--mode", "sideways"], "--mode"),
    (["--task", "section7", "--t-final", "4"], "--t-final"),
]

CASES = (
    [("maneuver", a, n) for a, n in MANEUVER_BAD]
    + [("basin", a, n) for a, n in BASIN_BAD]
    + [("certify", a, n) for a, n in CERTIFY_BAD]
    + [("tune", a, n) for a, n in TUNE_BAD]
)


@pytest.mark.parametrize("sub, extra, needle", CASES, ids=[f"{s}:{' '.join(a)}" for s, a, _ in CASES])
def test_bad_argument_one_line(sub, extra, needle, tmp_path, capsys, no_compute):
    out = tmp_path / "out"
    code, o, e = run_main(BASE[sub] + extra + ["--out", str(out)], capsys)
    assert_one_line_error(sub, code, o, e, needle)
    assert code == 2
    assert not out.exists() or not os.listdir(out)  # nothing written


def test_bad_name_one_line(capsys, no_compute):
    code, o, e = run_main(["maneuver", "circle"], capsys)
    assert_one_line_error("maneuver", code, o, e, "circle")


# --------------------------------------------------------------------------------------
# --out: checked before any computation in every sub-command
SUBS = ("maneuver", "basin", "certify", "tune")


def _certify(sub):  # certify computes nothing without --out unless asked: give it gains
    return ["--paper"] if sub == "certify" else []


@pytest.mark.parametrize("sub", SUBS)
def test_out_is_a_file(sub, tmp_path, capsys, no_compute):
    f = tmp_path / "a_file"
    f.write_text("x")
    code, o, e = run_main(BASE[sub] + _certify(sub) + ["--out", str(f)], capsys)
    assert_one_line_error(sub, code, o, e, "not a directory")
    assert f.read_text() == "x"


@pytest.mark.parametrize("sub", SUBS)
def test_out_under_a_file(sub, tmp_path, capsys, no_compute):
    f = tmp_path / "a_file"
    f.write_text("x")
    code, o, e = run_main(BASE[sub] + _certify(sub) + ["--out", str(f / "sub")], capsys)
    line = assert_one_line_error(sub, code, o, e, "--out")
    assert "cannot create" in line


@pytest.mark.parametrize("sub", SUBS)
def test_out_not_writable_access(sub, tmp_path, capsys, no_compute, monkeypatch):
    monkeypatch.setattr(cli.os, "access", lambda *a, **k: False)
    code, o, e = run_main(BASE[sub] + _certify(sub) + ["--out", str(tmp_path)], capsys)
    assert_one_line_error(sub, code, o, e, "is not writable")


@pytest.mark.parametrize("sub", SUBS)
def test_out_not_writable_real_write(sub, tmp_path, capsys, no_compute, monkeypatch):
    """os.access can say yes where a write fails (read-only mounts, ACLs, root on NFS...)."""

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(cli.tempfile, "mkstemp", deny)
    code, o, e = run_main(BASE[sub] + _certify(sub) + ["--out", str(tmp_path)], capsys)
    line = assert_one_line_error(sub, code, o, e, "is not writable")
    assert "Permission denied" in line


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root can write to a mode-0555 folder")
def test_out_read_only_folder(tmp_path, capsys, no_compute):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        code, o, e = run_main(["maneuver", "paper", "--out", str(d)], capsys)
        assert_one_line_error("maneuver", code, o, e, "not writable")
    finally:
        d.chmod(0o755)


def test_out_empty(capsys, no_compute):
    code, o, e = run_main(["maneuver", "paper", "--out", ""], capsys)
    assert_one_line_error("maneuver", code, o, e, "--out")


def test_prepare_out_creates_nested(tmp_path):
    p = tmp_path / "a" / "b"
    assert cli.prepare_out(str(p)) == str(p)
    assert p.is_dir() and os.listdir(p) == []  # the write probe leaves nothing behind


# --------------------------------------------------------------------------------------
# basin folders with broken manifests: the file is named, no KeyError / AttributeError
MANIFESTS = [
    ("manifest.json", '{"format": "geoquad_jax.basin", "config": {"mode": "att', "JSON error"),
    ("manifest.json", "", "JSON error"),
    ("manifest.json", b"\xff\xfe\x00garbage", "JSON error"),
    ("manifest.json", "[]", "expected a JSON object"),
    ("manifest.json", '"just a string"', "expected a JSON object"),
    ("manifest.json", '{"config": [1, 2]}', "'config'"),
    ("manifest.json", '{"versions": "jax"}', "'versions'"),
    ("manifest.json", '{"chunks": []}', "'chunks'"),
    ("manifest.json", '{"chunk_size": "32"}', "'chunk_size'"),
    ("manifest.json", '{"process_index": 0.5}', "'process_index'"),
    ("manifest.json", '{"chunks": {"0": {}}}', "'file'"),
    ("manifest.json", '{"chunks": {"0": {"file": "chunk_000000.npz"}}}', "'sha256'"),
    ("manifest.json", '{"chunks": {"0": "chunk_000000.npz"}}', "chunk 0"),
    ("manifest.json", '{"chunks": {"first": {"file": "c.npz", "sha256": "ab"}}}', "'first'"),
    ("manifest.json", '{"chunks": {"0": {"file": 3, "sha256": "ab"}}}', "'file'"),
    ("manifest.json", '{"chunks": {"0": {"file": "../../etc/passwd", "sha256": "ab"}}}', "file name"),
    ("manifest.p1of2.json", '{"chunks": {"0": {"fi', "JSON error"),  # another process's manifest
]


@pytest.mark.parametrize("resume", [True, False], ids=["resume", "fresh"])
@pytest.mark.parametrize("name, text, needle", MANIFESTS, ids=[f"{n}:{t[:24]!r}" for n, t, _ in MANIFESTS])
def test_bad_manifest_named(name, text, needle, resume, tmp_path, capsys, no_compute):
    out = tmp_path / "study"
    out.mkdir()
    (out / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    argv = BASE["basin"] + ["--out", str(out)] + (["--resume"] if resume else [])
    code, o, e = run_main(argv, capsys)
    line = assert_one_line_error("basin", code, o, e, needle)
    assert str(out / name) in line
    assert code == 2


def test_other_json_files_are_not_manifests(tmp_path, capsys, no_compute):
    """Only manifest.json and manifest.pRofP.json are manifests (as in the library)."""
    out = tmp_path / "study"
    out.mkdir()
    (out / "manifest_notes.json").write_text("{not json")
    with pytest.raises(ComputeReached):
        cli.main(BASE["basin"] + ["--out", str(out)])


def test_bad_manifest_of_a_process_of_a_distributed_run(tmp_path, capsys, no_compute):
    out = tmp_path / "study"
    out.mkdir()
    (out / "manifest.p0of2.json").write_text('{"chunks": {"0": {}}}')
    argv = BASE["basin"] + [
        "--out",
        str(out),
        "--resume",
        "--coordinator",
        "127.0.0.1:12345",
        "--num-processes",
        "2",
        "--process-id",
        "1",
    ]
    code, o, e = run_main(argv, capsys)
    assert "manifest.p0of2.json" in assert_one_line_error("basin", code, o, e, "'file'")


def test_overwrite_skips_the_manifests_it_deletes(tmp_path, capsys, no_compute):
    """--overwrite replaces the study: a broken manifest there is no error (validation passes
    and the run reaches its first computation, here the guard)."""
    out = tmp_path / "study"
    out.mkdir()
    (out / "manifest.json").write_text("{trunc")
    with pytest.raises(ComputeReached):
        cli.main(BASE["basin"] + ["--out", str(out), "--overwrite"])
    assert (out / "manifest.json").exists()  # nothing deleted before the run starts


# --------------------------------------------------------------------------------------
# valid command lines pass validation (and reach the first computation: the guard)
GOOD = [
    ["maneuver", "paper", "--t-final", "1", "--dt", "2e-3", "--integrator", "rkmk4", "--heading-tol", "0.2"],
    ["maneuver", "paper", "--t-final", "0.003", "--dt", "1e-3"],  # t_final/dt = 2.9999999999999996
    ["basin", "--t-final", "0.2", "--samples", "64", "--seed", str(2**32 - 1), "--omega-max", "0"],
    ["basin", "--resume", "--host-devices", "1", "--motor-limit", "20"],
    ["basin", "--coordinator", "127.0.0.1:12345", "--num-processes", "1", "--process-id", "0"],
    ["basin", "--coordinator", "[::1]:12345", "--num-processes", "2", "--process-id", "1"],
    ["certify", "--paper"],
    ["certify", "--kx", "16", "--kv", "5.6", "--kR", "8.81", "--kOmega", "2.54", "--psi1", "0.1", "--ev0", "0"],
    ["certify", "--paper", "--no-mass", "--mode", "velocity", "--B", "50"],
    ["tune", "--task", "section7"],
    ["tune", "--task", "hover", "--t-final", "0.2", "--dt", "0.01", "--max-deg", "180", "--robust", "0"],
    ["tune", "--task", "mixed", "--speed", "1", "2.5", "--robust", "0.2", "--lr", "1e-3"],
]


@pytest.mark.parametrize("argv", GOOD, ids=[" ".join(a) for a in GOOD])
def test_good_arguments_pass_validation(argv, tmp_path, capsys, no_compute):
    with pytest.raises(ComputeReached):
        cli.main(argv + ["--out", str(tmp_path / "out")])
    assert "error" not in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# main(): the one place that turns errors into one line


@pytest.mark.parametrize(
    "exc, code",
    [
        (ValueError("bad value\n  on two lines"), 2),
        (TypeError("bad type"), 2),
        (KeyError("file"), 2),
        (json.JSONDecodeError("Expecting value", "x", 0), 2),
        (OSError(28, "No space left on device"), 1),
        (cli.CLIError("runtime trouble", code=1), 1),
        (cli.CLIError("usage trouble"), 2),
    ],
    ids=lambda v: type(v).__name__ if isinstance(v, BaseException) else str(v),
)
def test_main_turns_errors_into_one_line(exc, code, monkeypatch, capsys, tmp_path):
    import geoquad_jax._cli_maneuver as m

    def boom(args):
        raise exc

    monkeypatch.setattr(m, "run", boom)
    got, o, e = run_main(["maneuver", "paper", "--out", str(tmp_path)], capsys)
    assert got == code
    assert_one_line_error("maneuver", got, o, e, "")
    assert e.count("\n") == 1
    if isinstance(exc, KeyError):
        assert "missing key 'file'" in e


def test_debug_env_reraises(monkeypatch, tmp_path, no_compute):
    monkeypatch.setenv("GEOQUAD_DEBUG", "1")
    with pytest.raises(cli.CLIError, match="whole number"):
        cli.main(["maneuver", "paper", "--t-final", "1.0005", "--out", str(tmp_path)])


def test_keyboard_interrupt(monkeypatch, capsys, tmp_path):
    import geoquad_jax._cli_maneuver as m

    def stop(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(m, "run", stop)
    code, o, e = run_main(["maneuver", "paper", "--out", str(tmp_path)], capsys)
    assert code == 130 and "interrupted" in e and "Traceback" not in e


def test_usage_exit_carries_the_message(capsys):
    with pytest.raises(SystemExit, match="--iterations") as ei:
        cli.main(["tune", "--iterations", "0"])
    assert ei.value.code == 2


def test_help_documents_debug_env(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    assert "GEOQUAD_DEBUG=1" in out and "traceback" in out


def test_basin_help_mentions_timeout(capsys):
    with pytest.raises(SystemExit):
        cli.main(["basin", "--help"])
    out = capsys.readouterr().out
    assert "--coordinator-timeout" in out and "TCP pre-check" in " ".join(out.split())


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_certify_paper_runs(tmp_path, capsys):
    """The one good run in this file (cheap): writes certificate.json into a fresh --out."""
    out = tmp_path / "cert" / "nested"
    assert cli.main(["certify", "--paper", "--scale", "none", "--out", str(out)]) == 0
    o = capsys.readouterr().out
    assert "verdict" in o and "margin" in o
    assert json.loads((out / "certificate.json").read_text())["mode"] == "position"


# --------------------------------------------------------------------------------------
# subprocesses: the real exit code, no traceback, the coordinator timeout


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("GEOQUAD_DEBUG", None)
    return env


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["maneuver", "paper", "--dt", "0"], "argument --dt"),  # argparse
        (["maneuver", "paper", "--t-final", "1.0005"], "whole number"),  # CLIError (python -m: one class)
    ],
)
def test_subprocess_exit_code(argv, needle, tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "geoquad_jax.cli", *argv, "--out", str(tmp_path / "o")],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(tmp_path),
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_unreachable_coordinator_fails_fast(tmp_path):
    """Process 1 of 2 with nobody serving 127.0.0.1:1: a one-line error within the timeout
    (JAX alone waits initialization_timeout, then aborts the process with a C++ stack trace)."""
    argv = [
        "basin",
        "--coordinator",
        "127.0.0.1:1",
        "--num-processes",
        "2",
        "--process-id",
        "1",
        "--coordinator-timeout",
        "2",
        "--samples",
        "8",
        "--t-final",
        "0.01",
        "--dt",
        "1e-3",
        "--no-progress",
        "--no-plots",
        "--out",
        str(tmp_path / "o"),
    ]
    r = subprocess.run(
        [sys.executable, "-m", "geoquad_jax.cli", *argv],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
        cwd=str(tmp_path),
    )
    assert r.returncode == 1, r.stderr  # (the 60 s subprocess timeout fails a hang)
    assert "Traceback" not in r.stdout + r.stderr and "stack trace" not in r.stderr
    errs = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(errs) == 1 and errs[0].startswith("geoquad basin: error: cannot reach the coordinator"), r.stderr
    assert "127.0.0.1:1" in errs[0] and "--coordinator-timeout" in errs[0]
    assert "waiting up to 2 s" in r.stderr  # said while waiting
