"""Early decisions against ``--full-horizon``, field by field (issue 16): for each study, the
same samples are run twice with ``basin.run_study`` (float32, RK4, 2 host devices, chunks of
4096, in memory), once with early decisions (the default) and once with
``BasinConfig(early_decisions=False)``, and every stored per-sample field is compared for
exact equality (NaN equal to NaN).  ``final_*`` (the errors at t_final) are compared only on
samples not decided early: a sample decided early stores its errors at ``decided_step``
(docs/basins.md, "Lanes that refill").  ``decided_step`` and ``steps_run`` exist only with
early decisions.

    python -m benchmarks.early_equality [--samples 100000] [--studies attitude,attitude15,position,velocity]
                                        [--out docs/results/early_equality.json]

The studies (those of tests/test_decide.py; everything else is BasinConfig's default):
attitude (4 s, dt 2e-3), attitude15 (the same with a 15 N rotor limit), position (5 s,
dt 1e-3), velocity (5 s, dt 1e-3).  Per study the JSON holds the mismatch count of every
field, the class counts, the fraction of vehicle-steps computed (``steps_run``) beside the
fraction a perfect sound rule would need (the "oracle": a converged sample decided at its
convergence step, a frozen one at the period it froze in, any other at n_steps), and both
run walls (compile excluded, no warm-up: the early run of the first study is its process's
first run, which ran up to 1.6x slower than a warm one; speed figures are benchmarks/lanes.py's).  The file is rewritten atomically after every
study, so an interrupted run keeps its studies."""

from __future__ import annotations

import argparse
import json
import os
import sys

from ._common import machine_info, parse_rows_args, run_rows

STUDIES = {
    "attitude": dict(mode="attitude", t_final=4.0, dt=2e-3),
    "attitude15": dict(mode="attitude", t_final=4.0, dt=2e-3, motor_limit=15.0),
    "position": dict(mode="position", t_final=5.0, dt=1e-3),
    "velocity": dict(mode="velocity", t_final=5.0, dt=1e-3),
}
SKIP = ("decided_step", "steps_run")  # what early decisions did (-1 / n_steps with the full horizon)


def _equal(a, b):
    import numpy as np

    if a.dtype.kind == "f":
        return (a == b) | (np.isnan(a) & np.isnan(b))
    return a == b


def compare(full: dict, early: dict) -> dict:
    """Mismatch counts per field between two studies' ``data`` of the same samples (the
    ``final_*`` fields only where ``early["decided_step"] < 0``).  Fields present in one only
    are listed under ``"only_full"`` / ``"only_early"``."""
    import numpy as np

    if not np.array_equal(full["index"], early["index"]):
        raise ValueError("the two studies hold different samples")
    undecided = early["decided_step"] < 0
    out, fields = {}, sorted((set(full) & set(early)) - set(SKIP))
    for k in fields:
        a, b = np.asarray(full[k]), np.asarray(early[k])
        if a.shape != b.shape:
            out[k] = f"shape {a.shape} != {b.shape}"
            continue
        eq = _equal(a, b)
        if eq.ndim > 1:
            eq = eq.reshape(len(a), -1).all(axis=1)
        if k.startswith("final_"):
            eq = eq | ~undecided
        out[k] = int(np.sum(~eq))
    return {
        "fields": out,
        "only_full": sorted(set(full) - set(early)),
        "only_early": sorted(set(early) - set(full) - set(SKIP)),
    }


def _child(opt):
    import time

    import numpy as np

    from geoquad_jax import basin
    from geoquad_jax.basin._study import CLASS_NAMES, CONVERGED, DIVERGED, FELL, NONFINITE

    for name in opt["studies"]:
        row = {"study": name, "config": dict(STUDIES[name]), "n": opt["n"]}
        data = {}
        for policy in ("early", "full"):
            cfg = basin.BasinConfig(**STUDIES[name], n_samples=opt["n"], seed=0, early_decisions=policy == "early")
            t0 = time.perf_counter()
            res = basin.run_study(cfg, None, chunk_size=4096, progress=False)
            row[f"{policy}_wall_s"] = time.perf_counter() - t0
            row[f"{policy}_run_s"] = res.timing["run_s"]
            row[f"{policy}_compile_s"] = res.timing["compile_s"]
            if policy == "early":
                row["early_decisions"] = res.manifest.get("early_decisions")
            data[policy] = res.data
        full, early = data["full"], data["early"]
        n_steps = basin.BasinConfig(**STUDIES[name], n_samples=opt["n"]).n_steps
        dt = STUDIES[name]["dt"]
        row.update(compare(full, early))
        row["mismatches"] = sum(v for v in row["fields"].values() if isinstance(v, int))
        cls = full["cls"]
        row["classes"] = {c: int(np.sum(cls == i)) for i, c in enumerate(CLASS_NAMES)}
        row["decided_early"] = int(np.sum(early["decided_step"] >= 0))
        total = float(opt["n"]) * n_steps
        row["steps_fraction"] = float(np.sum(early["steps_run"], dtype=np.float64) / total)
        conv = cls == CONVERGED
        frozen = np.isin(cls, (DIVERGED, NONFINITE, FELL))
        oracle = np.where(conv, np.rint(np.nan_to_num(full["t_conv"]) / dt), n_steps)
        oracle = np.where(frozen, early["steps_run"], oracle)
        row["oracle_fraction"] = float(np.sum(oracle, dtype=np.float64) / total)
        row["run_ratio_early_over_full"] = row["early_run_s"] / row["full_run_s"]
        row["load_after"] = os.getloadavg()
        print(json.dumps(row), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.early_equality", description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--studies", default=",".join(STUDIES))
    a = parse_rows_args(ap, argv, _child)
    if a is None:  # the child process
        return 0
    studies = a.studies.split(",")
    bad = [s for s in studies if s not in STUDIES]
    if bad or a.samples <= 0:
        raise SystemExit(f"unknown studies {bad} (known: {sorted(STUDIES)})" if bad else "--samples must be > 0")
    res = {"command": "python -m benchmarks.early_equality " + " ".join(argv if argv is not None else sys.argv[1:])}
    res["machine_before"] = machine_info()  # CPU model, vector flags, load average

    def show(row):
        print(
            f"{row['study']}: {row['n']} samples, mismatches {row['mismatches']} "
            f"(cls {row['fields'].get('cls')}, t_conv {row['fields'].get('t_conv')}), decided early "
            f"{row['decided_early']}, steps {row['steps_fraction']:.3f} (oracle {row['oracle_fraction']:.3f}), "
            f"run early/full {row['early_run_s']:.1f}/{row['full_run_s']:.1f} s",
            flush=True,
        )

    return run_rows("benchmarks.early_equality", {"n": a.samples, "studies": studies}, res, "studies", a.out, show)


if __name__ == "__main__":
    sys.exit(main())
