"""What early decisions with lanes that refill save (issue 16): ``run_study`` (position mode,
the paper's vehicle and gains, float32, RK4, dt = 1e-3, x(0) in a 1 m ball) with
``--full-horizon`` against early decisions, at several chunk / lane settings and horizons, in
one process with 2 host devices, compile and a one-chunk warm-up excluded, one run each (a run
is long), in the order given.  Each row: the run wall, the effective rate (samples x horizon steps / wall), the
fraction of vehicle-steps the samples needed (``steps_run``) and whether the classes and
convergence times equal the full-horizon run of the same horizon (mismatches).

    python -m benchmarks.lanes [--samples 65536] [--rows full:5:default,early:5:default,early:5:4096,early:20:default]
                               [--repeat 1] [--out benchmarks/lanes.json]

A row is ``policy:t_final:chunk[:micro_batch[:lanes]]`` (chunk ``default``: run_study's default,
``basin.default_chunk_size``).  The result (JSON, with the CPU
model, its vector width and the load average before and after) is printed and written to --out
after every row (atomically), so an interrupted run keeps its rows.

``--repeat R`` runs the rows R times in rounds (row 1, row 2, ..., row 1, row 2, ...; the
warm-up in the first round only), and records per round each row's run time over the round's
first row's, with the median over rounds (``ratios``): on a machine whose speed drifts
between rows (a shared host: the same program's run time moved 2x within minutes), ratios of
neighbouring runs are the figure to trust, not ratios of rows run minutes apart."""

from __future__ import annotations

import argparse
import json
import os
import sys

from ._common import machine_info, parse_rows_args, run_rows, write_json_atomic


def _row(spec: str) -> dict:
    parts = spec.split(":")
    r = {"policy": parts[0], "t_final": float(parts[1]), "chunk": None if parts[2] == "default" else int(parts[2])}
    r["micro_batch"] = int(parts[3]) if len(parts) > 3 and parts[3] else None  # empty: the default
    r["lanes"] = int(parts[4]) if len(parts) > 4 and parts[4] else None
    if r["policy"] not in ("full", "early"):
        raise SystemExit(f"row {spec!r}: policy must be full or early")
    return r


def _child(opt):
    import dataclasses
    import time

    import jax
    import numpy as np

    from geoquad_jax import basin

    rows, ref, warmed = [], {}, {}
    for i, r in enumerate(opt["rows"] * opt.get("repeat", 1)):
        cfg = basin.BasinConfig(
            mode="position",
            n_samples=opt["n"],
            t_final=r["t_final"],
            dt=1e-3,
            x_radius=1.0,
            seed=0,
            early_decisions=r["policy"] == "early",
        )
        kw = dict(chunk_size=r["chunk"], micro_batch=r["micro_batch"], lanes=r["lanes"], progress=False)
        # warm-up: one chunk with the row's program (the first run of a program in a process ran
        # up to 1.6x slower than the next, beyond its compile: not the row's figure)
        chunk = min(basin.default_chunk_size(cfg) if r["chunk"] is None else r["chunk"], cfg.n_samples)
        spec = json.dumps(r, sort_keys=True)
        if spec not in warmed:  # (its compile time: the warm-up's)
            warm = basin.run_study(dataclasses.replace(cfg, n_samples=min(chunk, cfg.n_samples)), None, **kw)
            warmed[spec] = warm.timing["compile_s"]
        t0 = time.perf_counter()
        res = basin.run_study(cfg, None, **kw)
        wall = time.perf_counter() - t0
        d = res.data
        row = dict(r, wall_s=wall, run_s=res.timing["run_s"], compile_s=warmed[spec], chunk_used=chunk)
        row["round"] = i // len(opt["rows"])
        row["effective_rate"] = opt["n"] * cfg.n_steps / res.timing["run_s"]
        row["steps_fraction"] = float(np.sum(d["steps_run"], dtype=np.float64) / (opt["n"] * cfg.n_steps))
        row["decided_early"] = int(np.sum(d["decided_step"] >= 0))
        key = r["t_final"]
        if r["policy"] == "full":
            ref[key] = (d["cls"], d["t_conv"])
        elif key in ref:
            cls, tc = ref[key]
            row["mismatches_cls"] = int(np.sum(cls != d["cls"]))
            row["mismatches_t_conv"] = int(np.sum(~((tc == d["t_conv"]) | (np.isnan(tc) & np.isnan(d["t_conv"])))))
        row["load_after"] = os.getloadavg()
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"devices": jax.local_device_count(), "n": opt["n"], "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.lanes", description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=65536)
    ap.add_argument("--rows", default="full:5:default,early:5:default,early:5:4096,early:20:default")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the rows (ratios per round: see the docstring)")
    a = parse_rows_args(ap, argv, _child)
    if a is None:  # the child process
        return 0
    if a.repeat < 1:
        raise SystemExit("--repeat must be >= 1")
    opt = {"n": a.samples, "rows": [_row(s) for s in a.rows.split(",")], "repeat": a.repeat}
    res = {"command": "python -m benchmarks.lanes " + " ".join(argv if argv is not None else sys.argv[1:])}
    res["machine_before"] = machine_info()  # CPU model, avx512f, load average
    res["n"] = a.samples

    def show(row):
        print(
            f"{row['policy']:>5} t_final {row['t_final']:g} s chunk {row['chunk_used']} micro {row['micro_batch']} "
            f"lanes {row['lanes']}: run {row['run_s']:.1f} s, effective {row['effective_rate']:.3g} vehicle-steps/s, "
            f"steps {row['steps_fraction']:.3f}, mismatches {row.get('mismatches_cls', '-')}/"
            f"{row.get('mismatches_t_conv', '-')}",
            flush=True,
        )

    rc = run_rows("benchmarks.lanes", opt, res, "rows", a.out, show)
    res["ratios"] = round_ratios(res["rows"], len(opt["rows"]))
    for row in res["ratios"]:
        print(f"row {row['row']}: run / row 0's per round {row['per_round']}, median {row['median']:.3f}", flush=True)
    if a.out:
        write_json_atomic(a.out, res)
    return rc


def round_ratios(rows, per_round: int) -> list:
    """Each row's run time over its round's first row's, per round, and the median over
    rounds (complete rounds only)."""
    import statistics

    rounds = [rows[i : i + per_round] for i in range(0, len(rows) - per_round + 1, per_round)]
    out = []
    for j in range(per_round):
        per = [rd[j]["run_s"] / rd[0]["run_s"] for rd in rounds]
        out.append(
            {"row": j, "per_round": [round(x, 4) for x in per], "median": statistics.median(per) if per else None}
        )
    return out


if __name__ == "__main__":
    sys.exit(main())
