"""The chunked, resumable, sharded study runner, and loading results back.

Work is cut into chunks of ``chunk_size`` consecutive global sample indices, all run
through one compiled function (the last chunk is padded with the following indices and
trimmed).  Each finished chunk is written atomically (a temporary file in the output
folder, then ``os.replace``) as ``chunk_XXXXXX.npz`` (deterministic bytes: fixed zip
timestamps), and the JSON manifest, rewritten atomically after every chunk, lists the
finished chunks with their SHA-256.  ``resume=True`` skips chunks whose file is present
and intact, and refuses a folder whose stored config or chunk size differs.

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
shared folder; :func:`load_study` merges every manifest it finds.
"""

from __future__ import annotations

import glob
import hashlib
import io
import json
import math
import os
import tempfile
import time
import warnings
import zipfile
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import _study
from ._sampling import PAD_MULTIPLE
from ._study import BasinConfig, classify

__all__ = ["StudyResult", "run_study", "load_study", "compile_chunk", "sample_trajectories", "DEFAULT_CHUNK", "DEFAULT_MICRO"]

DEFAULT_CHUNK = 4096
DEFAULT_MICRO = 4096  # samples per time scan on one device (larger blocks ran faster up to the share; benchmarks/NOTES.md 6c)
MANIFEST_VERSION = 1

# ------------------------------------------------------------------------------------------
# deterministic, atomic files


def _npz_bytes(arrays: dict) -> bytes:
    """An .npz (uncompressed zip of .npy) with fixed timestamps: same arrays -> same bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            a = io.BytesIO()
            np.lib.format.write_array(a, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def _atomic_write(path: str, data: bytes):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _chunk_name(i: int) -> str:
    return f"chunk_{i:06d}.npz"


def _manifest_name(pi: int, pc: int) -> str:
    return "manifest.json" if pc == 1 else f"manifest.p{pi}of{pc}.json"


def _versions() -> dict:
    from .. import __version__ as gv

    import jaxlib

    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "geoquad_jax": gv, "numpy": np.__version__}


# ------------------------------------------------------------------------------------------
# the compiled chunk function

_COMPILED: dict = {}


def compile_chunk(config: BasinConfig, chunk_size: int, devices=None, micro_batch: int | None = None):
    """The compiled ``f(indices int32[padded]) -> dict of arrays`` for one chunk, cached.

    The chunk is split evenly over ``devices`` (default: all local devices); on each
    device it runs as a ``lax.map`` over blocks of ``micro_batch`` samples (default
    :data:`DEFAULT_MICRO`, at most the device's share), each block ONE ``lax.scan`` over
    time of the struct-of-arrays batched step (:func:`geoquad_jax.basin.make_chunk_fn`,
    the batch as the last axis; ``simulate_batch``'s layout), padded with the following
    sample indices.  Falls back to ``jax.vmap`` (with a warning) if the struct-of-arrays
    transformation meets an unsupported primitive.  Returns ``(f, padded_size)``.
    """
    devices = list(jax.local_devices() if devices is None else devices)
    nd = len(devices)
    share = -(-chunk_size // nd)
    if micro_batch is None:  # cache-sized blocks on a CPU; the whole per-device share elsewhere (GPU)
        micro_batch = min(DEFAULT_MICRO, share) if devices[0].platform == "cpu" else share
    if isinstance(micro_batch, bool) or not isinstance(micro_batch, (int, np.integer)) or micro_batch <= 0:
        raise ValueError(f"micro_batch must be a positive integer or None, got {micro_batch!r}")
    # whole vector loops: XLA:CPU's scalar remainder loop may round differently
    micro = int(-(-int(micro_batch) // PAD_MULTIPLE) * PAD_MULTIPLE)
    per_dev = int(math.ceil(chunk_size / nd / micro) * micro)
    padded = per_dev * nd
    cfg_key = {k: v for k, v in config.to_dict().items() if k != "n_samples"}  # the program does not depend on N
    key = (json.dumps(cfg_key, sort_keys=True), id(config.command) if config._user_command else None, padded, micro,
           tuple(d.id for d in devices))
    if key in _COMPILED:
        return _COMPILED[key]
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("dtype='float64' needs jax_enable_x64 (jax.config.update('jax_enable_x64', True), or --x64)")
    from .._batch import COMPILER_OPTIONS, Unsupported

    p, k = _study.cast_params(config)

    def make_batched(layout):
        fn = _study.make_chunk_fn(config, layout=layout)

        def batched(idx, p, k):
            if per_dev == micro:
                return fn(idx, p, k)
            blocks = idx.reshape(per_dev // micro, micro)
            out = jax.lax.map(lambda b: fn(b, p, k), blocks)
            return jax.tree_util.tree_map(lambda a: a.reshape((per_dev,) + a.shape[2:]), out)

        return batched

    # One single-device executable per device, dispatched asynchronously (the devices run
    # concurrently): the same program as on one device, so bitwise the same results.
    # (A shard_map/SPMD program over a multi-device mesh rounds differently on XLA:CPU.)
    from concurrent.futures import ThreadPoolExecutor

    def build(dev, batched):
        sh = jax.sharding.SingleDeviceSharding(dev)
        pk = jax.device_put((p, k), sh)
        spec = jax.ShapeDtypeStruct((per_dev,), jnp.int32, sharding=sh)
        return sh, pk, jax.jit(batched, compiler_options=COMPILER_OPTIONS).lower(spec, *pk).compile()

    def build_all(layout):
        batched = make_batched(layout)
        if nd == 1:
            return [build(devices[0], batched)]
        with ThreadPoolExecutor(max_workers=nd) as ex:
            return list(ex.map(lambda d: build(d, batched), devices))

    try:
        parts = build_all("soa")
    except Unsupported as err:
        warnings.warn(f"basin: struct-of-arrays layout unavailable ({err}); using jax.vmap", stacklevel=2)
        parts = build_all("vmap")

    def run(indices):
        a = np.asarray(indices, np.int32)
        outs = [c(jax.device_put(a[i * per_dev : (i + 1) * per_dev], sh), *pk) for i, (sh, pk, c) in enumerate(parts)]
        outs = jax.device_get(outs)
        if nd == 1:
            return outs[0]
        return {name: np.concatenate([o[name] for o in outs]) for name in outs[0]}

    _COMPILED[key] = (run, padded)
    return run, padded


def _run_chunk(config, run, padded, c, chunk_size):
    start = c * chunk_size
    stop = min(config.n_samples, start + chunk_size)
    idx = np.arange(start, start + padded, dtype=np.int64)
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
        return int(len(self.data["index"]))

    def summary(self, **kw) -> dict:
        from ._analysis import summarize

        return summarize(self, **kw)

    def summary_table(self, **kw) -> str:
        from ._analysis import summary_table

        return summary_table(self, **kw)

    def regions(self, psi1=None) -> dict:
        from ._certify import certified_regions

        return certified_regions(
            self.config.mode, self.data["psi0"], self.data["eomega0"], self.config.lam_max, self.config.kR,
            self.config.psi1 if psi1 is None else psi1,
        )


def _concat(parts: list) -> dict:
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _read_manifests(out: str) -> list:
    ms = []
    for path in sorted(glob.glob(os.path.join(out, "manifest*.json"))):
        with open(path) as f:
            ms.append(json.load(f))
    return ms


def _config_diff(a: dict, b: dict) -> list:
    keys = sorted(set(a) | set(b))
    return [k for k in keys if a.get(k) != b.get(k)]


def run_study(
    config: BasinConfig,
    out: str | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    chunk_size: int = DEFAULT_CHUNK,
    progress: bool = True,
    devices=None,
    process_index: int | None = None,
    process_count: int | None = None,
    max_chunks: int | None = None,
    micro_batch: int | None = None,
) -> StudyResult:
    """Run (or resume) a basin study.

    Args:
      config: a :class:`BasinConfig`.
      out: output folder (created); None keeps everything in memory (no files).
      resume: skip chunks already written (intact) in ``out``; refuse if the folder's config
        or chunk size differs.  Without ``resume`` (or ``overwrite``) a folder that already
        holds a study is refused.
      overwrite: delete an existing study in ``out`` first.
      chunk_size: samples per compiled call (results do not depend on it).
      progress: show a tqdm bar (samples, rate, ETA).
      devices: local devices to shard each chunk over (default: all local devices).
      process_index, process_count: this process's share (chunks ``i % count == index``);
        default ``jax.process_index()``, ``jax.process_count()``.
      max_chunks: stop after computing this many chunks (for tests of interruption).
      micro_batch: samples per block on one device (a compute detail; default None:
        min(4096, the per-device share) on CPU, the whole per-device share elsewhere).

    Returns a :class:`StudyResult` of the samples this process has (all of them with one
    process; use :func:`load_study` to gather a multi-process study).
    """
    if not isinstance(config, BasinConfig):
        raise TypeError(f"config must be a BasinConfig, got {type(config).__name__}")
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
    manifest = {
        "format": "geoquad_jax.basin",
        "manifest_version": MANIFEST_VERSION,
        "config": cfg_dict,
        "seed": config.seed,
        "n_samples": config.n_samples,
        "chunk_size": chunk_size,
        "n_chunks": n_chunks,
        "process_index": pi,
        "process_count": pc,
        "versions": _versions(),
        "chunks": {},
    }
    done: dict = {}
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
        existing = _read_manifests(out)
        # with several processes the others' manifests appear concurrently: only this
        # process's own earlier manifest means "already holds a study"
        blocking = bool(existing) if pc == 1 else os.path.exists(mpath)
        if blocking and not resume:
            raise ValueError(
                f"{out!r} already holds a basin study; pass resume=True (--resume) to continue it, "
                "overwrite=True to replace it, or choose another folder"
            )
        for m in existing:
            diff = _config_diff(m.get("config", {}), cfg_dict)
            if diff:
                raise ValueError(
                    f"{out!r} holds a study with a different config (differs in: {', '.join(diff)}); "
                    "refusing to resume. Use another folder or overwrite=True."
                )
            if m.get("chunk_size") != chunk_size:
                raise ValueError(
                    f"{out!r} was run with chunk_size={m.get('chunk_size')}, not {chunk_size}; resume with the same "
                    "chunk size (results do not depend on it, but chunk files do)"
                )
            if m.get("versions", {}).get("jax") != manifest["versions"]["jax"]:
                warnings.warn(f"resuming a study written with jax {m.get('versions', {}).get('jax')} under jax {jax.__version__}")
        own = [m for m in existing if m.get("process_index", 0) == pi and m.get("process_count", 1) == pc]
        for m in own:
            for c_str, meta in m.get("chunks", {}).items():
                path = os.path.join(out, meta["file"])
                if os.path.exists(path):
                    with open(path, "rb") as f:
                        if _sha256(f.read()) == meta["sha256"]:
                            done[int(c_str)] = meta
        manifest["chunks"] = {str(c): done[c] for c in sorted(done)}
        _atomic_write(mpath, json.dumps(manifest, indent=1, sort_keys=True).encode())

    todo = [c for c in mine if c not in done]
    if max_chunks is not None:
        todo = todo[: int(max_chunks)]
    timing = {"compile_s": 0.0, "run_s": 0.0, "write_s": 0.0, "chunks": 0, "samples": 0}
    parts: dict = {}
    if todo:
        t0 = time.perf_counter()
        run, padded = compile_chunk(config, chunk_size, devices, micro_batch)
        timing["compile_s"] = time.perf_counter() - t0
        bar = None
        if progress:
            from tqdm.auto import tqdm

            n_mine = sum(min(config.n_samples, (c + 1) * chunk_size) - c * chunk_size for c in mine)
            n_done = n_mine - sum(min(config.n_samples, (c + 1) * chunk_size) - c * chunk_size for c in todo)
            bar = tqdm(total=n_mine, initial=n_done, unit="sample", unit_scale=True, desc=f"basin {config.mode}",
                       smoothing=0.1, dynamic_ncols=True)
        try:
            for c in todo:
                t1 = time.perf_counter()
                res = _run_chunk(config, run, padded, c, chunk_size)
                t2 = time.perf_counter()
                timing["run_s"] += t2 - t1
                if out is not None:
                    data = _npz_bytes(res)
                    _atomic_write(os.path.join(out, _chunk_name(c)), data)
                    manifest["chunks"][str(c)] = {"file": _chunk_name(c), "sha256": _sha256(data), "n": len(res["index"])}
                    manifest["chunks"] = {k: manifest["chunks"][k] for k in sorted(manifest["chunks"], key=int)}
                    _atomic_write(mpath, json.dumps(manifest, indent=1, sort_keys=True).encode())
                parts[c] = res
                timing["write_s"] += time.perf_counter() - t2
                timing["chunks"] += 1
                timing["samples"] += len(res["index"])
                if bar is not None:
                    bar.update(len(res["index"]))
        finally:
            if bar is not None:
                bar.close()
    # gather this process's chunks (computed now or read back)
    for c in mine:
        if c not in parts and c in done:
            parts[c] = _load_chunk(os.path.join(out, done[c]["file"]))
    ordered = [parts[c] for c in sorted(parts)]
    return StudyResult(config=config, data=_concat(ordered), manifest=manifest, timing=timing)


def _load_chunk(path: str) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_study(out: str, command=None, allow_partial: bool = False) -> StudyResult:
    """Read a study folder (every manifest in it: one per process) back into a StudyResult.

    ``command``: the study's command if it was not the default (callables are not stored).
    A study with missing chunks raises unless ``allow_partial``.
    """
    ms = _read_manifests(out)
    if not ms:
        raise ValueError(f"no basin study manifest (manifest*.json) in {out!r}")
    cfg_dict = ms[0]["config"]
    for m in ms[1:]:
        if _config_diff(m["config"], cfg_dict):
            raise ValueError(f"the manifests in {out!r} disagree on the config")
    chunks = {}
    for m in ms:
        for c, meta in m.get("chunks", {}).items():
            chunks[int(c)] = meta
    n_chunks = ms[0]["n_chunks"]
    missing = [c for c in range(n_chunks) if c not in chunks]
    if missing and not allow_partial:
        raise ValueError(f"study in {out!r} is incomplete: {len(missing)} of {n_chunks} chunks missing "
                         f"(e.g. {missing[:5]}); resume it or pass allow_partial=True")
    parts = [_load_chunk(os.path.join(out, chunks[c]["file"])) for c in sorted(chunks)]
    config = BasinConfig.from_dict(cfg_dict, command=command)
    manifest = dict(ms[0])
    manifest["chunks"] = {str(c): chunks[c] for c in sorted(chunks)}
    return StudyResult(config=config, data=_concat(parts), manifest=manifest)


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
    sim = lambda s0: simulate(s0, config.command, p, k, dt=config.dt, t_final=config.t_final,  # noqa: E731
                              integrator=config.integrator, save_every=save_every, motor_limit=config.motor_limit)
    return jax.vmap(sim)(ic.state)
