"""End-to-end basin study (``geoquad_jax.basin.run_study``): samples per second, position mode
(hover, the paper's gains), float32, RK4, dt = 1e-3, t_final = 5 s, 2 host devices (a child
process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``), chunk files written to a
temporary folder (so the figure includes the atomic writes and the manifest); then the time
that 10^6 samples x 5 s would take at that rate (extrapolated, not run).

The study's overhead is measured against the bare batched rollout of the same initial
conditions, command, horizon and devices: ``simulate_batch(..., outputs="final")`` (the
struct-of-arrays scan of ``make_step`` with the state only, no summary, no files), in the
same process, warm-up excluded, runs interleaved, medians."""

from __future__ import annotations

import json

from ._common import fmt, md_table, run_child


def child(args):
    import shutil
    import statistics
    import tempfile
    import time

    import jax
    import jax.numpy as jnp

    import geoquad_jax as gq
    from geoquad_jax import basin
    from geoquad_jax.basin import _study

    opt = json.loads(args[0])
    reps = opt.get("repeats", 3)
    cfg = basin.BasinConfig(
        mode="position",
        n_samples=opt["n"],
        t_final=opt["t_final"],
        dt=1e-3,
        omega_max=opt.get("omega_max", 20.0),
        seed=0,
    )

    def study():
        out = tempfile.mkdtemp(prefix="gq_basin_bench_")
        try:
            t0 = time.perf_counter()
            res = basin.run_study(cfg, out, progress=False)
            return res, time.perf_counter() - t0
        finally:
            shutil.rmtree(out, ignore_errors=True)

    # the bare rollout: same samples, command, params, gains, dt, horizon, devices
    ic = basin.sample_initial_conditions(cfg)
    s0 = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), ic.state)
    p, k = _study.cast_params(cfg)

    def bare():
        t0 = time.perf_counter()
        jax.block_until_ready(gq.simulate_batch(s0, cfg.command, p, k, dt=cfg.dt, t_final=cfg.t_final))
        return time.perf_counter() - t0

    res, wall0 = study()  # compiles
    compile_s = res.timing["compile_s"]
    bare_compile = bare()
    walls, runs, bares = [], [], []
    for _ in range(reps):  # interleaved, so both see the same load
        r, w = study()
        walls.append(w)
        runs.append(r.timing["run_s"])
        bares.append(bare())
    wall, run_s, bare_run = (statistics.median(x) for x in (walls, runs, bares))
    return {
        "n": opt["n"],
        "t_final": opt["t_final"],
        "devices": jax.local_device_count(),
        "repeats": reps,
        "first_wall_s": wall0,
        "compile_s": compile_s,
        "wall_s": wall,
        "run_s": run_s,
        "samples_per_s": opt["n"] / wall,
        "vehicle_steps_per_s": opt["n"] * cfg.n_steps / wall,
        "converged_fraction": float(res.summary()["converged_fraction"]),
        "bare_run_s": bare_run,
        "bare_first_s": bare_compile,
        "overhead_run": run_s / bare_run - 1.0,
        # the study's own rollout (compute only) against simulate_batch on the same samples
        "study_rollout_rate": opt["n"] * cfg.n_steps / run_s,
        "simulate_batch_rate": opt["n"] * cfg.n_steps / bare_run,
        "overhead_end_to_end": wall / bare_run - 1.0,
    }


def run(cfg):
    opt = {"n": cfg.get("basin_n", 4096), "t_final": cfg.get("basin_t_final", 5.0)}
    r = run_child(
        ["_child", "basin", json.dumps(opt)],
        {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
        timeout=cfg.get("basin_timeout", 1800),
    )
    r["extrapolated_1e6_x_5s_h"] = 1e6 * 5.0 / r["t_final"] / r["samples_per_s"] / 3600.0
    return r


def table(res):
    rows = [
        (
            f"position, N = {res['n']}, t_final = {res['t_final']} s, dt = 1e-3, f32, {res['devices']} dev",
            res["samples_per_s"],
            res["vehicle_steps_per_s"],
            res["compile_s"],
            res["wall_s"],
            res["extrapolated_1e6_x_5s_h"],
        )
    ]
    return md_table(
        [
            "study",
            "samples/s (warm, end to end)",
            "vehicle-steps/s",
            "compile [s]",
            "wall, warm [s]",
            "10^6 x 5 s [h] (extrapolated)",
        ],
        rows,
    ) + (
        f"\n\nConverged fraction (Haar-weighted) in this run: {fmt(res['converged_fraction'])}.  "
        f"Bare batched rollout of the same samples (`simulate_batch`, outputs='final'): {fmt(res['bare_run_s'])} s "
        f"(median of {res['repeats']}, interleaved with the study's runs); the study's run time {fmt(res['run_s'])} s, i.e. overhead "
        f"{100 * res['overhead_run']:+.1f} % (compute only) and {100 * res['overhead_end_to_end']:+.1f} % end to end "
        "(files, manifest, progress, classification)."
    )
