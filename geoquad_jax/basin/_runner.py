"""The chunked, resumable, sharded study runner, and loading results back.

Work is cut into chunks of ``chunk_size`` consecutive global sample indices, all run
through one compiled function (the last chunk is padded with the following indices and
trimmed).  Each finished chunk is written atomically (a temporary file in the output
folder, fsync, then ``os.replace``; permissions from the process umask) as
``chunk_XXXXXX.npz`` (deterministic bytes: fixed zip timestamps), and the JSON manifest,
rewritten atomically after every chunk, lists the finished chunks with their SHA-256
(file handling: :mod:`geoquad_jax.basin._store`).

Everything read back is verified: a chunk counts only if its SHA-256 is the recorded one,
it holds exactly its indices ``[c*chunk_size, min(n, (c+1)*chunk_size))`` in order, and the
config stored inside it is the manifest's.  :func:`load_study` raises on a bad chunk (or,
with ``allow_partial``, warns and treats it as missing); ``resume=True`` recomputes bad
chunks (with one warning), keeps every intact chunk whichever process (layout) wrote it, and
refuses a folder whose stored config, chunk size or command fingerprint
(:func:`geoquad_jax.command_fingerprint`: what the command computes, not its label) differs,
unless ``accept_command_change`` keeps a folder of another command on purpose (recorded).

Devices: with ``jax.local_device_count() > 1`` each chunk's batch axis is split evenly
over the local devices, one single-device executable per device, dispatched
asynchronously so the devices run concurrently (no communication: samples are
independent).  This gives bitwise the results of one device; an SPMD program
(``shard_map`` / ``NamedSharding`` over a 1-D mesh) was tried and rounds differently on
XLA:CPU in the last bits.  On each device the share runs as ``lax.map`` over
blocks of ``micro_batch`` samples, each block one ``lax.scan`` over time of the
single-sample step batched struct-of-arrays (``geoquad_jax._batch.soa_batch``: the batch is
the last axis of every component, so each of the step's scalar operations is one flat
vector loop); blocks are padded with the following sample indices.

Processes: under ``jax.distributed.initialize(...)`` (or with explicit
``process_index``/``process_count``) process ``r`` of ``P`` takes the chunks ``i`` with
``i % P == r`` and writes them, plus its own manifest ``manifest.pRofP.json``, into the
shared folder; :func:`load_study` merges every manifest it finds.  A resume with any
process count reads every manifest in the folder and keeps each intact chunk in its share;
a ONE-process resume then folds the folder into ``manifest.json`` (covering every intact
chunk) and removes the other manifests, once ``manifest.json`` is written.  With several
processes each writes its own ``manifest.pRofP.json`` and the older ones stay (the same
chunk may then be listed twice; :func:`load_study` takes the entry the file verifies
against).
"""

from __future__ import annotations

import glob
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .._parallel import DEFAULT_CHUNK
from . import _store, _study
from ._study import BasinConfig, classify

__all__ = [
    "StudyResult",
    "run_study",
    "load_study",
    "compile_chunk",
    "sample_trajectories",
    "DEFAULT_CHUNK",
    "DEFAULT_MICRO",
    "EARLY_CHUNK",
    "default_chunk_size",
]

DEFAULT_MICRO = (
    4096  # samples per time scan on one device (larger blocks ran faster up to the share; benchmarks/NOTES.md 6c)
)
#: samples per compiled call of a study with early decisions (lanes that refill): a block of
#: lanes ends when its last lane is done, so each lane should serve many samples; with 2 devices
#: a chunk of 16384 gives each device one block of 8192 samples on 512 lanes (docs/basins.md,
#: "Lanes that refill"; 4096 left 20-25 % of the lanes' steps idle)
EARLY_CHUNK = 16384
MANIFEST_VERSION = _store.MANIFEST_VERSION

# ------------------------------------------------------------------------------------------
# files: see ._store (the old private names stay importable from here)

_npz_bytes = _store.npz_bytes
_atomic_write = _store.atomic_write
_sha256 = _store.sha256
_chunk_name = _store.chunk_name
_manifest_name = _store.manifest_name


def _versions() -> dict:
    import jaxlib

    from .. import __version__ as gv

    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "geoquad_jax": gv, "numpy": np.__version__}


# ------------------------------------------------------------------------------------------
# the compiled chunk function


def compile_chunk(
    config: BasinConfig, chunk_size: int, devices=None, micro_batch: int | None = None, lanes: int | None = None
):
    """``(run, padded)``: ``run(indices) -> dict`` of per-sample numpy arrays (sample axis first)
    for one chunk of ``chunk_size`` global sample indices, compiled (and cached) up front.

    The chunk goes through ``geoquad_jax._parallel.run_batched`` (the library's one chunking
    and multi-device policy): split evenly over ``devices`` (default: all local devices), on
    each device a ``lax.map`` over blocks of ``micro_batch`` samples (default: at most 4096 on
    a CPU, the whole per-device share elsewhere and with early decisions), each block the
    study's rollout batched
    struct-of-arrays (:func:`geoquad_jax.basin.make_chunk_fn`).  ``padded`` = ``chunk_size``
    (padding is the runner's business).
    """
    p, k = _study.cast_params(config)
    if lanes is not None and (isinstance(lanes, bool) or not isinstance(lanes, (int, np.integer)) or lanes <= 0):
        raise ValueError(f"lanes must be a positive integer or None, got {lanes!r}")
    if micro_batch is None and _study.early_rule(config)[0] is not None:
        # lanes that refill: their working set is the lanes, not the block, so one block per
        # device share (the longer a lane's queue, the shorter the idle tail)
        from .._parallel import resolve_devices

        micro_batch = -(-int(chunk_size) // len(resolve_devices(devices)))
    fn = _study.make_chunk_fn(config, lanes=None if lanes is None else int(lanes))
    # the program depends on neither N nor the values of params and gains (its arguments: new
    # gains reuse it, as a sweep's cells do)
    cfg_key = {k_: v for k_, v in config.to_dict().items() if k_ not in ("n_samples", "params", "gains")}
    # the command's tree structure holds its callables (kept alive with the cache entry: no stale program)
    key = ("basin", json.dumps(cfg_key, sort_keys=True), jax.tree_util.tree_structure(config.command), lanes)
    return compile_program(fn, key, (p, k), config.dtype, chunk_size, devices, micro_batch)


def compile_program(fn, key, shared: tuple, dtype: str, chunk_size: int, devices=None, micro_batch=None):
    """``(run, chunk_size)`` for a chunk function ``fn(indices, *shared)`` (batch last) of a
    study or a sweep, compiled now through ``_parallel.run_batched`` (``key``: the static
    description of ``fn``); see :func:`compile_chunk`."""
    from .._parallel import resolve_devices, run_batched

    devs = resolve_devices(devices)
    share = -(-chunk_size // len(devs))
    if micro_batch is None:  # cache-sized blocks on a CPU; the whole per-device share elsewhere (GPU)
        micro_batch = min(DEFAULT_MICRO, share) if devs[0].platform == "cpu" else share
    if isinstance(micro_batch, bool) or not isinstance(micro_batch, (int, np.integer)) or micro_batch <= 0:
        raise ValueError(f"micro_batch must be a positive integer or None, got {micro_batch!r}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("dtype='float64' needs jax_enable_x64 (jax.config.update('jax_enable_x64', True), or --x64)")
    kw = dict(chunk=int(micro_batch), devices=devs)

    def run(indices):
        a = jnp.asarray(np.asarray(indices, np.int64).astype(np.int32))
        out = jax.device_get(run_batched(fn, key, (a,), shared, **kw))
        return {name: np.moveaxis(np.asarray(v), -1, 0) for name, v in out.items()}

    # compile now (run_study times it as compile_s)
    run_batched(fn, key, (jnp.zeros(chunk_size, jnp.int32),), shared, compile_only=True, **kw)
    return run, chunk_size


def default_chunk_size(config, out: str | None = None, resume: bool = False) -> int:
    """The chunk size :func:`run_study` takes when given none: when resuming a study in ``out``,
    the folder's (its manifest's); else :data:`EARLY_CHUNK` for a study that decides early
    (lanes that refill) and :data:`DEFAULT_CHUNK` otherwise (a full-horizon study, a sweep)."""
    if resume and out is not None and os.path.isdir(out):
        existing = _store.read_manifests(out)
        if existing:
            return int(existing[0][1]["chunk_size"])
    if isinstance(config, BasinConfig) and _study.early_rule(config)[0] is not None:
        return EARLY_CHUNK
    return DEFAULT_CHUNK


def _run_chunk(config, run, padded, c, chunk_size):
    start = c * chunk_size
    stop = min(config.n_samples, start + chunk_size)
    idx = np.arange(start, start + padded, dtype=np.int64)
    if isinstance(config, BasinConfig):  # padding beyond the study's last sample: -1, never run
        idx[stop - start :] = -1  # by lanes that refill (make_chunk_fn), never stored
    res = run(idx)
    res = {k: np.asarray(v)[: stop - start] for k, v in jax.device_get(res).items()}
    res["index"] = res["index"].astype(np.int64)
    cls, t_conv = classify(res, config.n_steps, config.dt)
    res["cls"] = cls
    res["t_conv"] = t_conv.astype(res["theta0"].dtype)
    res["bad_set"] = np.abs(res["psi0"].astype(np.float64) - 2.0) < _study.BAD_SET_TOL
    return res


# ------------------------------------------------------------------------------------------
@dataclass
class StudyResult:
    """A finished (or partial) study: ``config``, per-sample ``data`` (numpy arrays, in global
    sample-index order), the manifest(s) and, when run here, timings.  Analysis helpers live
    in :mod:`geoquad_jax.basin._analysis` (``summary``, ``summary_table``) and are also
    methods here."""

    config: BasinConfig
    data: dict
    manifest: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.data.get("index", ())))  # (no chunk loaded: 0)

    def summary(self, **kw) -> dict:
        from ._analysis import summarize

        return summarize(self, **kw)

    def summary_table(self, **kw) -> str:
        from ._analysis import summary_table

        return summary_table(self, **kw)

    def regions(self, psi1=None) -> dict:
        from ..certificates import certified_regions

        return certified_regions(
            self.config.mode,
            self.data["psi0"],
            self.data["eomega0"],
            self.config.lam_max,
            self.config.kR,
            self.config.psi1 if psi1 is None else psi1,
        )


def _concat(parts: list) -> dict:
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _read_manifests(out: str) -> list:
    """Every manifest in ``out`` (validated: a corrupt one is a ValueError naming it)."""
    return [m for _, m in _store.read_manifests(out)]


_config_diff = _store.config_diff


def _check_folder(out, what: str):
    """A clear error for a study path that is a file, or lies under one (before any OSError)."""
    if out is None:
        return
    if not isinstance(out, (str, os.PathLike)):
        raise TypeError(f"{what}: out must be a folder path, got {type(out).__name__}")
    p = os.path.abspath(os.fspath(out))
    while not os.path.exists(p) and os.path.dirname(p) != p:
        p = os.path.dirname(p)
    if os.path.exists(p) and not os.path.isdir(p):
        where = "is a file" if p == os.path.abspath(os.fspath(out)) else f"lies under the file {p!r}"
        raise NotADirectoryError(f"{what}: {os.fspath(out)!r} is not a folder (it {where})")


def _check_resumable(out, existing, cfg_dict, chunk_size, manifest, accept_command_change):
    """Refuse a folder whose manifests describe another study than ``cfg_dict`` (another
    config, chunk size, or command fingerprint: the latter accepted with
    ``accept_command_change``).  Returns ``(allowed, accepted)``: ``{config sha256: command
    fingerprint}`` of the configs the folder's chunks may hold, and the records of the earlier
    commands accepted (carried over from the manifests, plus any accepted now)."""
    cfg_sha = _store.config_sha256(cfg_dict)
    allowed = {cfg_sha: cfg_dict["command_fingerprint"]}
    accepted: dict = {}
    legacy = []
    for path, m in existing:
        name = os.path.basename(path)
        diff, unverified = _store.compare_configs(m["config"], cfg_dict)
        versions = m.get("versions", {})
        if diff and _store.is_command_change(diff) and accept_command_change:
            sha = _store.config_sha256(m["config"])
            accepted[sha] = {
                "config_sha256": sha,
                "command_fingerprint": m["config"].get("command_fingerprint"),
                "command": m["config"].get("command"),
                "accepted": (
                    "chunks computed with this command were kept by a resume with accept_command_change=True; "
                    "the manifest's config describes the others (each chunk entry names its command_fingerprint)"
                ),
            }
        elif diff:
            what = _store.describe_config_diff(m["config"], cfg_dict, diff)
            if _store.is_command_change(diff):
                upgrade = [
                    f"{k} {versions.get(k)} -> {manifest['versions'][k]}"
                    for k in ("jax", "geoquad_jax")
                    if versions.get(k) != manifest["versions"][k]
                ]
                note = (
                    f" (written under {', '.join(upgrade)}: the jaxpr of an unchanged command can change with the "
                    "library version)"
                    if upgrade
                    else ""
                )
                raise ValueError(
                    f"{out!r} holds a study of another command ({name}: {what}){note}; refusing to resume. "
                    "Readable labels can be equal (two lambdas, two functions of one name, a closure over a changed "
                    "value): the fingerprint compares what the command computes. Use another folder, "
                    "overwrite=True (--overwrite) to replace the study, or accept_command_change=True "
                    "(--accept-command-change) to keep the chunks the recorded command computed and compute the "
                    "rest with this one (the manifest then records which chunk ran which command)"
                )
            raise ValueError(
                f"{out!r} holds a study with a different config (differs in: {what}; "
                f"{name}); refusing to resume. Use another folder or overwrite=True."
            )
        elif unverified:
            legacy.append(name)
        for sha, r in _store.accepted_configs(m).items():
            accepted.setdefault(sha, r)
        allowed[_store.config_sha256(m["config"])] = m["config"].get("command_fingerprint")
        if m["chunk_size"] != chunk_size:
            raise ValueError(
                f"{out!r} was run with chunk_size={m['chunk_size']} ({name}), not {chunk_size}; "
                "resume with the same chunk size (results do not depend on it, but chunk files do)"
            )
        if versions.get("jax") != manifest["versions"]["jax"]:
            warnings.warn(
                f"resuming a study written with jax {versions.get('jax')} under jax {jax.__version__}",
                stacklevel=3,
            )
    if legacy:
        warnings.warn(
            f"resume: {', '.join(legacy)} in {out!r} predate command fingerprints: the command is compared "
            "by its readable label only (which matches), not by what it computes",
            stacklevel=3,
        )
    accepted.pop(cfg_sha, None)
    allowed.update({sha: r.get("command_fingerprint") for sha, r in accepted.items()})
    return allowed, list(accepted.values())


def run_study(
    config: BasinConfig,
    out: str | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    chunk_size: int | None = None,
    progress: bool = True,
    devices=None,
    process_index: int | None = None,
    process_count: int | None = None,
    max_chunks: int | None = None,
    micro_batch: int | None = None,
    accept_command_change: bool = False,
    vehicle: dict | None = None,
    lanes: int | None = None,
) -> StudyResult:
    """Run (or resume) a basin study.

    Args:
      config: a :class:`BasinConfig`.
      out: output folder (created); None keeps everything in memory (no files).
      resume: keep the chunks already written intact in ``out`` and compute the rest.
        Every manifest in the folder counts, whichever process layout wrote it; a chunk is
        intact if its SHA-256 is the recorded one and it holds exactly its index range.
        Chunks that fail the check are recomputed (one warning lists them).  A folder whose
        config or chunk size differs is refused.  A one-process resume leaves a single
        ``manifest.json`` covering every intact chunk (other manifests are folded into it
        and removed).  Without ``resume`` (or ``overwrite``) a folder that already holds a
        study is refused.
      overwrite: delete an existing study in ``out`` first.
      chunk_size: samples per compiled call (results do not depend on it; chunk files do).
        None (default): :func:`default_chunk_size` (on resume the folder's; else 16384 with
        early decisions, 4096 without).
      progress: show a tqdm bar (samples, rate, ETA).
      devices: local devices to shard each chunk over (default: all local devices).
      process_index, process_count: this process's share (chunks ``i % count == index``);
        default ``jax.process_index()``, ``jax.process_count()``.
      max_chunks: stop after computing this many chunks (for tests of interruption).
      micro_batch: samples per block on one device (a compute detail; default None:
        min(4096, the per-device share) on CPU, the whole per-device share elsewhere).
      accept_command_change: on resume, accept a folder whose config differs from this one
        in the command only (its fingerprint, whatever the labels say; nothing else may
        differ): its intact chunks are kept although another command computed them, the
        rest is computed with this one, and the manifest records the earlier command(s) in
        ``accepted_command_changes`` and, per chunk, the ``command_fingerprint`` it ran (the
        folder then mixes experiments on purpose; :func:`load_study` warns about it).
      lanes: with early decisions (``config.early_decisions``), the lanes per block of
        ``micro_batch`` samples (a speed knob; default None: ceil(block / 4), at least 512;
        results do not depend on it).
      vehicle: the record of the vehicle and gains (``geoquad_jax.vehicles.record``, with the
        sources of each value) to store in the manifest's ``"vehicle"``; default: the record of
        the config's params, gains and motor limit.  (Descriptive: not part of the config.)

    With ``out`` and one process, the finished study's ``summary.txt`` (the printed
    :func:`~geoquad_jax.basin.summary_table`, :func:`~geoquad_jax.basin.write_summary`) is
    written into ``out`` too, as ``geoquad basin`` does.

    Returns a :class:`StudyResult` of the samples this process has (all of them with one
    process; use :func:`load_study` to gather a multi-process study).  Its ``timing`` has
    ``chunks`` (computed now), ``chunks_intact`` (kept from the folder) and ``chunks_bad``
    (found bad on resume, hence recomputed or still to do).
    """
    from ._sweep import SweepConfig

    if not isinstance(config, (BasinConfig, SweepConfig)):
        raise TypeError(f"config must be a BasinConfig (or a basin.SweepConfig), got {type(config).__name__}")
    _check_folder(out, "run_study")
    if chunk_size is None:
        chunk_size = default_chunk_size(config, out, resume)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    chunk_size = int(min(chunk_size, config.n_samples))
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    if not (pc >= 1 and 0 <= pi < pc):
        raise ValueError(f"need 0 <= process_index < process_count, got {pi}, {pc}")
    n_chunks = int(math.ceil(config.n_samples / chunk_size))
    mine = [c for c in range(n_chunks) if c % pc == pi]
    cfg_dict = config.to_dict()
    cfg_sha = _store.config_sha256(cfg_dict)
    manifest = {
        "format": _store.FORMAT,
        "manifest_version": MANIFEST_VERSION,
        "config": cfg_dict,
        "seed": config.seed,
        "n_samples": config.n_samples,
        "chunk_size": chunk_size,
        "n_chunks": n_chunks,
        "process_index": pi,
        "process_count": pc,
        "versions": _versions(),
        "vehicle": vehicle if vehicle is not None else _vehicle_record(config),
        "early_decisions": _early_record(config),
        "chunks": {},
    }
    timing = {
        "compile_s": 0.0,
        "run_s": 0.0,
        "write_s": 0.0,
        "chunks": 0,
        "samples": 0,
        "chunks_intact": 0,
        "chunks_bad": 0,
    }
    done: dict = {}  # chunk -> manifest entry, verified intact
    parts: dict = {}  # chunk -> data
    mpath = None
    if out is not None:
        os.makedirs(out, exist_ok=True)
        mpath = os.path.join(out, _manifest_name(pi, pc))
        if overwrite:
            # one process: clear the folder's study; several: only this process's share
            if pc == 1:
                victims = glob.glob(os.path.join(out, "manifest*.json")) + glob.glob(os.path.join(out, "chunk_*.npz"))
            else:
                victims = [mpath] + [os.path.join(out, _chunk_name(c)) for c in mine]
            for path in victims:
                if os.path.exists(path):
                    os.unlink(path)
        existing = _store.read_manifests(out)  # [(path, manifest)]; a corrupt one raises, naming it
        # with several processes the others' manifests appear concurrently: only this
        # process's own earlier manifest means "already holds a study"
        blocking = bool(existing) if pc == 1 else os.path.exists(mpath)
        if blocking and not resume:
            raise ValueError(
                f"{out!r} already holds a basin study; pass resume=True (--resume) to continue it, "
                "overwrite=True to replace it, or choose another folder"
            )
        allowed, accepted = _check_resumable(out, existing, cfg_dict, chunk_size, manifest, accept_command_change)
        # debris of writers killed mid-write (only this process's files, only our temp-file names)
        _store.remove_stale_temps(out, pi, pc, n_chunks)
        if resume and existing:
            entries = _store.chunk_entries(existing)
            v = _store.verify_chunks(
                out, entries, [c for c in mine if c in entries], chunk_size, config.n_samples, cfg_dict, allowed
            )
            if v.foreign:
                raise ValueError(
                    f"{out!r} holds chunk(s) computed with another config than its manifest's: "
                    f"{_store.describe_bad(out, v.foreign)}. Refusing to resume (the folder would mix two "
                    "experiments); use another folder or overwrite=True (--overwrite)"
                )
            if v.unverified:
                warnings.warn(f"resume: {_store.describe_unverified(out, v.unverified)}", stacklevel=2)
            if v.bad:
                warnings.warn(
                    f"resume: {len(v.bad)} chunk file(s) in {out!r} failed verification and will be recomputed: "
                    f"{_store.describe_bad(out, v.bad)}",
                    stacklevel=2,
                )
            done = {c: e for c, (e, _) in v.good.items()}
            parts = {c: d for c, (_, d) in v.good.items()}
            timing["chunks_intact"], timing["chunks_bad"] = len(v.good), len(v.bad)
            # the earlier commands that still computed some chunk here (other processes' chunks count)
            used = {e.get("config_sha256") for es in entries.values() for e in es} | {
                e.get("config_sha256") for e in done.values()
            }
            accepted = [r for r in accepted if r["config_sha256"] in used]
        if accepted:
            manifest["accepted_command_changes"] = accepted
        manifest["chunks"] = {str(c): done[c] for c in sorted(done)}
        _atomic_write(mpath, _store.manifest_bytes(manifest))
        if pc == 1:
            # fold the folder into manifest.json (written above, with every intact chunk)
            for path, _ in existing:
                if os.path.abspath(path) != os.path.abspath(mpath):
                    try:
                        os.unlink(path)
                    except FileNotFoundError:
                        pass

    todo = [c for c in mine if c not in done]
    if max_chunks is not None:
        todo = todo[: int(max_chunks)]
    if todo:
        t0 = time.perf_counter()
        if isinstance(config, SweepConfig):  # one program for every cell (per rotor limit)
            run, padded = config.compile_chunk(chunk_size, devices, micro_batch)
        else:
            run, padded = compile_chunk(config, chunk_size, devices, micro_batch, lanes)
        timing["compile_s"] = time.perf_counter() - t0
        bar = None
        if progress:
            from tqdm.auto import tqdm

            n_mine = sum(min(config.n_samples, (c + 1) * chunk_size) - c * chunk_size for c in mine)
            n_done = n_mine - sum(min(config.n_samples, (c + 1) * chunk_size) - c * chunk_size for c in todo)
            bar = tqdm(
                total=n_mine,
                initial=n_done,
                unit="sample",
                unit_scale=True,
                desc=f"{'sweep' if isinstance(config, SweepConfig) else 'basin'} {config.mode}",
                smoothing=0.1,
                dynamic_ncols=True,
            )
        try:
            for c in todo:
                t1 = time.perf_counter()
                res = _run_chunk(config, run, padded, c, chunk_size)
                t2 = time.perf_counter()
                timing["run_s"] += t2 - t1
                if out is not None:
                    data = _store.chunk_bytes(res, cfg_dict)
                    _atomic_write(os.path.join(out, _chunk_name(c)), data)
                    entry = {
                        "file": _chunk_name(c),
                        "n": len(res["index"]),
                        "sha256": _sha256(data),
                        "config_sha256": cfg_sha,
                        "command_fingerprint": cfg_dict["command_fingerprint"],
                    }
                    manifest["chunks"][str(c)] = entry
                    manifest["chunks"] = {k: manifest["chunks"][k] for k in sorted(manifest["chunks"], key=int)}
                    _atomic_write(mpath, _store.manifest_bytes(manifest))
                parts[c] = res
                timing["write_s"] += time.perf_counter() - t2
                timing["chunks"] += 1
                timing["samples"] += len(res["index"])
                if bar is not None:
                    bar.update(len(res["index"]))
        finally:
            if bar is not None:
                bar.close()
    ordered = [parts[c] for c in sorted(parts)]
    result = StudyResult(config=config, data=_concat(ordered), manifest=manifest, timing=timing)
    if out is not None and pc == 1 and result.n == config.n_samples and isinstance(config, BasinConfig):
        from ._analysis import write_summary

        write_summary(result, out)
    return result


def _early_record(config) -> dict:
    """The manifest's record of early decisions: on or off, why, and the rule's constants."""
    if not isinstance(config, BasinConfig):
        return {"on": False, "reason": "off (a sweep: per-cell decisions are not made)"}
    rule, reason = _study.early_rule(config)
    return {"on": rule is not None, "reason": reason, "rule": rule.describe() if rule is not None else None}


def _vehicle_record(config: BasinConfig) -> dict:
    from ..vehicles import record

    return record(config.params, config.gains, config.motor_limit)


def _load_chunk(path: str) -> dict:
    """One chunk file's arrays, unverified (see ``_store.verify_chunk``)."""
    with open(path, "rb") as f:
        return _store.parse_npz(f.read())


def load_study(out: str, command=None, allow_partial: bool = False) -> StudyResult:
    """Read a study folder (every manifest in it: one per process) back into a StudyResult.

    Every chunk is verified: its SHA-256 must be the one a manifest records, it must hold
    exactly its global indices ``[c*chunk_size, min(n, (c+1)*chunk_size))``, once each, in
    order, and the config stored inside it must be the manifest's (a config edited by hand
    after the chunks were written is caught, naming the fields).  A bad chunk (missing,
    unreadable, hash mismatch, wrong indices, another config) is a ``ValueError`` naming the
    file and the problem; a study with missing chunks raises too.  With ``allow_partial`` bad
    chunks are reported (``warnings.warn``) and treated as missing, and the intact ones are
    returned.  A corrupt or malformed manifest, or manifests that describe different studies,
    are a ``ValueError`` naming them.  Chunks written before chunks stored their config
    (manifest version 1, e.g. ``docs/results/basin_1e6``) load with a warning that they cannot
    be checked.

    ``command``: the study's command if it was not the default (callables are not stored).
    It must have the recorded fingerprint (another command is refused, naming the segments
    that differ); without it, a study of a non-default command loads with a warning and the
    default command in ``config`` (the data are the study's).  A folder that mixes commands
    (resumed with ``accept_command_change``) loads with a warning; its manifest's
    ``accepted_command_changes`` and each chunk entry's ``command_fingerprint`` tell which
    chunk ran which command.
    """
    _check_folder(out, "load_study")
    ms = _store.read_manifests(out)
    if not ms:
        raise ValueError(f"no basin study manifest (manifest.json or manifest.pRofP.json) in {out!r}")
    cfg_dict, allowed, legacy = _store.check_agree(ms, out)
    from ._sweep import SweepConfig

    kind = SweepConfig if cfg_dict.get("kind") == SweepConfig.KIND else BasinConfig
    config = kind.from_dict(cfg_dict, command=command)  # checks a given command's fingerprint
    m0 = next(m for _, m in ms if m["config"] == cfg_dict)
    n_samples, chunk_size, n_chunks = m0["n_samples"], m0["chunk_size"], m0["n_chunks"]
    entries = _store.chunk_entries(ms)
    v = _store.verify_chunks(out, entries, entries, chunk_size, n_samples, cfg_dict, allowed)
    bad = {**v.bad, **v.foreign}
    if bad:
        msg = _store.describe_bad(out, bad)
        if not allow_partial:
            hint = (
                "Resume it (run_study(..., resume=True), --resume) to recompute them, or pass allow_partial=True"
                if not v.foreign
                else "Restore the manifest's config (or rerun the study) or pass allow_partial=True"
            )
            raise ValueError(f"study in {out!r} has {len(bad)} bad chunk file(s): {msg}. {hint}")
        warnings.warn(f"load_study: {len(bad)} bad chunk file(s) in {out!r}, treated as missing: {msg}", stacklevel=2)
    good = v.good
    if v.unverified:
        warnings.warn(f"load_study: {_store.describe_unverified(out, v.unverified)}", stacklevel=2)
    elif legacy:
        warnings.warn(
            f"load_study: a manifest in {out!r} predates command fingerprints: its command cannot be checked",
            stacklevel=2,
        )
    missing = [c for c in range(n_chunks) if c not in good]
    if missing and not allow_partial:
        raise ValueError(
            f"study in {out!r} is incomplete: {len(missing)} of {n_chunks} chunks missing "
            f"(e.g. {missing[:5]}); resume it or pass allow_partial=True"
        )
    manifest = dict(m0)
    manifest["chunks"] = {str(c): good[c][0] for c in sorted(good)}
    accepted = {}
    for _, m in ms:
        accepted.update(_store.accepted_configs(m))
    used = {e.get("config_sha256") for e, _ in good.values()}
    accepted = [r for sha, r in accepted.items() if sha in used and sha != _store.config_sha256(cfg_dict)]
    if accepted:
        manifest["accepted_command_changes"] = accepted
        fp = cfg_dict.get("command_fingerprint") or "?"
        runs = {}
        for c in sorted(good):
            runs.setdefault(v.fingerprints.get(c) or "?", []).append(c)
        said = "; ".join(f"{k[:16]}...: chunks {_ranges(cs)}" for k, cs in runs.items())
        warnings.warn(
            f"load_study: the study in {out!r} mixes {len(runs)} commands (a resume accepted a command change): "
            f"{said}. Its config describes {fp[:16]}...; see manifest['accepted_command_changes'] and each "
            "chunk entry's command_fingerprint",
            stacklevel=2,
        )
    else:
        manifest.pop("accepted_command_changes", None)
    parts = [good[c][1] for c in sorted(good)]
    return StudyResult(config=config, data=_concat(parts), manifest=manifest)


def _ranges(cs: list) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    out, start = [], None
    for i, c in enumerate(cs):
        if start is None:
            start = c
        if i + 1 == len(cs) or cs[i + 1] != c + 1:
            out.append(f"{start}" if start == c else f"{start}-{c}")
            start = None
    return ", ".join(out)


def sample_trajectories(config: BasinConfig, indices, save_every: int | None = None):
    """Full trajectories (``geoquad_jax.Trajectory``, leading axis = sample) of a few samples
    of a study, e.g. to plot or to replay a certified sample that failed.

    Same initial conditions, command, params, gains, integrator and motor limit as the
    study; ``save_every`` defaults to about 500 saved samples over the horizon.
    """
    from .._simulate import simulate
    from ._sampling import sample_initial_conditions

    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("dtype='float64' needs jax_enable_x64")
    n_steps = config.n_steps
    if save_every is None:
        save_every = max(1, n_steps // 500)
        while n_steps % save_every:
            save_every -= 1
    ic = sample_initial_conditions(config, np.asarray(indices))
    p, k = _study.cast_params(config)
    sim = lambda s0, i: simulate(
        s0,
        config.command,
        _study.sample_plant(config, p, i),
        k,
        dt=config.dt,
        t_final=config.t_final,  # noqa: E731
        integrator=config.integrator,
        save_every=save_every,
        motor_limit=config.motor_limit,
    )
    return jax.vmap(sim)(ic.state, jnp.asarray(np.asarray(indices), jnp.int32))
