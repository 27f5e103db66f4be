"""``simulate_batch`` side by side with an external speed prototype of the same closed loop.

The prototype (a throwaway script written outside this project to find how fast XLA:CPU can
run the position-mode closed loop with the exact Omega_c, dOmega_c, RK4, float32; not part of
geoquad-jax and not distributed with it) is looked for in the folder given by
``python -m benchmarks ... --prototype DIR`` (or the ``GEOQUAD_PROTOTYPE`` environment
variable; the folder holding its ``rollouts.py``); the benchmark is skipped without one.

Both run in ONE fresh child process with 2 host devices and
``--xla_cpu_prefer_vector_width=512`` (the prototype's own setting; ours sets it per
executable anyway), on the same initial conditions (the prototype's: tilts up to 90 deg), the
same circle command x_d(t) = (cos t, sin t, -1), b1d = e1, dt = 2 ms, 500 steps, timed
interleaved (``_common.interleaved``: waits for a quiet machine, redoes disturbed repeats),
medians.  ``simulate_batch`` keeps everything the prototype leaves out: flags, degenerate-input
fallbacks, the freeze policy, general J, the maneuver machinery.
"""

from __future__ import annotations

import json
import os

from ._common import fmt, md_table, run_child

HERE = os.path.dirname(os.path.abspath(__file__))


def prototype_dir():
    """The prototype's folder (``$GEOQUAD_PROTOTYPE``, set by ``--prototype``) or None."""
    d = os.environ.get("GEOQUAD_PROTOTYPE")
    if not d:
        return None
    d = os.path.normpath(os.path.abspath(d))
    return d if os.path.isfile(os.path.join(d, "rollouts.py")) else None


def child(args):
    import sys

    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    import geoquad_jax as gq

    from ._common import interleaved
    from ._variants import maneuver

    opt = json.loads(args[0])
    os.environ["QUAD_MAT"] = "1"  # the prototype's fastest setting (read when it is imported)
    sys.path.insert(0, opt["dir"])
    import rollouts as proto

    steps, dt, reps = opt["steps"], opt["dt"], opt["repeats"]
    man = maneuver("position")  # the circle x_d = (cos t, sin t, -1), exact feed-forward
    p = gq.QuadParams.paper(np.float32)
    k = gq.Gains.paper(p, dtype=np.float32)
    rows = []
    for B in opt["batches"]:
        S, G = proto.make_inputs("soa", B, np.float32, max_angle=np.pi / 2)  # (18, B), batch last
        Sn = np.asarray(S)
        s0 = gq.State(
            x=jnp.asarray(Sn[0:3]),
            v=jnp.asarray(Sn[3:6]),
            R=jnp.asarray(Sn[6:15].reshape(3, 3, B)),
            omega=jnp.asarray(Sn[15:18]),
        )
        fn = proto.soa_rollout(steps, dt, full=True, chunk=4096)
        mesh = Mesh(np.array(jax.devices()), ("b",))
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(P(None, "b"), P()), out_specs=P(None, "b"))
        Sd = jax.device_put(S, NamedSharding(mesh, P(None, "b")))
        comp = jax.jit(fn).lower(Sd, G).compile()

        def ours():
            return gq.simulate_batch(s0, man, p, k, dt, steps * dt, "rk4").state

        def theirs():
            return comp(Sd, G)

        o, t = ours(), np.asarray(theirs())  # warm-up (ours compiles here)
        # same closed loop: the final positions agree (float32, different rounding)
        dx = float(np.max(np.abs(np.asarray(o.x) - t[0:3])))
        res = interleaved({"ours": ours, "prototype": theirs}, repeats=reps)
        r = {
            "batch": B,
            "steps": steps,
            "devices": jax.local_device_count(),
            "max_abs_dx": dx,
            "ours": B * steps / res["ours"]["median_s"],
            "prototype": B * steps / res["prototype"]["median_s"],
            "ours_best": B * steps / res["ours"]["min_s"],
            "prototype_best": B * steps / res["prototype"]["min_s"],
            "foreign_max": max(res["ours"]["foreign_max"], res["prototype"]["foreign_max"]),
        }
        r["ratio"] = r["ours"] / r["prototype"]
        rows.append(r)
    return {"rows": rows, "load_average": list(os.getloadavg())}


def run(cfg):
    d = prototype_dir()
    if d is None:
        return {"skipped": True, "reason": "no prototype folder given (--prototype DIR or GEOQUAD_PROTOTYPE)"}
    opt = {
        "dir": d,
        "batches": cfg.get("proto_batches", [4096, 65536]),
        "steps": cfg.get("proto_steps", 500),
        "dt": 0.002,
        "repeats": cfg.get("proto_repeats", 5),
    }
    flags = "--xla_force_host_platform_device_count=2 --xla_cpu_prefer_vector_width=512"
    return run_child(["_child", "prototype", json.dumps(opt)], {"XLA_FLAGS": flags}, timeout=1200)


def table(res):
    if res.get("skipped"):
        return f"Skipped: {res['reason']}."
    rows = [
        (
            r["batch"],
            r["steps"],
            r["devices"],
            r["ours"],
            r["prototype"],
            r["ratio"],
            r["ours_best"],
            r["prototype_best"],
            r["foreign_max"],
            r["max_abs_dx"],
        )
        for r in res["rows"]
    ]
    return (
        "Same process, interleaved repeats, medians (and best) in vehicle-steps/s; load average "
        f"{fmt(res['load_average'][0])} at the end.\n\n"
        + md_table(
            [
                "batch",
                "steps",
                "devices",
                "simulate_batch",
                "prototype",
                "ratio",
                "ours best",
                "prototype best",
                "foreign load (max)",
                "max abs x difference",
            ],
            rows,
        )
    )
