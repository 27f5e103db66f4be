"""Scenario batches for the gain tuner: hover recovery, circles, a figure-eight, Section 7.

A :class:`Group` is one maneuver *structure* with a batch of instances: the maneuver's
command ``params`` (its pytree leaves), the initial states and the vehicle parameters all
carry a leading batch axis of the same length, so one ``vmap`` runs the whole group.  A task
is a list of groups (different structures cannot share a vmap).

Circles and the figure-eight start at the origin, where x_d(0) = 0, with the vehicle at rest
and level: the tracking error comes from the initial velocity mismatch (x_d'(0) != 0) and the
turn.  (With exact feed-forward and a perfect model, a vehicle started exactly on the
reference, at the reference velocity and attitude, tracks with zero error: there would be
nothing to tune.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import geoquad_jax as gq
from geoquad_jax import certificates as cert

__all__ = [
    "Group",
    "hover_group",
    "circle_group",
    "figure8_group",
    "section7_group",
    "make_task",
    "TASKS",
    "group_B",
    "task_B",
]


@dataclass
class Group:
    """One batched scenario group: maneuver (leaves batched on axis 0), s0, params (batched)."""

    name: str
    maneuver: Any
    s0: Any
    params: Any
    t_final: float
    weight: float = 1.0
    labels: list = field(default_factory=list)
    B: float = 0.0  # eq. (25) bound over the group (max over instances), for certificates
    ev0: float = 0.0  # max ||e_v(0)|| over the group
    plant: Any = None  # a geoquad_jax.Plant per instance (batched on axis 0) the rollouts fly; None: params

    @property
    def size(self) -> int:
        return int(np.shape(self.s0.x)[0])


def _stack_states(states):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)


def _nominal(params=None, dtype=None):
    """The task's nominal vehicle: ``params`` (any QuadParams; default the paper's), cast to ``dtype``."""
    if params is None:
        return gq.QuadParams.paper(dtype)
    return params.astype(dtype if dtype is not None else jnp.result_type(float))


def _params_batch(n, robust: float, key, dtype=None, params=None):
    """n copies of the nominal QuadParams (``params``, default the paper's); with ``robust`` > 0,
    m and J drawn within +-robust (e.g. 0.2 for +-20%) around nominal: m times a factor and J
    scaled per body axis, J'_ii = s_i J_ii, J'_ij = sqrt(s_i s_j) J_ij (= diag(sqrt s) J diag(sqrt s),
    symmetric positive definite), s_i uniform in [1 - robust, 1 + robust]."""
    p = _nominal(params, dtype)
    P = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), p)
    if robust and robust > 0:
        k1, k2 = jax.random.split(key)
        sm = jax.random.uniform(k1, (n,), minval=1 - robust, maxval=1 + robust)
        sJ = jax.random.uniform(k2, (n, 3), minval=1 - robust, maxval=1 + robust)
        eye = jnp.eye(3, dtype=bool)
        J = jax.vmap(lambda s: p.J * jnp.where(eye, s[:, None], jnp.sqrt(s[:, None] * s[None, :])))(sJ)
        P = P.replace(m=P.m * sm.astype(P.m.dtype), J=J.astype(P.J.dtype))
    return P


def _circle_xd(t, prm):
    r, w = prm["r"], prm["w"]
    return r * jnp.stack([jnp.cos(w * t) - 1.0, jnp.sin(w * t), 0.0 * t])


def _figure8_xd(t, prm):
    a, w = prm["a"], prm["w"]
    return a * jnp.stack([jnp.sin(w * t), 0.5 * jnp.sin(2.0 * w * t), 0.0 * t])


def _b1_e1():
    return gq.Constant((1.0, 0.0, 0.0))


def hover_group(n=8, max_deg=175.0, seed=0, t_final=4.0, robust=0.0, weight=1.0, fixed_angles=None, params=None):
    """Hover at the origin, starting at rest with attitude errors exp(theta u), u uniform on S^2 and
    theta uniform in [0, max_deg] (or the given ``fixed_angles`` in degrees).  ``params``: the
    nominal vehicle (default the paper's)."""
    key = jax.random.PRNGKey(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    u = jax.random.normal(k1, (n, 3))
    u = u / jnp.linalg.norm(u, axis=1, keepdims=True)
    if fixed_angles is not None:
        th = jnp.deg2rad(jnp.asarray(fixed_angles, float))
        n = int(th.shape[0])
        u = u[:n] if u.shape[0] >= n else jnp.tile(u, (math.ceil(n / u.shape[0]), 1))[:n]
    else:
        th = jax.random.uniform(k2, (n,), minval=0.0, maxval=math.radians(max_deg))
    R0 = jax.vmap(lambda a, t: gq.so3.exp(a * t))(u, th)
    s0 = _stack_states([gq.State.hover(R=R0[i]) for i in range(n)])
    man = gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=(0.0, 0.0, 0.0), b1d=_b1_e1()))], name="hover")
    P = _params_batch(n, robust, k3, params=params)
    mg = float(np.max(np.asarray(P.m))) * (9.81 if params is None else float(np.asarray(params.g)))
    return Group(
        "hover",
        man,
        s0,
        P,
        t_final,
        weight,
        [f"hover {float(np.degrees(t)):.0f} deg" for t in th],
        B=1.01 * mg,
        ev0=0.0,
    )


def _param_group(name, xd_fn, prm, labels, t_final, robust, seed, weight, omega0=(0.0, 0.0, 0.0), params=None):
    n = len(labels)
    man = gq.Maneuver([gq.Segment(0.0, gq.PositionCommand(xd=xd_fn, b1d=_b1_e1(), params=prm))], name=name)
    s0 = _stack_states(
        [gq.State(x=jnp.zeros(3), v=jnp.zeros(3), R=jnp.eye(3), omega=jnp.asarray(omega0, float)) for _ in range(n)]
    )
    P = _params_batch(n, robust, jax.random.PRNGKey(seed + 17), params=params)
    g = Group(name, man, s0, P, t_final, weight, labels)
    try:
        g.B = 1.01 * group_B(g)
    except ValueError as err:  # e.g. a speed whose derivatives overflow the dtype
        raise ValueError(f"{name} {labels}: {err}; the speed is too large") from err
    g.ev0 = float(
        np.max(np.linalg.norm(np.asarray(jax.vmap(lambda p_: jax.jacfwd(lambda t: xd_fn(t, p_))(0.0))(prm)), axis=-1))
    )
    return g


def circle_group(
    speeds=(1.0, 2.0, 3.0),
    radius=1.0,
    t_final=10.0,
    robust=0.0,
    seed=0,
    weight=1.0,
    omega0=(0.0, 0.0, 0.0),
    params=None,
):
    """Horizontal circles of ``radius`` through the origin, x_d = r (cos wt - 1, sin wt, 0), w = speed / r.
    ``params``: the nominal vehicle (default the paper's)."""
    sp = jnp.asarray(speeds, float)
    prm = {"r": jnp.full(sp.shape, float(radius)), "w": sp / float(radius)}
    return _param_group(
        "circle",
        _circle_xd,
        prm,
        [f"circle r={radius:g} m, {float(s):g} m/s" for s in sp],
        t_final,
        robust,
        seed,
        weight,
        omega0,
        params,
    )


def figure8_group(speeds=(1.5,), amplitude=1.5, t_final=10.0, robust=0.0, seed=0, weight=1.0, params=None):
    """Figure-eight x_d = a (sin wt, sin(2wt)/2, 0); w = speed / a (the speed at the crossing is about
    sqrt(2) a w).  ``params``: the nominal vehicle (default the paper's)."""
    sp = jnp.asarray(speeds, float)
    prm = {"a": jnp.full(sp.shape, float(amplitude)), "w": sp / float(amplitude)}
    return _param_group(
        "figure8",
        _figure8_xd,
        prm,
        [f"figure-8 a={amplitude:g} m, w={float(s) / amplitude:.3g}" for s in sp],
        t_final,
        robust,
        seed,
        weight,
        params=params,
    )


def section7_group(weight=1.0, robust=0.0, seed=0, params=None):
    """The Section 7 five-mode maneuver (12 s), from rest at the origin.  ``params``: the nominal
    vehicle (default the paper's)."""
    man = gq.maneuvers.paper_section7()
    s0 = _stack_states([gq.State.hover()])
    P = _params_batch(1, robust, jax.random.PRNGKey(seed + 29), params=params)
    g = Group("section7", man, s0, P, 12.0, weight, ["section 7"])
    g.B = 1.01 * cert.required_B(man, _nominal(params), 12.0)
    g.ev0 = float(np.linalg.norm(np.asarray(man.commands[0].sample(0.0).vd)))  # from rest: ||v_d(0)||
    return g


def group_B(g: Group) -> float:
    """max over the group's instances of ||-m g e3 + m xd''|| (eq. 25) on [0, t_final]."""
    leaves, tdef = jax.tree_util.tree_flatten(g.maneuver)
    best = 0.0
    n = g.size
    for i in range(n):
        man_i = jax.tree_util.tree_unflatten(tdef, [leaf[i] for leaf in leaves])
        p_i = jax.tree_util.tree_map(lambda a: a[i], g.params)
        best = max(best, cert.required_B(man_i, p_i, g.t_final, dt=g.t_final / 200))
    return best


def with_plant(groups, spec, split: int = 0):
    """The groups with each instance flying its own Plant of ``spec`` (a PlantSpec) around
    the instance's params (the controller's model, which the certificates keep using):
    instance i of group j of split s is plant sample ``(s * 1000 + j) * 100000 + i``."""
    out = []
    for j, g in enumerate(groups):
        idx = jnp.arange(g.size) + (split * 1000 + j) * 100000
        pl = jax.vmap(spec.build)(g.params, idx)
        out.append(dataclasses.replace(g, plant=pl))
    return out


def task_B(groups) -> float:
    return max(g.B for g in groups)


#: the largest circle / figure-eight speed [m/s] a task accepts: a 1 m circle at 100 m/s turns
#: 0.25 rad per default step of 2.5 ms and asks 1000 g; above it nothing is a tracking task, and
#: far above it the reference's derivatives (v^4 / r^3) overflow the rollout
MAX_SPEED = 100.0


def make_task(
    task: str, speed=None, robust=0.0, seed=0, split="train", hover_n=8, t_final=None, max_deg=175.0, params=None
):
    """The groups of a named task.

    task: "hover" | "circle" | "figure8" | "section7" | "mixed" | "difftune".
    speed: for "circle"/"figure8": one speed or a list, each in (0, MAX_SPEED] m/s (default 1, 2,
      3 m/s for circles).  robust: in [0, 1).
    split: "train" or "val" (held-out: other attitude samples, speeds shifted by 0.25 m/s).
    max_deg: the largest initial attitude error of the hover recoveries.
    params: the nominal vehicle (a QuadParams; default the paper's, Section 7); ``robust``
    draws each instance's m and J around it.
    """
    kw = {"params": params}
    val = split == "val"
    s = seed + (1000 if val else 0)
    if not (isinstance(robust, (int, float, np.floating)) and 0.0 <= robust < 1.0):
        raise ValueError(f"robust must be a fraction in [0, 1), got {robust!r}")
    if speed is None:
        speeds = (1.0, 2.0, 3.0)
    else:
        speeds = tuple(np.atleast_1d(np.asarray(speed, float)).tolist())
        if not speeds or not all(0 < v <= MAX_SPEED for v in speeds):
            raise ValueError(f"speed must be in (0, {MAX_SPEED:g}] m/s, got {speed!r}")
    if val:
        speeds = tuple(v + 0.25 for v in speeds)
    tf = lambda d: d if t_final is None else t_final  # noqa: E731
    if task == "hover":
        return [hover_group(hover_n, max_deg=max_deg, seed=s, robust=robust, t_final=tf(4.0), **kw)]
    if task == "circle":
        return [circle_group(speeds, robust=robust, seed=s, t_final=tf(10.0), **kw)]
    if task == "figure8":
        return [figure8_group(speeds if speed is not None else (1.5,), robust=robust, seed=s, t_final=tf(10.0), **kw)]
    if task == "section7":
        return [section7_group(robust=robust, seed=s, **kw)]
    if task == "mixed":
        return [
            hover_group(hover_n, max_deg=max_deg, seed=s, robust=robust, t_final=tf(4.0), **kw),
            circle_group(speeds, robust=robust, seed=s, t_final=tf(10.0), **kw),
            figure8_group((1.5,) if not val else (1.75,), robust=robust, seed=s, t_final=tf(10.0), **kw),
        ]
    if task == "difftune":
        # DiffTune's quadrotor task: circles of radius 1 m at 1, 2, 3 m/s, 10 s, from rest at the
        # origin with Omega(0) = (0, 0, 0.001) as in their example; validation = the same circles.
        return [circle_group((1.0, 2.0, 3.0), robust=0.0, seed=s, t_final=tf(10.0), omega0=(0.0, 0.0, 1e-3), **kw)]
    raise ValueError(f"unknown task {task!r}; choose one of {TASKS}")


TASKS = ("hover", "circle", "figure8", "section7", "mixed", "difftune")
