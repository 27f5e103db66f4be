"""Cost of the gradient of a rollout loss with respect to the four gains.

Loss: mean over the batch of |x(T) - x_d(T)|^2 + |v(T) - x_d'(T)|^2 after ``steps`` RK4 steps
(position mode, exact feed-forward, float32), the rollout being the library's ``rollout``
(``make_step`` batched struct-of-arrays, its default checks per block).  Modes, each in its own process
(peak RSS from ``resource.getrusage``):

* ``forward``: the loss alone;
* ``jvp``: forward mode, ``jax.jacfwd`` (4 tangents carried with the state, no stored trajectory);
* ``grad_ckpt``: reverse mode, ``jax.grad`` with ``jax.checkpoint`` on each step (stores the
  carry per step, recomputes the step on the way back).
"""

from __future__ import annotations

import resource
import time

from ._common import md_table, run_child, timeit


def _setup(batch, steps, dtype="float32"):
    """The loss of a ``steps``-step rollout (the library's ``rollout``, struct-of-arrays, its
    default checks per block) as a function of the 4 gains."""
    import jax.numpy as jnp

    import geoquad_jax as gq
    from geoquad_jax._rollout import Batch, final_summary
    from geoquad_jax._soa import DEFAULT_DUP_COST, REVERSE_DUP_COST

    from ._common import random_states
    from ._variants import maneuver

    dt_ = jnp.dtype(dtype)
    p = gq.QuadParams.paper(dt_)
    s0 = random_states(batch, dt_, seed=0, spread=0.5)
    man = maneuver("position")
    T = steps * 1e-3
    xdT = jnp.stack([jnp.cos(T), jnp.sin(T), -1.0]).astype(dt_)[:, None]
    vdT = jnp.stack([-jnp.sin(T), jnp.cos(T), 0.0]).astype(dt_)[:, None]

    def rollout(theta, ckpt):
        k = gq.Gains(kx=theta[0], kv=theta[1], kR=theta[2], kOmega=theta[3])
        # the reverse pass (checkpointed per step) prefers every shared value stored
        batch_ = Batch(layout="soa", dup_cost=REVERSE_DUP_COST if ckpt else DEFAULT_DUP_COST)
        fin = gq.rollout(man, s0, p, k, final_summary(), dt=1e-3, n_steps=steps, remat=ckpt, batch=batch_)
        sN = fin.state
        return jnp.mean(jnp.sum((sN.x - xdT) ** 2, 0) + jnp.sum((sN.v - vdT) ** 2, 0))

    theta = jnp.asarray([16 * 4.34, 5.6 * 4.34, 8.81, 2.54], dt_)
    return rollout, theta


def measure(mode, batch=256, steps=1000, repeats=3):
    import jax

    from geoquad_jax._parallel import COMPILER_OPTIONS

    rollout, theta = _setup(batch, steps)
    if mode == "forward":
        f = jax.jit(lambda th: rollout(th, False), compiler_options=COMPILER_OPTIONS)
    elif mode == "jvp":
        f = jax.jit(jax.jacfwd(lambda th: rollout(th, False)), compiler_options=COMPILER_OPTIONS)
    elif mode == "grad_ckpt":
        f = jax.jit(jax.grad(lambda th: rollout(th, True)), compiler_options=COMPILER_OPTIONS)
    elif mode == "grad":
        f = jax.jit(jax.grad(lambda th: rollout(th, False)), compiler_options=COMPILER_OPTIONS)
    else:
        raise ValueError(mode)
    t0 = time.perf_counter()
    c = f.lower(theta).compile()
    t_compile = time.perf_counter() - t0
    val = c(theta)
    jax.block_until_ready(val)
    import numpy as np

    finite = bool(np.all(np.isfinite(np.asarray(val))))
    t = timeit(lambda: c(theta), repeats=repeats, warmup=0)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MiB (Linux: KiB)
    return {
        "mode": mode,
        "batch": batch,
        "steps": steps,
        "time_s": t,
        "compile_s": t_compile,
        "peak_rss_mib": rss,
        "finite": finite,
        "value": np.asarray(val).tolist(),
    }


def child(args):
    import json

    return measure(**json.loads(args[0]))


def run(cfg):
    import json

    rows = []
    for mode in cfg.get("grad_modes", ["forward", "jvp", "grad_ckpt"]):
        kw = {
            "mode": mode,
            "batch": cfg.get("grad_batch", 256),
            "steps": cfg.get("grad_steps", 1000),
            "repeats": cfg.get("grad_repeats", 2),
        }
        try:
            rows.append(run_child(["_child", "gradient", json.dumps(kw)], timeout=cfg.get("grad_timeout", 300)))
        except Exception as err:  # noqa: BLE001 - a failed/slow mode is reported, not fatal
            rows.append({"mode": mode, "error": str(err)[-300:], **kw})
    fwd = next((r for r in rows if r["mode"] == "forward" and "time_s" in r), None)
    for r in rows:
        if fwd and "time_s" in r:
            r["ratio_to_forward"] = r["time_s"] / fwd["time_s"]
    return {"rows": rows}


def table(res):
    rows = [
        (
            r["mode"],
            r["batch"],
            r["steps"],
            r.get("time_s"),
            r.get("ratio_to_forward"),
            r.get("compile_s"),
            r.get("peak_rss_mib"),
            ("yes" if r.get("finite") else "NO") if "finite" in r else r.get("error", "")[:80],
        )
        for r in res["rows"]
    ]
    return md_table(
        ["mode", "batch", "steps", "time [s]", "x forward", "compile [s]", "peak RSS [MiB]", "finite"], rows
    )
