"""The machine's limits and our cost per vehicle-step.

* float32 matmul FLOP/s (a large ``jnp.dot``, both cores) -- the arithmetic peak;
* fused element-wise FLOP/s (a long polynomial chain on a large array, XLA-fused) -- the
  practical peak for our kind of code (no matmul in a vehicle-step);
* memory bandwidth (a large NumPy copy: bytes read + written per second);
* XLA's cost analysis of ONE compiled batched RK4 step (position mode, exact feed-forward):
  FLOPs and bytes per vehicle-step, for the struct-of-arrays layout (with and without the
  materialization barriers) and for plain ``jax.vmap``; plus the FLOPs the single-vehicle code
  writes (element operations after the component transformation, before XLA).
"""

from __future__ import annotations

import collections

import numpy as np

from ._common import md_table, timeit


def matmul_flops(n=2048, dtype="float32", repeats=5):
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), dtype) * 0.5
    b = jnp.ones((n, n), dtype) * 0.25
    f = jax.jit(lambda a, b: a @ b)
    t = timeit(lambda: f(a, b), repeats=repeats, warmup=2)
    return 2.0 * n**3 / t


def elementwise_flops(n=1 << 20, terms=64, repeats=5):
    import jax
    import jax.numpy as jnp

    x = jnp.linspace(0.0, 1.0, n, dtype=jnp.float32)

    def poly(x):
        y = jnp.zeros_like(x)
        for i in range(terms):
            y = y * x + (1.0 + 1e-3 * i)
        return y

    f = jax.jit(poly)
    t = timeit(lambda: f(x), repeats=repeats, warmup=2)
    return 2.0 * terms * n / t


def copy_bandwidth(mbytes=256, repeats=5):
    src = np.ones(mbytes * (1 << 20) // 4, np.float32)
    dst = np.empty_like(src)
    t = timeit(lambda: np.copyto(dst, src), repeats=repeats, warmup=1)
    return 2.0 * src.nbytes / t


def step_cost(batch=4096, dtype="float32", layout="soa", min_fanout=2, integrator="rk4", dup_cost=64):
    """XLA cost analysis of one compiled batched step: per vehicle-step FLOPs and bytes."""
    import jax
    import jax.numpy as jnp

    import geoquad_jax as gq
    from geoquad_jax._parallel import COMPILER_OPTIONS
    from geoquad_jax._rollout import Batch, final_summary, make_body

    from ._common import random_states
    from ._variants import maneuver

    dt_ = jnp.dtype(dtype)
    p = gq.QuadParams.paper(dt_)
    k = gq.Gains.paper(p, dtype=dt_)
    s0 = random_states(batch, dt_, seed=0)
    man = maneuver("position")
    body = make_body(
        final_summary(),
        dt=1e-3,
        n_steps=1,
        integrator=integrator,
        batch=Batch(layout=layout, min_fanout=min_fanout, dup_cost=dup_cost),
    )[0]
    f = lambda s, fl, n, p, k: body(s, fl, (), n, man, p, k)  # noqa: E731  (one step of the rollout)
    fl0 = jnp.zeros((batch,), jnp.int32)
    g = jax.jit(lambda s, fl, n: f(s, fl, n, p, k)[:2], compiler_options=COMPILER_OPTIONS)
    comp = g.lower(s0, fl0, jnp.int32(3)).compile()
    ca = comp.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    hlo = comp.as_text()
    res = {
        "layout": layout,
        "min_fanout": min_fanout,
        "dup_cost": dup_cost,
        "dtype": dtype,
        "integrator": integrator,
        "flops_per_vehicle_step": ca.get("flops", float("nan")) / batch,
        "bytes_per_vehicle_step": ca.get("bytes accessed", float("nan")) / batch,
        "transcendentals_per_vehicle_step": ca.get("transcendentals", 0.0) / batch,
        "fusions": hlo.count(" fusion("),
        "transposes": hlo.count(" transpose("),
    }
    if layout == "soa":
        res["written_flops_per_vehicle_step"] = written_flops(f, s0, fl0, p, k)
    return res


def _cost_of(compiled, batch):
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    hlo = compiled.as_text()
    return {
        "flops": ca.get("flops", float("nan")) / batch,
        "bytes": ca.get("bytes accessed", float("nan")) / batch,
        "fusions": hlo.count(" fusion("),
        "hlo_lines": len(hlo.splitlines()),
    }


def block_cost(batch=4096, dtype="float32", K=16, min_fanout=2, dup_cost=64):
    """XLA cost analysis of the rollout's pieces (``_rollout._pieces``), per vehicle: one step
    with the checks and the freeze of a one-step block (``check_every=1``), one step without
    them (the inner step of a block), and one block boundary; a vehicle-step with blocks of K
    costs ``inner + boundary / K``.  (A compiled while loop's body is counted once, so the
    pieces are compiled alone, as ``step_cost`` does for the step.)"""
    import jax
    import jax.numpy as jnp

    import geoquad_jax as gq
    from geoquad_jax._parallel import COMPILER_OPTIONS
    from geoquad_jax._rollout import Batch, _pieces, final_summary, make_body

    from ._common import random_states
    from ._variants import maneuver

    dt_ = jnp.dtype(dtype)
    p = gq.QuadParams.paper(dt_)
    k = gq.Gains.paper(p, dtype=dt_)
    s0 = random_states(batch, dt_, seed=0)
    man = maneuver("position")
    b = Batch(layout="soa", min_fanout=min_fanout, dup_cost=dup_cost)
    body = make_body(final_summary(), dt=1e-3, n_steps=1, batch=b)[0]
    fast, boundary = _pieces(final_summary(), dt=1e-3, n_steps=1, batch=b)[:2]
    fl0 = jnp.zeros((batch,), jnp.int32)
    hold = jnp.zeros((batch,), bool)

    def comp(f, *args):
        return _cost_of(jax.jit(f, compiler_options=COMPILER_OPTIONS).lower(*args).compile(), batch)

    per_step = comp(lambda s, fl, n: body(s, fl, (), n, man, p, k)[:2], s0, fl0, jnp.int32(3))
    inner = comp(lambda s, fl, h, n: fast(s, fl, (), h, n, man, p, k)[:2], s0, fl0, hold, jnp.int32(3))
    bnd = comp(lambda a, c, fl, h: boundary(a, c, fl, (), (), h)[:3], s0, s0, fl0, hold)
    blocked = {key: inner[key] + bnd[key] / K for key in ("flops", "bytes", "fusions")}
    return {"dtype": dtype, "K": K, "per_step": per_step, "inner": inner, "boundary": bnd, "blocked": blocked}


_ARITH = {
    "add",
    "sub",
    "mul",
    "div",
    "neg",
    "max",
    "min",
    "sqrt",
    "abs",
    "sign",
    "sin",
    "cos",
    "exp",
    "log",
    "select_n",
    "integer_pow",
    "pow",
    "atan2",
    "rsqrt",
}


def written_flops(f, s0, fl0, p, k):
    """Arithmetic element operations on batched values in the transformed step (what the
    single-vehicle code asks for, before XLA fuses, duplicates or simplifies)."""
    import jax
    import jax.numpy as jnp

    jp = jax.make_jaxpr(lambda s, fl, n: f(s, fl, n, p, k)[:2])(s0, fl0, jnp.int32(3))
    c = collections.Counter()
    B = s0.x.shape[-1]

    def walk(j):
        for e in j.eqns:
            if e.primitive.name in _ARITH and any(getattr(v.aval, "shape", ()) == (B,) for v in e.outvars):
                c[e.primitive.name] += 1
            if e.primitive.name == "cond":
                walk(e.params["branches"][0].jaxpr)

    walk(jp.jaxpr)
    return int(sum(c.values()))


def run(cfg):
    B = cfg.get("cost_batch", 4096)
    res = {
        "matmul_f32_flops": matmul_flops(cfg.get("matmul_n", 2048)),
        "elementwise_f32_flops": elementwise_flops(),
        "copy_bytes_per_s": copy_bandwidth(cfg.get("copy_mb", 256)),
        "costs": [step_cost(B, layout="soa", min_fanout=2)],
        "block_costs": [block_cost(B)] if cfg.get("block_costs", True) else [],
    }
    if cfg.get("cost_variants", True):
        res["costs"] += [
            step_cost(B, layout="soa", min_fanout=2, dup_cost=0),
            step_cost(B, layout="soa", min_fanout=0),
            step_cost(B, layout="vmap"),
            step_cost(B, dtype="float64", layout="soa", min_fanout=2),
        ]
        if cfg.get("block_costs", True):
            res["block_costs"].append(block_cost(B, dtype="float64"))
    return res


def table(res):
    t1 = md_table(
        ["quantity", "value"],
        [
            ("float32 matmul (jnp.dot 2048^2, both cores) [FLOP/s]", res["matmul_f32_flops"]),
            ("float32 fused element-wise (XLA, 1M-element polynomial) [FLOP/s]", res["elementwise_f32_flops"]),
            ("memory bandwidth (NumPy copy, read+write) [B/s]", res["copy_bytes_per_s"]),
        ],
    )
    rows = [
        (
            c["layout"],
            f"{c['min_fanout']} / {c.get('dup_cost', 64)}" if c["layout"] == "soa" else "–",
            c["dtype"],
            c.get("written_flops_per_vehicle_step"),
            c["flops_per_vehicle_step"],
            c["bytes_per_vehicle_step"],
            c["transcendentals_per_vehicle_step"],
            c["fusions"],
            c["transposes"],
        )
        for c in res["costs"]
    ]
    t2 = md_table(
        [
            "layout",
            "barriers: min_fanout / dup_cost",
            "dtype",
            "written FLOP",
            "compiled FLOP",
            "bytes",
            "transcendentals",
            "fusions",
            "transposes",
        ],
        rows,
    )
    out = (
        t1
        + "\n\nXLA cost analysis of one batched RK4 step (position mode, exact feed-forward), per vehicle-step:\n\n"
        + t2
    )
    bcs = res.get("block_costs") or []
    if bcs:
        rows = []
        for bc in bcs:
            for name, label in (
                ("per_step", "step with checks and freeze (check_every = 1)"),
                ("inner", "step without them (inside a block)"),
                ("boundary", "block boundary (checks, freeze)"),
                ("blocked", f"vehicle-step with blocks of K = {bc['K']}: inner + boundary / K"),
            ):
                c = bc[name]
                rows.append((bc["dtype"], label, c["flops"], c["bytes"], c["fusions"]))
        out += (
            "\n\nChecks per block (`_rollout._pieces`, struct-of-arrays, B = 4096), XLA cost analysis per vehicle:\n\n"
            + md_table(["dtype", "piece", "compiled FLOP", "bytes", "fusions"], rows)
        )
    return out
