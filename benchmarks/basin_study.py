"""End-to-end basin study (``geoquad_jax.basin.run_study``): samples per second, position mode
(hover, the paper's gains), float32, RK4, dt = 1e-3, t_final = 5 s, 2 host devices (a child
process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``), chunk files written to a
temporary folder (so the figure includes the atomic writes and the manifest); then the time
that 10^6 samples x 5 s would take at that rate (extrapolated, not run)."""

from __future__ import annotations

import json

from ._common import fmt, md_table, run_child


def child(args):
    import shutil
    import tempfile
    import time

    from geoquad_jax import basin

    opt = json.loads(args[0])
    cfg = basin.BasinConfig(mode="position", n_samples=opt["n"], t_final=opt["t_final"], dt=1e-3,
                            omega_max=opt.get("omega_max", 20.0), seed=0)
    out = tempfile.mkdtemp(prefix="gq_basin_bench_")
    try:
        t0 = time.perf_counter()
        res = basin.run_study(cfg, out, progress=False)
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    import jax

    tm = res.timing
    steps = cfg.n_steps
    return {"n": opt["n"], "t_final": opt["t_final"], "devices": jax.local_device_count(), "wall_s": wall,
            "compile_s": tm["compile_s"], "run_s": tm["run_s"], "write_s": tm["write_s"],
            "samples_per_s": opt["n"] / (wall - tm["compile_s"]),
            "vehicle_steps_per_s": opt["n"] * steps / (wall - tm["compile_s"]),
            "converged_fraction": float(res.summary()["converged_fraction"])}


def run(cfg):
    opt = {"n": cfg.get("basin_n", 4096), "t_final": cfg.get("basin_t_final", 5.0)}
    r = run_child(["_child", "basin", json.dumps(opt)], {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    r["extrapolated_1e6_x_5s_h"] = 1e6 * 5.0 / r["t_final"] / r["samples_per_s"] / 3600.0
    return r


def table(res):
    rows = [(f"position, N = {res['n']}, t_final = {res['t_final']} s, dt = 1e-3, f32, {res['devices']} dev",
             res["samples_per_s"], res["vehicle_steps_per_s"], res["compile_s"], res["wall_s"],
             res["extrapolated_1e6_x_5s_h"])]
    return md_table(["study", "samples/s (excl. compile)", "vehicle-steps/s", "compile [s]", "wall [s]",
                     "10^6 x 5 s [h] (extrapolated)"], rows) + (
        f"\n\nConverged fraction (Haar-weighted) in this run: {fmt(res['converged_fraction'])}.")
