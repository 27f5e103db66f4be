"""Chunks and devices: the one multi-device policy of the library.

:func:`run_batched` runs a single-device, batch-last function ``fn`` over a batch that may
be larger than a cache-sized chunk and may be split over several local devices:

* the batch is padded (copies of its first element, dropped from the result) to
  ``n_devices x n_chunks x chunk`` with ``chunk`` a multiple of :data:`VECTOR_MULTIPLE`
  (XLA:CPU's vector loops then never run a scalar remainder);
* each device gets an equal share, run as ``lax.map`` over chunks of ``chunk``;
* each device runs its own single-device executable (the same program on every device,
  compiled in parallel threads and dispatched asynchronously), with no communication.

A sample's result therefore does not depend on the number of devices or on where it
falls in the batch: the program that computes it is the same.  Element-wise programs
(every rollout here: samples never interact) give bit-identical results across device
counts and across chunk sizes that are multiples of :data:`VECTOR_MULTIPLE`
(tests/test_parallel.py holds this).  An SPMD program (``shard_map``) over the same mesh
was measured to round differently on XLA:CPU, which is why it is not used.

Compiled executables are cached on values that cannot collide: a caller's static key,
the tree structures of the arguments (which hold the maneuver's callables alive), their
shapes and dtypes, the chunking and the devices.

Under an enclosing trace (a user's ``jax.jit``, ``jax.grad``, ``jax.vmap``) nothing can be
dispatched to devices; the function is then traced inline on one device (chunked the same
way), and the enclosing computation decides where it runs.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "COMPILER_OPTIONS",
    "DEFAULT_CHUNK",
    "VECTOR_MULTIPLE",
    "run_batched",
    "is_traced",
    "resolve_devices",
    "compile_count",
    "top_level_jit",
]

#: XLA options of every compiled rollout: keep ``optimization_barrier`` through fusion
#: (XLA:CPU's ``cse_barrier_expander`` removes the struct-of-arrays pass's materialization
#: points otherwise) and prefer 512-bit vectors where the CPU has them (AVX-512; a
#: preference, harmless elsewhere).  Measured in benchmarks/NOTES.md.
COMPILER_OPTIONS = {"xla_disable_hlo_passes": "cse_barrier_expander", "xla_cpu_prefer_vector_width": 512}

#: vehicles per chunk per device: a chunk's state and intermediates stay in cache
DEFAULT_CHUNK = 4096

#: chunks are whole multiples of this many vehicles (XLA:CPU's vector width, with margin)
VECTOR_MULTIPLE = 64

_CACHE: dict = {}
_LOCK = threading.Lock()
_COMPILES = [0]


def _on_event(name, *_, **__):
    if name == "/jax/core/compile/backend_compile_duration":
        _COMPILES[0] += 1


def _on_cache_hit(name, *_, **__):
    # an executable loaded from a persistent compilation cache stands in for a compile
    if name == "/jax/compilation_cache/cache_hits":
        _COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_on_event)
jax.monitoring.register_event_listener(_on_cache_hit)


def compile_count() -> int:
    """How many XLA executables this process has compiled so far (any function; counted
    through ``jax.monitoring``; one loaded from a persistent compilation cache counts too).
    Tests use it to prove that new values do not recompile."""
    return _COMPILES[0]


def is_traced(*trees) -> bool:
    """True if any leaf is a JAX tracer (we are inside someone's jit/grad/vmap)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(trees))


def resolve_devices(devices=None) -> tuple:
    """None: all local devices of the default backend; an int n: the first n; or a non-empty
    sequence of distinct ``jax.Device`` s (e.g. ``jax.devices("cpu")``).  Anything else (a
    platform name such as ``"cpu"``, a float, a bool, a sequence holding non-devices) is a
    TypeError naming ``devices``."""
    avail = jax.local_devices()
    if devices is None:
        return tuple(avail)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(avail):
            raise ValueError(f"devices={devices}: there are {len(avail)} local devices")
        return tuple(avail[: int(devices)])
    what = "devices must be None, an int (the first n local devices) or a sequence of jax devices"
    if isinstance(devices, (str, bytes, bool, float, np.floating, np.bool_)) or isinstance(devices, jax.Device):
        hint = " (a list of them: [device])" if isinstance(devices, jax.Device) else ""
        raise TypeError(f"{what}{hint}, got {devices!r}")
    try:
        devs = tuple(devices)
    except TypeError:
        raise TypeError(f"{what}, got {devices!r}") from None
    if not devs:
        raise ValueError("devices must not be empty")
    bad = [d for d in devs if not isinstance(d, jax.Device)]
    if bad:
        raise TypeError(f"{what}; devices holds {bad[0]!r} (type {type(bad[0]).__name__})")
    if len(set(devs)) != len(devs):
        raise ValueError(f"devices must be distinct, got {list(devs)}")
    return devs


def _plan(B: int, chunk: int, n_dev: int):
    """(chunk, chunks per device, padded total) for a batch of B."""
    share = -(-B // n_dev)
    chunk = max(1, min(int(chunk), share))
    chunk = -(-chunk // VECTOR_MULTIPLE) * VECTOR_MULTIPLE
    n_chunks = -(-share // chunk)
    return chunk, n_chunks, n_chunks * chunk * n_dev


def _pad(tree, total):
    def f(a):
        a = jnp.asarray(a)
        extra = total - a.shape[-1]
        if extra == 0:
            return a
        return jnp.concatenate([a, jnp.repeat(a[..., :1], extra, axis=-1)], axis=-1)

    return jax.tree_util.tree_map(f, tree)


def _chunked(fn, chunk, n_chunks, n_batched):
    """One device's share: ``lax.map`` over ``n_chunks`` chunks of ``chunk`` (batch last)."""

    def local(*args):
        bargs, sargs = args[:n_batched], args[n_batched:]
        if n_chunks == 1:
            return fn(*bargs, *sargs)

        def split(a):  # (..., n_chunks * chunk) -> (n_chunks, ..., chunk)
            return jnp.moveaxis(a.reshape(a.shape[:-1] + (n_chunks, chunk)), -2, 0)

        def join(a):  # (n_chunks, ..., chunk) -> (..., n_chunks * chunk)
            a = jnp.moveaxis(a, 0, -2)
            return a.reshape(a.shape[:-2] + (a.shape[-2] * a.shape[-1],))

        xs = jax.tree_util.tree_map(split, tuple(bargs))
        out = jax.lax.map(lambda b: fn(*b, *sargs), xs)
        return jax.tree_util.tree_map(join, out)

    return local


def _spec(a, sharding):
    return jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a), sharding=sharding)


def run_batched(
    fn,
    key,
    batched_args: tuple,
    shared_args: tuple,
    *,
    chunk: int | None = None,
    devices=None,
    compile_only: bool = False,
):
    """``fn(*batched_args, *shared_args)`` with the batch (the LAST axis of every leaf of
    ``batched_args``, one common size B) cut into chunks and split over ``devices``.

    ``fn`` is single-device, batch-last, element-wise over the batch, and returns a pytree
    whose leaves all have the batch last.  ``key``: a hashable description of everything
    ``fn`` closes over (its static configuration).  Returns the result for the B samples.
    """
    leaves = jax.tree_util.tree_leaves(batched_args)
    sizes = {jnp.shape(a)[-1] for a in leaves if jnp.ndim(a)}
    if len(sizes) != 1 or any(jnp.ndim(a) == 0 for a in leaves):
        raise ValueError(
            f"batched arguments need one common batch size on their last axis, got shapes "
            f"{[jnp.shape(a) for a in leaves]}"
        )
    B = sizes.pop()
    devs = resolve_devices(devices)
    traced = is_traced(batched_args, shared_args)
    n_dev = 1 if traced else len(devs)
    ch, n_chunks, total = _plan(B, DEFAULT_CHUNK if chunk is None else chunk, n_dev)
    bargs = _pad(batched_args, total)
    nb = len(bargs)
    local = _chunked(fn, ch, n_chunks, nb)
    trim = lambda t: jax.tree_util.tree_map(lambda a: a[..., :B], t)  # noqa: E731
    if traced:
        return None if compile_only else trim(local(*bargs, *shared_args))

    per = total // n_dev
    ckey = (
        key,
        jax.tree_util.tree_structure((bargs, shared_args)),
        tuple((jnp.shape(a), str(jnp.result_type(a))) for a in jax.tree_util.tree_leaves((bargs, shared_args))),
        ch,
        n_chunks,
        tuple((d.platform, d.id) for d in devs),
    )
    with _LOCK:
        exes = _CACHE.get(ckey)
    if exes is None:

        def build(dev):
            sh = jax.sharding.SingleDeviceSharding(dev)
            specs = jax.tree_util.tree_map(
                lambda a: _spec(jnp.zeros(jnp.shape(a)[:-1] + (per,), jnp.result_type(a)), sh), bargs
            )
            sspecs = jax.tree_util.tree_map(lambda a: _spec(a, sh), shared_args)
            return jax.jit(local, compiler_options=COMPILER_OPTIONS).lower(*specs, *sspecs).compile()

        if n_dev == 1:
            exes = [build(devs[0])]
        else:
            with ThreadPoolExecutor(max_workers=n_dev) as ex:
                exes = list(ex.map(build, devs))
        with _LOCK:
            _CACHE[ckey] = exes
    if compile_only:
        return None

    def run_on(i):
        share = jax.tree_util.tree_map(lambda a: a[..., i * per : (i + 1) * per], bargs)
        args = jax.device_put((share, shared_args), devs[i])
        return jax.block_until_ready(exes[i](*args[0], *args[1]))

    if n_dev == 1:
        return trim(run_on(0))
    with ThreadPoolExecutor(max_workers=n_dev) as ex:  # one thread per device: they run concurrently
        outs = list(ex.map(run_on, range(n_dev)))
    outs = jax.device_get(outs)
    joined = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs, axis=-1)), *outs)
    return trim(joined)


def top_level_jit(fun, static_argnames=()):
    """``jax.jit(fun, compiler_options=COMPILER_OPTIONS)`` at top level; under an enclosing
    trace (where JAX accepts no compiler options) a plain nested ``jax.jit``.

    The options tune XLA:CPU's speed; results agree to rounding either way."""
    top = jax.jit(fun, static_argnames=static_argnames, compiler_options=COMPILER_OPTIONS)
    nested = jax.jit(fun, static_argnames=static_argnames)

    def call(*args, **kwargs):
        if is_traced(args, kwargs):
            return nested(*args, **kwargs)
        try:
            return top(*args, **kwargs)
        except ValueError:  # inside a trace whose arguments are all constants: options refused.
            return nested(*args, **kwargs)  # (a genuine ValueError is raised again by this call)

    call.__wrapped__ = fun
    call.__doc__ = fun.__doc__
    call.lower = top.lower
    return call
