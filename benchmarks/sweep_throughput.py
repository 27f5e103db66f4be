"""The atlas's throughput against one basin study's (issue 17: within 10 %).

    python -m benchmarks.sweep_throughput [--cells 4x4] [--samples 4096] [--t-final 2] [--axes kR,kOmega]
                                          [--mode attitude] [--motor-limit 15] [--repeats 3] [--devices 2]
                                          [--out benchmarks/sweep_throughput.json]

Measures, in one process (``--devices`` host devices, set before JAX starts), warm (compile
excluded), interleaved so both see the same load, medians of ``--repeats``:

* ``basin.sweep`` over a grid of ``cells`` (the product of ``--cells``) on the axes ``--axes``
  with ``--samples`` samples per cell, chunk files written to a temporary folder;
* ``basin.run_study`` of ONE config with ``cells x samples`` samples (the same rollouts, the
  same chunk size, the same folder writes): a basin study of the same size.

Both rates are cells x samples x steps / wall (vehicle-steps/s), from the runner's ``run_s``
(compute) and end to end (the call's wall time, which for the sweep includes the per-cell
statistics, sweep.json and, unless --no-plots, nothing else: plots are off here).  The ratio
sweep / study is the figure the issue asks for.  ``--axes m,kR`` batches the params per vehicle
too.  Prints one JSON object (CPU model from lscpu) and writes it to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def _lscpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    import platform

    return platform.processor() or "unknown"


_VALUES = {"kx": (20.0, 200.0), "kv": (5.0, 60.0), "kR": (2.0, 30.0), "kOmega": (0.8, 8.0), "m": (3.5, 5.5)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="4x4", help="grid shape, e.g. 4x4 or 16")
    ap.add_argument("--axes", default="kR,kOmega", help="comma-separated axis names (as many as --cells has)")
    ap.add_argument("--samples", type=int, default=4096, help="samples per cell")
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--mode", default="attitude")
    ap.add_argument("--motor-limit", type=float, default=15.0)
    ap.add_argument("--chunk-size", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "sweep_throughput.json"))
    a = ap.parse_args(argv)
    shape = [int(s) for s in a.cells.lower().split("x")]
    names = a.axes.split(",")
    if len(names) != len(shape):
        ap.error(f"--axes names {len(names)} axes, --cells {len(shape)}")
    if "XLA_FLAGS" not in os.environ and a.devices > 1:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices}"

    import jax
    import numpy as np

    from geoquad_jax import basin

    grid = [(n, tuple(np.geomspace(*_VALUES[n.split(".")[0]], k))) for n, k in zip(names, shape)]
    n_cells = int(np.prod(shape))
    cell = basin.BasinConfig(
        mode=a.mode, n_samples=a.samples, t_final=a.t_final, dt=a.dt, motor_limit=a.motor_limit, seed=0
    )
    study_cfg = cell.replace(n_samples=n_cells * a.samples)

    def timed(fn):
        d = tempfile.mkdtemp(prefix="gq_sweep_bench_")
        t0 = time.perf_counter()
        r = fn(d)
        wall = time.perf_counter() - t0
        import shutil

        shutil.rmtree(d, ignore_errors=True)
        return r, wall

    def sweep(d):
        return basin.sweep(cell, grid, out=d, chunk_size=a.chunk_size, progress=False, plots=False).study

    def study(d):
        return basin.run_study(study_cfg, d, chunk_size=a.chunk_size, progress=False)

    s0, _ = timed(sweep)  # compile (and warm the caches)
    b0, _ = timed(study)
    rows = {"sweep": [], "study": []}
    for _ in range(a.repeats):
        for name, fn in (("sweep", sweep), ("study", study)):
            r, wall = timed(fn)
            rows[name].append((r.timing["run_s"], wall))
    steps = n_cells * a.samples * cell.n_steps
    res = {
        "cpu": _lscpu(),
        "devices": jax.local_device_count(),
        "jax": jax.__version__,
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "load_average": os.getloadavg(),
        "mode": a.mode,
        "grid": {n: list(v) for n, v in grid},
        "cells": n_cells,
        "samples_per_cell": a.samples,
        "n_steps": cell.n_steps,
        "motor_limit": a.motor_limit,
        "chunk_size": a.chunk_size,
        "repeats": a.repeats,
        "compile_s": {"sweep": s0.timing["compile_s"], "study": b0.timing["compile_s"]},
    }
    for name in rows:
        run_s = statistics.median(r for r, _ in rows[name])
        wall = statistics.median(w for _, w in rows[name])
        res[name] = {"run_s": run_s, "wall_s": wall, "steps_per_s_run": steps / run_s, "steps_per_s_wall": steps / wall}
    res["ratio_run"] = res["sweep"]["steps_per_s_run"] / res["study"]["steps_per_s_run"]
    res["ratio_wall"] = res["sweep"]["steps_per_s_wall"] / res["study"]["steps_per_s_wall"]
    text = json.dumps(res, indent=1)
    print(text)
    with open(a.out, "w", encoding="utf-8") as f:
        f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
