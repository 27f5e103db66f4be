"""Which basin-study chunk size is fastest on this CPU: ``run_study`` (position mode, the
paper's vehicle and gains, float32, RK4, dt = 1e-3) at several ``chunk_size`` values, in one
process with 2 host devices, compile excluded, the repeats of all sizes interleaved (so each
sees the same machine), medians.  The library and the CLI share one default
(``geoquad_jax._parallel.DEFAULT_CHUNK``); this is the measurement it was picked by.

    python -m benchmarks.chunk_size [--samples 16384] [--t-final 0.5] [--sizes 1024,2048,4096,8192]
                                    [--repeats 3] [--out benchmarks/chunk_size.json] [--no-wait]

The result (JSON, with the CPU model, its vector width and the load average) is printed and
written to --out."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from ._common import interleaved, machine_info


def _child(opt):
    import jax

    from geoquad_jax import basin

    cfg = basin.BasinConfig(mode="position", n_samples=opt["n"], t_final=opt["t_final"], dt=1e-3, seed=0)
    fns = {}
    for c in opt["sizes"]:
        basin.run_study(cfg, None, chunk_size=c, progress=False)  # compiles this size
        fns[c] = lambda c=c: basin.run_study(cfg, None, chunk_size=c, progress=False).data["cls"]
    t = interleaved(fns, repeats=opt["repeats"], quiet=opt["quiet"])
    steps = opt["n"] * cfg.n_steps
    rows = {str(c): {**t[c], "vehicle_steps_per_s": steps / t[c]["median_s"]} for c in opt["sizes"]}
    return {"devices": jax.local_device_count(), "n": opt["n"], "t_final": opt["t_final"], "sizes": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.chunk_size", description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=16384)
    ap.add_argument("--t-final", type=float, default=0.5)
    ap.add_argument("--sizes", default="1024,2048,4096,8192")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-wait", action="store_true", help="do not wait for a quiet machine before each repeat")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child is not None:
        print(json.dumps(_child(json.loads(a._child))))
        return 0
    opt = {
        "n": a.samples,
        "t_final": a.t_final,
        "sizes": [int(s) for s in a.sizes.split(",")],
        "repeats": a.repeats,
        "quiet": not a.no_wait,
    }
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks.chunk_size", "--_child", json.dumps(opt)],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
    )
    if p.returncode != 0:
        print(p.stderr[-3000:], file=sys.stderr)
        return 1
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["machine"] = machine_info()  # CPU model, avx512f, load average
    best = max(res["sizes"], key=lambda c: res["sizes"][c]["vehicle_steps_per_s"])
    for c, r in res["sizes"].items():
        rel = r["vehicle_steps_per_s"] / res["sizes"][best]["vehicle_steps_per_s"]
        print(f"chunk {c:>6}: {r['vehicle_steps_per_s']:.3g} vehicle-steps/s ({rel:.2f} of the best, {best})")
    m = res["machine"]
    print(f"CPU: {m['cpu']} (avx512f: {m.get('avx512f')}), load average {m.get('load_average_1_5_15')}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
