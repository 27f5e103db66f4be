"""Shared helpers: timing (warm-up excluded, block_until_ready, median of repeats), machine
information, batched initial states."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np


def block(x):
    import jax

    jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)
    return x


def timeit(fn, repeats=3, warmup=1):
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` runs (results blocked)."""
    for _ in range(warmup):
        block(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def lscpu_model():
    """``lscpu``'s "Model name" (None without lscpu)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        if line.strip().startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return None


def vector_flags():
    """The vector extensions the CPU reports (avx2, avx512f, ...), from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [v for v in ("avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl") if v in have]
    except OSError:
        pass
    return []


def machine_line(info=None):
    """One line for the log: the CPU model, its vector width and the load average."""
    info = info or machine_info()
    width = "AVX-512" if info.get("avx512f") else ("AVX2" if "avx2" in info.get("vector_flags", []) else "no AVX2")
    return (
        f"CPU: {info.get('lscpu_model') or info.get('cpu')} ({info.get('cores')} cores, {width}); "
        f"load average {info.get('load_average_1_5_15')}"
    )


def machine_info():
    import jax
    import jaxlib
    import numpy

    info = {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "platform": platform.platform(),
    }
    try:
        info["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    try:
        flags = open("/proc/cpuinfo").read()
        info["avx512f"] = " avx512f " in flags
    except OSError:
        pass
    info["lscpu_model"] = lscpu_model()
    info["vector_flags"] = vector_flags()
    return info


def random_states(B, dtype, seed=0, spread=1.0):
    """B initial states with the batch LAST: positions ~ N(0, spread), small random
    velocities, attitudes exp(hat(w)) with |w| ~ 0.5 rad, small angular velocities."""
    import jax.numpy as jnp

    import geoquad_jax as gq

    rng = np.random.default_rng(seed)
    w = rng.normal(size=(3, B)) * 0.3
    th = np.linalg.norm(w, axis=0)
    K = np.zeros((3, 3, B))
    K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
    K[1, 0], K[2, 0], K[2, 1] = w[2], -w[1], w[0]
    a = np.where(th > 1e-8, np.sin(th) / np.maximum(th, 1e-12), 1.0)
    b = np.where(th > 1e-8, (1 - np.cos(th)) / np.maximum(th, 1e-12) ** 2, 0.5)
    R = np.eye(3)[..., None] + a * K + b * np.einsum("ijb,jkb->ikb", K, K)
    x, v, om = rng.normal(size=(3, B)) * spread, rng.normal(size=(3, B)) * 0.1, rng.normal(size=(3, B)) * 0.1
    if np.dtype(dtype) == np.float64:
        import jax

        jax.config.update("jax_enable_x64", True)
    return gq.State(
        x=jnp.asarray(x, dtype), v=jnp.asarray(v, dtype), R=jnp.asarray(R, dtype), omega=jnp.asarray(om, dtype)
    )


def run_child(args, env_extra=None, timeout=600):
    """Run ``python -m benchmarks <args>`` in a fresh process (for XLA_FLAGS / peak memory);
    returns the JSON it prints on its last stdout line."""
    import json

    env = dict(os.environ)
    env.update(env_extra or {})
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks", *args], capture_output=True, text=True, env=env, cwd=root, timeout=timeout
    )
    if p.returncode != 0:
        raise RuntimeError(f"child {args} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def fmt(x, digits=3):
    if x is None:
        return "–"
    if isinstance(x, str):
        return x
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return str(x)
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def md_table(headers, rows):
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        out.append("| " + " | ".join(fmt(c) for c in r) + " |")
    return "\n".join(out)


# --------------------------------------------------------------------------------------
# timing on a shared machine: wait for the other processes to go quiet, and redo a repeat
# during which they used the CPU


def _busy_seconds():
    """CPU seconds spent by everything on the machine (all but idle and iowait), from /proc/stat."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def foreign_load(window=0.5):
    """Cores used by OTHER processes over ``window`` seconds (ours subtracted); None where
    /proc/stat is missing."""
    try:
        b0, c0 = _busy_seconds(), os.times()
        time.sleep(window)
        b1, c1 = _busy_seconds(), os.times()
    except OSError:
        return None
    own = (c1.user - c0.user) + (c1.system - c0.system)
    return max(0.0, (b1 - b0 - own) / window)


def wait_quiet(threshold=0.25, max_wait=120.0):
    """Block until other processes use fewer than ``threshold`` cores (or ``max_wait`` s
    passed); returns the last foreign load seen."""
    t_end = time.time() + max_wait
    while True:
        load = foreign_load()
        if load is None or load < threshold or time.time() > t_end:
            return load


def interleaved(fns: dict, repeats=5, quiet=True):
    """Median wall time of each ``fns[name]()`` (already compiled), the repeats of all
    functions interleaved round-robin so that each sees the same machine; before each repeat
    wait for the machine to be quiet, and redo (up to 3 times) a repeat during which other
    processes used more than 0.3 cores.  Returns ``{name: {"median_s", "min_s",
    "foreign_max"}}``."""
    out = {n: {"times": [], "foreign": []} for n in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            for attempt in range(4):
                if quiet:
                    wait_quiet()
                b0, c0 = _busy_seconds(), os.times()
                t0 = time.perf_counter()
                block(fn())
                dt = time.perf_counter() - t0
                b1, c1 = _busy_seconds(), os.times()
                own = (c1.user - c0.user) + (c1.system - c0.system)
                foreign = max(0.0, (b1 - b0 - own) / dt)
                if not quiet or foreign <= 0.3 or attempt == 3:
                    break
            out[name]["times"].append(dt)
            out[name]["foreign"].append(foreign)
    return {
        n: {"median_s": statistics.median(v["times"]), "min_s": min(v["times"]), "foreign_max": max(v["foreign"])}
        for n, v in out.items()
    }


def parse_rows_args(ap, argv, child):
    """Add ``--out`` and the hidden ``--_child`` to the parser ``ap`` of a :func:`run_rows`
    benchmark and parse ``argv``; in the child process run ``child(opt)`` and return None,
    else return the parsed arguments."""
    import argparse
    import json

    ap.add_argument("--out", default=None)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child is not None:
        child(json.loads(a._child))
        return None
    return a


def write_json_atomic(path: str, obj) -> None:
    """``obj`` as indented JSON into ``path``, atomically (a temporary file, then a rename)."""
    import json

    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(path + ".tmp", path)


def run_rows(module: str, opt: dict, res: dict, key: str, out: str | None, show) -> int:
    """Run ``python -m MODULE --_child JSON(opt)`` with 2 host devices (the repository on its
    path) and collect the JSON lines it prints into ``res[key]``, calling ``show(row)`` on each
    and writing ``res`` to ``out`` atomically after every row (an interrupted run keeps its
    rows) and at the end, with ``machine_after``.  Returns the child's success (0 / 1)."""
    import json

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")

    def write():
        if out:
            write_json_atomic(out, res)

    res.setdefault(key, [])
    p = subprocess.Popen(
        [sys.executable, "-m", module, "--_child", json.dumps(opt)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=root,
    )
    for line in p.stdout:
        if line.startswith("{"):
            row = json.loads(line)
            res[key].append(row)
            show(row)
            write()
    if p.wait() != 0:
        return 1
    res["machine_after"] = machine_info()
    write()
    return 0
