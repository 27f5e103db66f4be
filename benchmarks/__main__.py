"""``python -m benchmarks all|quick|<name> [--out DIR]`` from the repository root.

``all`` (< 10 min here) regenerates benchmarks/RESULTS.md, results.json and
rate_vs_batch.png; ``targets`` (~5 min) measures only the figures of the performance targets
(simulate_batch against the prototype at B = 4096 and 65,536, the basin study's rollout
against simulate_batch, float64 against float32, the gain gradient against the forward pass)
into --out (default ``benchmarks/targets/``); ``quick`` (< 1 min) runs a reduced set (what CI
smoke-tests) and writes into --out (default: a ``quick/`` folder next to this file).
``<name>`` runs one benchmark: throughput, prototype, devices, numpy, limits, gradient,
compile, rotorpy, basin; ``report`` re-renders RESULTS.md from the results.json in --out
(default benchmarks/).  ``--prototype DIR``: the external speed prototype's folder (the
``prototype`` benchmark is skipped without it).  Every run prints the CPU model, its vector
width and the load average first, and RESULTS.md records them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
NAMES = ("limits", "throughput", "prototype", "devices", "numpy", "rotorpy", "gradient", "compile", "basin")

CONFIGS = {
    "all": {
        "batches": [1, 64, 1024, 4096, 16384, 65536],
        "steps": 100,
        "repeats": 3,
        "ref_batch": 4096,
        "batches_2dev": [1024, 4096, 16384, 65536],
        "numpy_batches": [1024, 4096, 16384],
        "numpy_steps": 10,
        "grad_batch": 256,
        "grad_steps": 1000,
        "grad_modes": ["forward", "jvp", "grad_ckpt"],
        "rotorpy_batch": 4096,
        "rotorpy_steps": 20,
        "basin_n": 4096,
        "basin_t_final": 5.0,
    },
    # the figures of the performance targets only (issue 18), every ratio from one run
    "targets": {
        "batches": [],
        "n_variants": 0,
        "naive": False,
        "steps": 100,
        "repeats": 5,
        "ref_batch": 4096,
        "batches_2dev": [4096],
        "f64_2dev": True,
        "grad_batch": 256,
        "grad_steps": 1000,
        "grad_modes": ["forward", "jvp", "grad_ckpt"],
        "basin_n": 4096,
        "basin_t_final": 5.0,
        "cost_variants": False,
        "names": ["limits", "prototype", "throughput", "gradient", "basin"],
    },
    "quick": {
        "batches": [256, 4096],
        "steps": 50,
        "repeats": 2,
        "ref_batch": 4096,
        "n_variants": 0,
        "naive": False,
        "batches_2dev": [4096],
        "f64_2dev": False,
        "numpy_batches": [4096],
        "numpy_steps": 5,
        "cost_variants": False,
        "block_costs": False,
        "matmul_n": 1024,
        "copy_mb": 64,
        "grad_modes": [],
        "compile_batch": False,
        "compile_t_final": 1.0,
        "rotorpy_batch": 1024,
        "rotorpy_steps": 5,
        "numpy_check": False,
        "names": ["limits", "throughput", "numpy", "rotorpy"],
    },
    # the in-process smoke test: tiny, no child processes
    "tiny": {
        "batches": [64],
        "steps": 10,
        "repeats": 1,
        "ref_batch": 64,
        "n_variants": 0,
        "naive": False,
        "two_devices": False,
        "numpy_batches": [64],
        "numpy_steps": 2,
        "cost_batch": 64,
        "cost_variants": False,
        "block_costs": False,
        "matmul_n": 256,
        "copy_mb": 8,
        "grad_modes": [],
        "compile_batch": False,
        "compile_t_final": 0.01,
        "rotorpy_batch": 8,
        "rotorpy_steps": 2,
        "numpy_check": False,
        "names": ["limits", "throughput", "numpy"],
    },
}


def _module(name):
    import importlib

    mod = {"numpy": "numpy_baseline", "compile": "compile_time", "rotorpy": "rotorpy_peer", "basin": "basin_study"}.get(
        name, name
    )
    return importlib.import_module(f"benchmarks.{mod}")


def summary(results):
    """The headline table: our rate, NumPy's, RotorPy's and the limit, with ratios (one run)."""
    from ._common import fmt, md_table

    thr = results.get("throughput")
    if not thr:
        return ""
    from .throughput import best

    ref_b = max(r["batch"] for r in thr["rows"])
    ours1 = best(
        thr,
        devices=1,
        dtype="float32",
        mode="position",
        integrator="rk4",
        feedforward=True,
        layout="soa",
        api="simulate_batch",
    )
    ours2 = best(
        thr,
        devices=2,
        dtype="float32",
        mode="position",
        integrator="rk4",
        feedforward=True,
        layout="soa",
        api="simulate_batch",
    )
    ours = max([r for r in (ours1, ours2) if r], key=lambda r: r["rate"])
    f64 = best(thr, dtype="float64", mode="position", integrator="rk4", layout="soa")
    rows = [
        ("geoquad_jax simulate_batch, f32, best", ours["rate"], 1.0, f"batch {ours['batch']}, {ours['devices']} dev")
    ]
    if ours1 and ours2:
        rows.append(
            ("  ... 1 device (best batch)", ours1["rate"], ours1["rate"] / ours["rate"], f"batch {ours1['batch']}")
        )
        rows.append(
            ("  ... 2 devices (best batch)", ours2["rate"], ours2["rate"] / ours["rate"], f"batch {ours2['batch']}")
        )
    if f64:
        rows.append(
            (
                "geoquad_jax simulate_batch, f64, best",
                f64["rate"],
                f64["rate"] / ours["rate"],
                f"batch {f64['batch']}, {f64['devices']} dev",
            )
        )
    naive = best(thr, api="vmap_simulate")
    if naive:
        rows.append(("jax.vmap(simulate), f32", naive["rate"], naive["rate"] / ours["rate"], f"batch {naive['batch']}"))
    vm = best(thr, layout="vmap", api="simulate_batch")
    if vm:
        rows.append(
            ("simulate_batch layout='vmap', f32", vm["rate"], vm["rate"] / ours["rate"], f"batch {vm['batch']}")
        )
    noff = best(thr, feedforward=False)
    if noff:
        rows.append(
            (
                "same, feed-forward DROPPED (not our controller)",
                noff["rate"],
                noff["rate"] / ours["rate"],
                f"batch {noff['batch']}",
            )
        )
    pr = results.get("prototype")
    if pr and not pr.get("skipped"):
        for r in pr["rows"]:
            rows.append(
                (
                    f"external speed prototype, f32, 2 dev, batch {r['batch']} (same process)",
                    r["prototype"],
                    r["prototype"] / ours["rate"],
                    f"simulate_batch beside it: {fmt(r['ours'])} = {fmt(r['ratio'])}x the prototype",
                )
            )
    nb = results.get("numpy")
    if nb:
        for dt in ("float32", "float64"):
            rs = [r for r in nb["rows"] if r["dtype"] == dt]
            if rs:
                b = max(rs, key=lambda r: r["rate"])
                rows.append(
                    (f"NumPy vectorized baseline, {dt}", b["rate"], b["rate"] / ours["rate"], f"batch {b['batch']}")
                )
    rp = results.get("rotorpy")
    if rp and not rp.get("skipped"):
        rows.append(("RotorPy batched SE3Control", rp["rate"], rp["rate"] / ours["rate"], f"batch {rp['batch']}"))
    elif rp:
        rows.append(("RotorPy batched SE3Control", None, None, "not installed (skipped)"))
    lim = results.get("limits")
    if lim:
        c = lim["costs"][0]
        fl, by = c["flops_per_vehicle_step"], c["bytes_per_vehicle_step"]
        el = lim["elementwise_f32_flops"] / fl
        mm = lim["matmul_f32_flops"] / fl
        bw = lim["copy_bytes_per_s"] / by
        rows.append(
            (
                "limit: fused element-wise FLOP/s / compiled FLOP per step",
                el,
                el / ours["rate"],
                f"{fmt(fl)} FLOP/step; ours = {fmt(ours['rate'] / el)} of it",
            )
        )
        rows.append(
            (
                "limit: matmul FLOP/s / compiled FLOP per step",
                mm,
                mm / ours["rate"],
                f"ours = {fmt(ours['rate'] / mm)} of it",
            )
        )
        rows.append(
            (
                "limit: copy bandwidth / bytes per step",
                bw,
                bw / ours["rate"],
                f"{fmt(by)} B/step; ours = {fmt(ours['rate'] / bw)} of it",
            )
        )
    del ref_b
    return md_table(["what", "vehicle-steps/s", "ratio to ours", "note"], rows)


def targets(results):
    """The performance targets (issue 18) as measured in this run: ratio, target, met."""
    from ._common import md_table

    rows = []
    pr = results.get("prototype")
    if pr and not pr.get("skipped"):
        for r in pr["rows"]:
            rows.append(
                (f"simulate_batch / prototype, B = {r['batch']}, f32, 2 dev", r["ratio"], ">= 1.0", r["ratio"] >= 1.0)
            )
    elif pr:
        rows.append(("simulate_batch / prototype", None, ">= 1.0", f"not measured: {pr.get('reason')}"))
    bs = results.get("basin")
    if bs and "study_rollout_rate" in bs:
        q = bs["study_rollout_rate"] / bs["simulate_batch_rate"]
        rows.append(("basin study rollout / simulate_batch (same samples, compute only)", q, ">= 0.9", q >= 0.9))
    thr = results.get("throughput")
    if thr:
        from .throughput import best

        for dev in (2, 1):
            kw = dict(devices=dev, mode="position", integrator="rk4", layout="soa", api="simulate_batch", batch=4096)
            f32, f64 = best(thr, dtype="float32", **kw), best(thr, dtype="float64", **kw)
            if f32 and f64:
                q = f64["rate"] / f32["rate"]
                rows.append((f"float64 / float32 simulate_batch, B = 4096, {dev} dev", q, ">= 0.5", q >= 0.5))
                break
    gr = results.get("gradient")
    if gr:
        for r in gr["rows"]:
            if r["mode"] != "forward" and r.get("ratio_to_forward") is not None:
                q = r["ratio_to_forward"]
                rows.append(
                    (
                        f"gain gradient ({r['mode']}) / forward, B = {r['batch']}, {r['steps']} steps",
                        q,
                        "<= 4",
                        q <= 4.0,
                    )
                )
    if not rows:
        return ""
    return md_table(
        ["what", "measured", "target", "met"],
        [(a, b, c, "yes" if d is True else ("no" if d is False else d)) for a, b, c, d in rows],
    )


#: Crazyflow (utiasDSL/crazyflow, the closest JAX peer), as quoted in issue 9 from its README:
#: 1.56e7 steps/s at 65,536 worlds on a 16-core AMD Ryzen 9 7950X CPU, a Mellinger controller
#: without our exact feed-forward.  (The README versions we could read give a chart only.)
CRAZYFLOW = {"rate": 1.56e7, "cores": 16, "worlds": 65536, "cpu": "AMD Ryzen 9 7950X (16 cores)"}


def per_core(results):
    """Our per-core rate (best 2-device simulate_batch row / 2) beside Crazyflow's quoted one."""
    from ._common import fmt, md_table

    thr = results.get("throughput")
    if not thr:
        return ""
    from .throughput import best

    two = best(
        thr,
        devices=2,
        dtype="float32",
        mode="position",
        integrator="rk4",
        feedforward=True,
        layout="soa",
        api="simulate_batch",
    )
    if not two:
        return ""
    ours = two["rate"] / 2
    cf = CRAZYFLOW["rate"] / CRAZYFLOW["cores"]
    rows = [
        (
            "geoquad_jax simulate_batch (2 host devices on 2 cores) / 2",
            ours,
            f"batch {two['batch']}, this machine, exact feed-forward, RK4, float32",
        ),
        (
            "Crazyflow, quoted: 1.56e7 steps/s / 16 cores",
            cf,
            f"{CRAZYFLOW['worlds']} worlds, {CRAZYFLOW['cpu']}, Mellinger controller (no exact feed-forward)",
        ),
    ]
    return (
        md_table(["what", "vehicle-steps/s per core", "note"], rows)
        + f"\n\nRatio {fmt(ours / cf)}. Caveats: different CPUs (this machine's in the header above, Zen 4 there), different "
        "controllers (ours computes the exact Omega_c and its derivative, about half of our step), different "
        "integrators and models, and Crazyflow's figure is theirs, not re-measured here; per-core division "
        "assumes linear scaling, which our 2-device runs show (benchmarks/NOTES.md section 8) and a 16-core "
        "run may not."
    )


def _common_line(info):
    from ._common import machine_line

    return machine_line(info)


def write_results(results, cfg_name, out, argv, machine=None):
    from geoquad_jax._jsonio import write_json

    from ._common import machine_info

    os.makedirs(out, exist_ok=True)
    info = machine or machine_info()
    write_json(
        os.path.join(out, "results.json"),
        {"machine": info, "config": cfg_name, "argv": argv, "results": results},
        indent=1,
        default=str,
    )
    if "throughput" in results:
        from .throughput import plot

        thr = dict(results["throughput"])
        nb = results.get("numpy")
        if nb:
            b = max((r for r in nb["rows"] if r["dtype"] == "float32"), key=lambda r: r["rate"], default=None)
            if b:
                thr["hlines"] = [{"rate": b["rate"], "label": "NumPy float32 (best batch)", "color": "C3"}]
        plot(thr, os.path.join(out, "rate_vs_batch.png"))
    lines = [
        "# geoquad-jax benchmark results",
        "",
        f"Generated by `{argv}` (from the repository root), config `{cfg_name}`.",
        "",
        "| machine | |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in info.items()]
    lines += [
        "",
        "All rates are vehicle-steps per second (batch x steps / wall time), warm-up (compilation)",
        "excluded, `block_until_ready`, median of repeats, measured in ONE run, so the ratios are",
        "comparable even when the absolute figures move with the machine's load (see load average above;",
        "this machine is shared with other jobs).",
        "",
    ]
    tg = targets(results)
    if tg:
        lines += ["## Performance targets (issue 18), this run", "", _common_line(info), "", tg, ""]
    s = summary(results)
    if s:
        lines += ["## Summary: ours vs NumPy vs RotorPy vs the machine's limit", "", s, ""]
    titles = {
        "limits": "Machine limits and cost per vehicle-step",
        "throughput": "Throughput sweep",
        "numpy": "Vectorized NumPy baseline (same closed loop, exact feed-forward by hand)",
        "prototype": "Side by side with the external speed prototype",
        "devices": "One host device against two",
        "rotorpy": "RotorPy",
        "gradient": "Gradient with respect to the gains",
        "compile": "Compile time",
        "basin": "End-to-end basin study",
    }
    pc = per_core(results)
    if pc:
        lines += ["## Per core, beside Crazyflow", "", pc, ""]
    for name in NAMES:
        if name in results:
            lines += [f"## {titles[name]}", "", _module(name).table(results[name]), ""]
    if "throughput" in results:
        lines += ["![rate vs batch](rate_vs_batch.png)", ""]
    with open(os.path.join(out, "RESULTS.md"), "w") as f:
        f.write("\n".join(lines))
    return os.path.join(out, "RESULTS.md")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_child":  # internal: python -m benchmarks _child <name> <json>
        import jax

        jax.config.update("jax_enable_x64", True)
        print(json.dumps(_module(argv[1]).child(argv[2:])))
        return 0
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["all", "targets", "quick", "tiny", "report", *NAMES])
    ap.add_argument(
        "--out", default=None, help="output folder (default: benchmarks/ for all, benchmarks/quick otherwise)"
    )
    ap.add_argument(
        "--prototype",
        default=None,
        metavar="DIR",
        help="folder of the external speed prototype (its rollouts.py); default: $GEOQUAD_PROTOTYPE, else skipped",
    )
    a = ap.parse_args(argv)
    if a.prototype:
        os.environ["GEOQUAD_PROTOTYPE"] = os.path.abspath(a.prototype)
    import jax

    jax.config.update("jax_enable_x64", True)  # float32 runs use float32 arrays explicitly
    if a.what == "report":  # re-render RESULTS.md (and the figure) from an existing results.json
        out = a.out or HERE
        with open(os.path.join(out, "results.json")) as f:
            saved = json.load(f)
        path = write_results(
            saved["results"],
            saved["config"],
            out,
            saved.get("argv", "python -m benchmarks all"),
            machine=saved.get("machine"),
        )
        print(f"[benchmarks] re-rendered {path} from {os.path.join(out, 'results.json')}")
        return 0
    cfg_name = a.what if a.what in CONFIGS else "all"
    cfg = CONFIGS[cfg_name]
    names = tuple(cfg.get("names", NAMES)) if a.what in CONFIGS else (a.what,)
    sub = {"tiny": "tiny", "targets": "targets"}.get(a.what, "quick")
    out = a.out or (HERE if a.what == "all" else os.path.join(HERE, sub))
    from ._common import machine_line

    print(f"[benchmarks] {machine_line()}", flush=True)
    results = {}
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        results[name] = _module(name).run(cfg)
        print(f"[benchmarks] {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    results["_wall_s"] = time.perf_counter() - t_all
    # the command as run, with the prototype's folder (a path on this machine) written as DIR
    shown = ["DIR" if i > 0 and argv[i - 1] == "--prototype" else x for i, x in enumerate(argv)]
    shown = ["--prototype=DIR" if x.startswith("--prototype=") else x for x in shown]
    path = write_results(results, cfg_name, out, "python -m benchmarks " + " ".join(shown))
    print(f"[benchmarks] wrote {path} ({results['_wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
