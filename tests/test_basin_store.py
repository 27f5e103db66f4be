"""Tests of the basin study folder (issue 11): loads and resumes verify every chunk (SHA-256
and index range), resume counts chunks written by any process layout, file modes follow the
umask, corrupt manifests are named, and a study killed (SIGKILL) at many points resumes to
the byte-identical folder of an uninterrupted run.

All studies share one tiny config (and chunk size), so the compiled chunk function is built
once per process (``compile_chunk`` caches it; the program does not depend on n_samples).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

from geoquad_jax import basin
from geoquad_jax.basin import _store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(mode="attitude", n_samples=96, t_final=0.1, dt=5e-3, omega_max=5.0)
CHUNK = 32


@pytest.fixture(scope="module")
def cfg():
    return basin.BasinConfig(**TINY)


@pytest.fixture(scope="module")
def reference(cfg, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ref"))
    res = basin.run_study(cfg, out, chunk_size=CHUNK, progress=False)
    assert res.timing["chunks"] == 3
    return out, res


def _run(cfg, out, **kw):
    return basin.run_study(cfg, out, chunk_size=CHUNK, progress=False, **kw)


def _files(out):
    names = sorted(f for f in os.listdir(out) if f.startswith("chunk_") or f.startswith("manifest"))
    return {f: open(os.path.join(out, f), "rb").read() for f in names}


def _manifests(out):
    return sorted(f for f in os.listdir(out) if f.startswith("manifest"))


def _temps(out, pid=None):
    """Temporary files in ``out`` (only those written by process ``pid``: their names hold it)."""
    return sorted(f for f in os.listdir(out) if f.endswith(".tmp") and (pid is None or f".p{pid}." in f))


def _assert_same_data(got: dict, want: dict):
    assert sorted(got) == sorted(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype, k
        np.testing.assert_array_equal(got[k], v, err_msg=k)


def _copy(reference, tmp_path, name="s"):
    out = str(tmp_path / name)
    shutil.copytree(reference[0], out)
    return out


def _edit_manifest(path, fn):
    with open(path) as f:
        m = json.load(f)
    m = fn(m)
    with open(path, "w") as f:
        json.dump(m, f, indent=1, sort_keys=True)


def _set_sha(out, c):
    """Make manifest.json record chunk c's current file hash (so only the index check can catch it)."""
    sha = _store.sha256(open(os.path.join(out, _store.chunk_name(c)), "rb").read())

    def fn(m):
        m["chunks"][str(c)]["sha256"] = sha
        return m

    _edit_manifest(os.path.join(out, "manifest.json"), fn)


def _resume_fixes(cfg, reference, out, n_bad):
    """A resume recomputes exactly the bad chunks, saying so once, and gives the reference folder."""
    ref_out, ref = reference
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = _run(cfg, out, resume=True)
    said = [str(w.message) for w in rec if "failed verification" in str(w.message)]
    assert len(said) == 1 and "recomputed" in said[0], [str(w.message) for w in rec]
    assert res.timing["chunks"] == n_bad and res.timing["chunks_bad"] == n_bad
    assert res.timing["chunks_intact"] == 3 - n_bad
    assert _files(out) == _files(ref_out)
    _assert_same_data(res.data, ref.data)
    _assert_same_data(basin.load_study(out).data, ref.data)
    assert not _temps(out)


# ------------------------------------------------------------------------------------------
# verified loads, and resumes that recompute what is bad


def test_duplicated_chunk_file(cfg, reference, tmp_path):
    """`cp chunk_000001.npz chunk_000002.npz`: no longer loaded as 32 duplicate indices."""
    _, ref = reference
    out = _copy(reference, tmp_path)
    bad = os.path.join(out, "chunk_000002.npz")
    shutil.copyfile(os.path.join(out, "chunk_000001.npz"), bad)
    with pytest.raises(ValueError) as err:
        basin.load_study(out)
    msg = str(err.value)
    assert bad in msg and "SHA-256 mismatch" in msg and "holds 32..63" in msg and "expected 64..95" in msg
    with pytest.warns(UserWarning, match=re.escape(bad)):
        part = basin.load_study(out, allow_partial=True)
    assert part.n == 64 and sorted(part.manifest["chunks"]) == ["0", "1"]
    np.testing.assert_array_equal(part.data["index"], np.arange(64))
    _assert_same_data(part.data, {k: v[:64] for k, v in ref.data.items()})
    _resume_fixes(cfg, reference, out, 1)


def _dup(out):
    shutil.copyfile(os.path.join(out, "chunk_000001.npz"), os.path.join(out, "chunk_000002.npz"))
    _set_sha(out, 2)


def _rewrite(out, fn):
    path = os.path.join(out, "chunk_000002.npz")
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    _store.atomic_write(path, _store.npz_bytes(fn(data)))
    _set_sha(out, 2)


def _reverse(out):
    _rewrite(out, lambda d: {k: v[::-1] for k, v in d.items()})


def _duplicate_row(out):
    _rewrite(out, lambda d: {k: np.concatenate([v[:1], v[:-1]]) for k, v in d.items()})


def _short(out):
    _rewrite(out, lambda d: {k: v[:-1] for k, v in d.items()})


def _garbage(out):
    open(os.path.join(out, "chunk_000002.npz"), "wb").write(b"not a zip file at all")
    _set_sha(out, 2)


def _missing(out):
    os.unlink(os.path.join(out, "chunk_000002.npz"))


@pytest.mark.parametrize(
    "damage, problem",
    [
        (_dup, "wrong indices: holds 32..63 (32 samples), expected 64..95"),
        (_reverse, "out of order"),
        (_duplicate_row, "with duplicates"),
        (_short, "holds 64..94 (31 samples), expected 64..95"),
        (_garbage, "unreadable as .npz"),
        (_missing, "listed in a manifest but missing"),
    ],
)
def test_bad_chunk_with_matching_hash(cfg, reference, tmp_path, damage, problem):
    """The index range is checked on its own: a chunk whose recorded hash was updated too."""
    out = _copy(reference, tmp_path)
    damage(out)
    path = os.path.join(out, "chunk_000002.npz")
    with pytest.raises(ValueError, match=re.escape(path) + ".*" + re.escape(problem)) as err:
        basin.load_study(out)
    assert "SHA-256" not in str(err.value)
    with pytest.warns(UserWarning, match=re.escape(problem)):
        assert basin.load_study(out, allow_partial=True).n == 64
    _resume_fixes(cfg, reference, out, 1)


def test_flipped_byte(cfg, reference, tmp_path):
    out = _copy(reference, tmp_path)
    path = os.path.join(out, "chunk_000001.npz")
    raw = bytearray(open(path, "rb").read())
    raw[len(raw) // 2] ^= 0x01
    open(path, "wb").write(bytes(raw))
    with pytest.raises(ValueError, match=re.escape(path) + r": SHA-256 mismatch"):
        basin.load_study(out)
    _resume_fixes(cfg, reference, out, 1)


def test_truncated_manifest(cfg, reference, tmp_path):
    out = _copy(reference, tmp_path)
    path = os.path.join(out, "manifest.json")
    raw = open(path, "rb").read()
    for broken in (raw[: len(raw) // 2], b"", b"\xff\xfe{"):
        open(path, "wb").write(broken)
        with pytest.raises(ValueError, match=re.escape(repr(path)) + " is unreadable or corrupt"):
            basin.load_study(out)
        with pytest.raises(ValueError, match=re.escape(repr(path)) + " is unreadable or corrupt"):
            _run(cfg, out, resume=True)


def _del(key, field):
    def fn(m):
        del m["chunks"][key][field]
        return m

    return fn


def _set(path, value):
    def fn(m):
        d = m
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        return m

    return fn


def _drop_top(key):
    def fn(m):
        del m[key]
        return m

    return fn


@pytest.mark.parametrize(
    "edit, what",
    [
        (_del("1", "sha256"), "entry chunks['1']: missing 'sha256'"),
        (_del("0", "file"), "entry chunks['0']: missing 'file'"),
        (_set(("chunks", "1"), "x"), "entry chunks['1'] is 'x', not an object"),
        (_set(("chunks", "1", "n"), 5), "entry chunks['1']: n=5, but chunk 1 holds 32 samples"),
        (_set(("chunks", "1", "file"), "../chunk_000001.npz"), "entry chunks['1']: file '../chunk_000001.npz'"),
        (_set(("chunks", "1", "sha256"), "abc"), "entry chunks['1']: sha256='abc'"),
        (
            _set(("chunks", "7"), {"file": "chunk_000007.npz", "n": 32, "sha256": "0" * 64}),
            "entry chunks['7']: not a chunk number in 0..2",
        ),
        (_set(("chunks",), []), "entry 'chunks' is [], not an object"),
        (_drop_top("chunk_size"), "missing entry 'chunk_size'"),
        (_set(("n_chunks",), 4), "n_chunks=4 but 96 samples in chunks of 32 make 3"),
        (_set(("format",), "other"), "'format' is 'other'"),
        (lambda m: [m], "expected a JSON object, got list"),
    ],
)
def test_malformed_manifest(cfg, reference, tmp_path, edit, what):
    out = _copy(reference, tmp_path)
    path = os.path.join(out, "manifest.json")
    _edit_manifest(path, edit)
    pattern = re.escape(f"basin manifest {path!r} is malformed: {what}")
    with pytest.raises(ValueError, match=pattern):
        basin.load_study(out)
    with pytest.raises(ValueError, match=pattern):
        _run(cfg, out, resume=True)


# ------------------------------------------------------------------------------------------
# resuming a folder another process layout wrote


def _mtimes(out):
    return {f: os.stat(os.path.join(out, f)).st_mtime_ns for f in os.listdir(out) if f.startswith("chunk_")}


def test_two_process_folder_resumed_by_one(cfg, reference, tmp_path):
    ref_out, ref = reference
    out = str(tmp_path / "mp")
    assert _run(cfg, out, process_index=0, process_count=2).n == 64  # chunks 0, 2
    assert _run(cfg, out, process_index=1, process_count=2).n == 32  # chunk 1
    assert _manifests(out) == ["manifest.p0of2.json", "manifest.p1of2.json"]
    _assert_same_data(basin.load_study(out).data, ref.data)
    before = _mtimes(out)
    res = _run(cfg, out, resume=True)
    assert res.timing["chunks"] == 0 and res.timing["chunks_intact"] == 3 and res.timing["compile_s"] == 0.0
    assert _mtimes(out) == before  # no chunk file rewritten
    _assert_same_data(res.data, ref.data)
    # folded into one manifest.json, byte-identical to the one-process run's
    assert _manifests(out) == ["manifest.json"]
    assert _files(out) == _files(ref_out)
    _assert_same_data(basin.load_study(out).data, ref.data)


def test_half_of_a_two_process_folder_resumed_by_one(cfg, reference, tmp_path):
    """Process 0 of 2 ran alone and chunk 2 (its share) was damaged since: a one-process
    resume computes chunk 1 (never written) and chunk 2 (bad), and keeps chunk 0."""
    ref_out, ref = reference
    out = str(tmp_path / "half")
    _run(cfg, out, process_index=0, process_count=2)
    path = os.path.join(out, "chunk_000002.npz")
    raw = bytearray(open(path, "rb").read())
    raw[-100] ^= 0xFF
    open(path, "wb").write(bytes(raw))
    with pytest.warns(UserWarning, match="1 chunk file.*failed verification.*recomputed.*chunk_000002"):
        res = _run(cfg, out, resume=True)
    assert (res.timing["chunks"], res.timing["chunks_intact"], res.timing["chunks_bad"]) == (2, 1, 1)
    assert _files(out) == _files(ref_out)
    _assert_same_data(basin.load_study(out).data, ref.data)


def test_two_process_folder_resumed_by_three(cfg, reference, tmp_path):
    """With several processes the old manifests stay; load_study takes, per chunk, the entry
    the file verifies against (here a stale, wrong entry in one manifest is outvoted)."""
    ref_out, ref = reference
    out = str(tmp_path / "mp3")
    for r in range(2):
        _run(cfg, out, process_index=r, process_count=2)
    for r in range(3):
        res = _run(cfg, out, process_index=r, process_count=3, resume=True)
        assert res.timing["chunks"] == 0 and res.timing["chunks_intact"] == 1
    assert _manifests(out) == [
        "manifest.p0of2.json",
        "manifest.p0of3.json",
        "manifest.p1of2.json",
        "manifest.p1of3.json",
        "manifest.p2of3.json",
    ]
    _edit_manifest(os.path.join(out, "manifest.p0of2.json"), _set(("chunks", "0", "sha256"), "0" * 64))
    got = basin.load_study(out)
    _assert_same_data(got.data, ref.data)
    assert got.manifest["chunks"] == json.load(open(os.path.join(ref_out, "manifest.json")))["chunks"]
    for name in ("chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz"):
        assert _files(out)[name] == _files(ref_out)[name]


def test_manifests_that_disagree(cfg, reference, tmp_path):
    out = str(tmp_path / "dis")
    for r in range(2):
        _run(cfg, out, process_index=r, process_count=2)

    def rechunk(m):  # a valid manifest of another chunking
        m.update(chunk_size=48, n_chunks=2, chunks={})
        return m

    _edit_manifest(os.path.join(out, "manifest.p0of2.json"), rechunk)
    with pytest.raises(ValueError, match="disagree on chunk_size.*manifest.p0of2.json and manifest.p1of2.json"):
        basin.load_study(out)


# ------------------------------------------------------------------------------------------
# files: modes, temporary files


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_file_modes_follow_umask(cfg, tmp_path, umask):
    old = os.umask(umask)
    try:
        out = str(tmp_path / "modes")
        _run(cfg, out, max_chunks=2)
        _run(cfg, out, resume=True)  # rewrites the manifest, adds a chunk
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    modes = {f: os.stat(os.path.join(out, f)).st_mode & 0o777 for f in os.listdir(out)}
    assert sorted(modes) == ["chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz", "manifest.json", "summary.txt"]
    assert set(modes.values()) == {want}, {f: oct(m) for f, m in modes.items()}


def test_stale_temporary_files(cfg, reference, tmp_path):
    """A resume removes the temporary files killed writers leave (this writer's name form,
    the files this process owns) and nothing else."""
    out = _copy(reference, tmp_path)
    ours = [
        ".chunk_000001.npz.p123.0123abcd.tmp",
        ".manifest.json.p9.deadbeef.tmp",
        ".manifest.p1of2.json.p77.00ff00ff.tmp",
    ]
    foreign = [".chunk_000001.npz.123.tmp", "notes.tmp", ".chunk_000001.npz.p1.XYZ.tmp"]
    for f in ours + foreign:
        open(os.path.join(out, f), "wb").write(b"partial")
    res = _run(cfg, out, resume=True)
    assert res.timing["chunks"] == 0
    assert _temps(out) == sorted(foreign)
    # with several processes, each removes only its own share's debris
    for f in ours:
        open(os.path.join(out, f), "wb").write(b"partial")
    # process 0: not chunk 1 (process 1's) nor process 1's manifest; manifest.json is of another layout: process 0's
    assert _store.remove_stale_temps(out, 0, 2, 3) == [".manifest.json.p9.deadbeef.tmp"]
    assert sorted(_store.remove_stale_temps(out, 1, 2, 3)) == [
        ".chunk_000001.npz.p123.0123abcd.tmp",
        ".manifest.p1of2.json.p77.00ff00ff.tmp",
    ]


# ------------------------------------------------------------------------------------------
# SIGKILL at many points, resume each time: the byte-identical folder of an uninterrupted run

KILL = dict(TINY, n_samples=12 * CHUNK)  # 12 chunks; the same compiled program as TINY
KILL_CHILD = textwrap.dedent(
    f"""
    import sys, jax
    jax.config.update("jax_enable_x64", True)
    from geoquad_jax import basin
    cfg = basin.BasinConfig(**{KILL!r})
    res = basin.run_study(cfg, sys.argv[1], chunk_size={CHUNK}, progress=False, resume=True)
    print("complete", res.timing["chunks"])
    """
)
CHILD_TIMEOUT_S = 150  # per child: start, import, compile (~5-10 s), reach the planned point


def _listed(out, keys=False):
    path = os.path.join(out, "manifest.json")
    chunks = json.load(open(path))["chunks"] if os.path.exists(path) else {}
    return sorted(chunks, key=int) if keys else len(chunks)


def _landed(temps):
    kinds = {"manifest write" if t.startswith(".manifest") else "chunk write" for t in temps}
    return " + ".join(sorted(kinds)) or "between writes"


@pytest.mark.slow
def test_sigkill_and_resume(tmp_path):
    """Kill a running study (subprocess, SIGKILL) five times: once in a chunk write, once in
    the manifest write at the start of a resume, once in a manifest write after a chunk (the
    chunk file is then in place but not listed) and twice at random instants (fixed seed)
    0.3-3 s into the chunk loop.  After every kill the folder loads (allow_partial) with
    no bad chunk; the last resume completes it, recomputing no
    listed chunk, and the folder equals an uninterrupted run's byte for byte, with no
    temporary files left.  The test hook (``_store.TEST_WRITE_SLEEP_ENV``) makes the child
    pause halfway through every manifest/chunk write, which paces the child and opens the
    windows the planned kills aim at."""
    kcfg = basin.BasinConfig(**KILL)
    ref_out = str(tmp_path / "ref")
    ref = basin.run_study(kcfg, ref_out, chunk_size=CHUNK, progress=False)
    out = str(tmp_path / "killed")
    os.makedirs(out)
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    # the parent's XLA flags (the suite's code generation: the bytes must match the in-process run) without a device count
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    env[_store.TEST_WRITE_SLEEP_ENV] = "manifest=0.4,chunk=0.4"
    # the children share a persistent compilation cache (the first child's compile, ~5-10 s,
    # is then ~2 s for the others); the final byte comparison with the in-process run would
    # catch a cached executable that rounded differently
    env.update(
        JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )
    rng = np.random.default_rng(11)
    plans = ["chunk", "manifest-at-start", "random", "manifest-after-chunk", "random"]
    log = []
    for k, plan in enumerate(plans):
        errf = open(tmp_path / f"child{k}.err", "w+")
        p = subprocess.Popen([sys.executable, "-c", KILL_CHILD, out], env=env, stdout=subprocess.DEVNULL, stderr=errf)
        try:
            deadline = time.monotonic() + CHILD_TIMEOUT_S
            seen_chunk = False
            delay = None
            n_before = _listed(out)
            while True:
                if p.poll() is not None:
                    errf.seek(0)
                    tail = errf.read()[-3000:]
                    pytest.fail(f"child {k} ({plan}) exited with {p.returncode} before its kill:\n{tail}")
                if time.monotonic() > deadline:
                    pytest.fail(f"child {k} ({plan}) did not reach its kill point in {CHILD_TIMEOUT_S} s")
                temps = _temps(out, pid=p.pid)  # this child's (stale ones of killed children do not count)
                chunk_tmp = any(t.startswith(".chunk_") for t in temps)
                man_tmp = any(t.startswith(".manifest") for t in temps)
                seen_chunk = seen_chunk or chunk_tmp
                if plan == "manifest-at-start" and man_tmp:
                    break
                if plan == "manifest-after-chunk" and man_tmp and _listed(out) > n_before:
                    break  # in the manifest write after this child's second chunk (or later)
                if plan == "chunk" and chunk_tmp:
                    break
                if plan == "random" and seen_chunk:
                    delay = float(rng.uniform(0.3, 3.0))  # a chunk cycle takes ~0.8 s
                    time.sleep(delay)
                    break
                time.sleep(0.005)
            p.send_signal(signal.SIGKILL)
            p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            errf.seek(0)
            err_text = errf.read()[-3000:]
            errf.close()
        assert p.returncode == -signal.SIGKILL, (plan, p.returncode, err_text)
        temps = _temps(out, pid=p.pid)
        listed = _listed(out, keys=True)
        log.append((plan, None if delay is None else round(delay, 3), _landed(temps), len(listed)))
        if plan.startswith("manifest"):
            assert any(t.startswith(".manifest") for t in temps), (plan, temps)
        if plan == "chunk":
            assert any(t.startswith(".chunk_") for t in temps), (plan, temps)
        if listed:
            # whatever the instant, the folder is consistent: no chunk is listed but bad
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                part = basin.load_study(out, allow_partial=True)
            np.testing.assert_array_equal(
                part.data["index"], np.concatenate([np.arange(int(c) * CHUNK, (int(c) + 1) * CHUNK) for c in listed])
            )
            for key, v in part.data.items():
                np.testing.assert_array_equal(v, ref.data[key][part.data["index"]], err_msg=key)
    print("\nkills (plan, random delay s, landed in, chunks listed after):", *log, sep="\n  ")
    assert log[-1][3] < 12, "the kills came too late to interrupt anything"
    n_listed = log[-1][3]
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = basin.run_study(kcfg, out, chunk_size=CHUNK, progress=False, resume=True)
    assert not [w for w in rec if "failed verification" in str(w.message)], [str(w.message) for w in rec]
    assert res.timing["chunks_intact"] == n_listed and res.timing["chunks"] == 12 - n_listed
    assert not _temps(out)
    assert _files(out) == _files(ref_out)
    _assert_same_data(res.data, ref.data)
    _assert_same_data(basin.load_study(out).data, ref.data)
