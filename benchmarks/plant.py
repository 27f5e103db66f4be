"""The speed cost of each plant option (``geoquad_jax.Plant``), one row per option, all in one
process (ratios comparable even on a loaded machine; the absolute rates are not):

    python -m benchmarks.plant                       # B = 4096, 200 steps, rk4, float32, position mode
    python -m benchmarks.plant --batch 1024 --steps 50 --repeats 2 --out /tmp/plant_bench.json

Rows: today's plant (params a QuadParams), a trivial Plant (nominal only: the same program),
the per-rotor clip at 15 N, the prioritized mixer, the rotor lag (tau = 20 ms), a per-vehicle
+-20 % mass/inertia mismatch (params batched), constant force + moment, the gust process,
sensor noise, and all of them.  Rate = batch x steps / wall time of one ``simulate_batch``
(outputs="final") call, compilation excluded (a warm-up call), median of ``--repeats``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from benchmarks._common import machine_info, random_states, timeit  # noqa: E402


def variants(B, dtype):
    import jax
    import jax.numpy as jnp

    import geoquad_jax as gq
    from geoquad_jax._plant import PlantSpec

    P = gq.QuadParams.paper(dtype)
    batched = lambda spec: jax.vmap(spec.build, in_axes=(None, -1), out_axes=-1)(P, jnp.arange(B))  # noqa: E731
    noise = dict(noise=(0.01, 0.02, 0.005, 0.05))
    gust = dict(gust=(1.0, 1.0, 0.5), gust_time=0.5)
    dist = dict(force=(0.5, -0.3, 1.0), moment=(0.0, 0.0, 0.1))
    lag = dict(tau=0.02)
    mis = dict(mass_spread=0.2, inertia_spread=0.2)
    # (name, params, params_batched, motor_limit)
    return [
        ("today (QuadParams)", P, False, None),
        ("trivial Plant (= model)", gq.Plant(nominal=P), False, None),
        ("per-rotor clip 15 N (today's)", P, False, 15.0),
        ("prioritized mixer 15 N", PlantSpec(mixer="prioritized").build(P), False, 15.0),
        ("rotor lag tau 20 ms", PlantSpec(**lag).build(P), False, None),
        ("mismatch +-20 % per vehicle", batched(PlantSpec(**mis)), True, None),
        ("constant force + moment", PlantSpec(**dist).build(P), False, None),
        ("gust process", batched(PlantSpec(**gust)), True, None),
        ("sensor noise", batched(PlantSpec(**noise)), True, None),
        (
            "all (prioritized, lag, mismatch, disturbance, gust, noise)",
            batched(PlantSpec(mixer="prioritized", **lag, **mis, **dist, **gust, **noise)),
            True,
            15.0,
        ),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import geoquad_jax as gq

    dtype = jnp.float64 if args.x64 else jnp.float32
    B, n = args.batch, args.steps
    s0 = random_states(B, dtype)
    K = gq.Gains.paper(gq.QuadParams.paper(dtype))
    man = gq.maneuvers.hover()
    info = machine_info()
    print(f"# plant options, position mode hover, rk4, {dtype.__name__}, B = {B}, {n} steps")
    print(f"# {info['cpu']}, {info['cores']} cores, load {info.get('load_average_1_5_15')}, jax {info['jax']}")
    rows = []
    base = None
    for name, p, pb, ml in variants(B, dtype):

        def call(p=p, pb=pb, ml=ml):
            return gq.simulate_batch(
                s0, man, p, K, dt=args.dt, t_final=n * args.dt, params_batched=pb, motor_limit=ml, outputs="final"
            )

        t = timeit(call, repeats=args.repeats)
        rate = B * n / t
        base = rate if base is None else base
        rows.append({"option": name, "wall_s": t, "vehicle_steps_per_s": rate, "relative": rate / base})
        print(f"{name:60s} {rate:12.4g} vehicle-steps/s  x{rate / base:5.2f}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": info, "batch": B, "steps": n, "dtype": dtype.__name__, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
