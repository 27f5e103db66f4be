"""The plant apart from the controller: model mismatch, rotor dynamics, prioritized mixing,
constant disturbances, a seeded gust process and sensor noise.  Every part is optional;
without a :class:`Plant` (``params`` a QuadParams) a rollout is exactly today's.

A :class:`Plant` travels where the controller's :class:`~geoquad_jax.QuadParams` do (the
``params`` argument of ``simulate``, ``simulate_batch``, ``rollout`` and the step of
``make_step``), so it is batched like params (``params_batched``: every leaf with the batch
last) and needs no new argument anywhere.  The closed loop of one stage (``_step.py``):

    measured state  s_m = s (+ sensor noise of step n)
    controller      (f, M) = control(s_m, t; nominal params)             eqs. (15)-(23), (38)-(42)
    mixer           f_cmd = eq. (1) inverted with the NOMINAL d, c_tf, within the rotor limits
                    ("clip" or "prioritized", ``_dynamics.rotor_commands``)
    rotors          f_i = f_cmd (instantaneous) or the state State.rotor with
                    f_i' = (f_cmd_i - f_i) / tau (a first-order lag)
    wrench          (f, M)_applied = eq. (1) with the ACTUAL d, c_tf
    dynamics        eqs. (2)-(5) with the actual m, J, g, plus the disturbance force
                    (constant + gust, inertial frame) and moment (constant, body frame)

Random parts (gusts, sensor noise) are functions of a per-vehicle 32-bit seed and of time
(gust) or the step index (noise) only, through a counter-based integer hash: no random state
is carried, so a sample's noise does not depend on the batch size, the chunking, the device
count or the layout (element-wise integer arithmetic, which the struct-of-arrays batching
handles).  :func:`sample_seed` gives sample ``i`` of a study its seed from the study's seed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _so3
from ._dynamics import MIXERS, dynamics, rotor_commands, saturate_wrench, wrench_from_thrusts
from ._types import QuadParams, State, _pytree

__all__ = [
    "Plant",
    "GUST_MODES",
    "hash32",
    "sample_seed",
    "standard_normal",
    "gust_force",
    "measured_state",
    "plant_wrench",
    "plant_dynamics",
    "initial_rotors",
    "nominal_params",
    "cast_params",
    "actual_params",
    "PlantSpec",
]

Array = Any

#: number of random Fourier modes per axis of the gust process (:func:`gust_force`)
GUST_MODES = 16
#: quantile at which the Lorentzian spectrum of the gust frequencies is truncated
_GUST_Q = 0.98


@_pytree(meta=("mixer",))
class Plant:
    """The vehicle flown, apart from the controller's model (every field but ``nominal``
    optional; None: that effect is off).

    nominal: QuadParams, the controller's model (what ``params`` is without a Plant);
    actual: QuadParams of the vehicle flown (m, J, d, c_tf, g; None: = nominal);
    tau: () rotor time constant [s] of the lag f_i' = (f_cmd_i - f_i) / tau (None:
      instantaneous rotors); the rotor thrusts are then ``State.rotor``;
    f_min: () lower rotor limit [N] (None: 0; the upper one is the rollout's motor_limit);
    force: (3,) constant disturbance force, inertial frame (e3 down) [N];
    moment: (3,) constant disturbance moment, body frame [N m];
    gust: (3,) standard deviation per inertial axis of the gust force [N] and
    gust_time: () its correlation time [s] (:func:`gust_force`; needs ``seed``);
    noise: (4,) standard deviations of the sensor noise on the state the controller sees:
      position [m], velocity [m/s], attitude [rad] (a rotation vector), angular velocity
      [rad/s], per component, drawn anew at every step (:func:`measured_state`; needs ``seed``);
    seed: () uint32, the vehicle's seed of its gusts and noise (:func:`sample_seed`);
    mixer: "clip" (each rotor thrust clipped, today's) or "prioritized" (static).
    """

    nominal: QuadParams
    actual: QuadParams = None
    tau: Array = None
    f_min: Array = None
    force: Array = None
    moment: Array = None
    gust: Array = None
    gust_time: Array = None
    noise: Array = None
    seed: Array = None
    mixer: str = "clip"

    def __post_init__(self):
        if self.mixer not in MIXERS:
            raise ValueError(f"Plant.mixer must be one of {MIXERS}, got {self.mixer!r}")

    def astype(self, dtype):
        """Every floating leaf as ``dtype``; the seed stays uint32."""
        cast = lambda t: None if t is None else jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
        kw = {f: cast(getattr(self, f)) for f in _FLOAT_FIELDS}
        seed = None if self.seed is None else jnp.asarray(self.seed, jnp.uint32)
        return Plant(**kw, seed=seed, mixer=self.mixer)


_FLOAT_FIELDS = ("nominal", "actual", "tau", "f_min", "force", "moment", "gust", "gust_time", "noise")


def cast_params(p, dtype):
    """``params`` (a QuadParams or a Plant) with every floating leaf as ``dtype`` (a Plant's
    seed stays uint32)."""
    if isinstance(p, Plant):
        return p.astype(dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), p)


def nominal_params(p):
    """The controller's QuadParams of ``params`` (a QuadParams or a Plant)."""
    return p.nominal if isinstance(p, Plant) else p


def actual_params(p):
    """The QuadParams of the vehicle flown (a QuadParams is both)."""
    if isinstance(p, Plant):
        return p.nominal if p.actual is None else p.actual
    return p


# --------------------------------------------------------------------------------------
# counter-based random numbers (element-wise uint32 arithmetic)


def _u32(x):
    return jnp.asarray(x, jnp.uint32)


def hash32(x):
    """A 32-bit integer hash (the "lowbias32" mixer: xor-shift-multiply, full avalanche),
    element-wise on uint32."""
    x = _u32(x)
    x = x ^ (x >> _u32(16))
    x = x * _u32(0x7FEB352D)
    x = x ^ (x >> _u32(15))
    x = x * _u32(0x846CA68B)
    return x ^ (x >> _u32(16))


def _mix(seed, *words):
    """hash of (seed, word_1, word_2, ...): h <- hash(h ^ hash(word)) for each word."""
    h = hash32(seed)
    for w in words:
        h = hash32(h ^ hash32(_u32(w) + _u32(0x9E3779B9)))
    return h


def sample_seed(seed, index):
    """The seed of sample ``index`` (int, or an int array: element-wise) of a study seeded
    ``seed``: depends on these two numbers only (not on the chunk, batch or device)."""
    return _mix(_u32(seed), jnp.asarray(index).astype(jnp.uint32))


def _uniform(h, dtype):
    """uint32 -> a float in (0, 1) (24 bits, centred in its cell)."""
    return ((h >> _u32(8)).astype(dtype) + 0.5) * (2.0**-24)


def standard_normal(seed, *words, dtype=jnp.float64):
    """A standard normal number from (seed, words) by the inverse error function."""
    u = _uniform(_mix(seed, *words), dtype)
    return math.sqrt(2.0) * jax.scipy.special.erfinv(2.0 * u - 1.0)


_STREAM_GUST, _STREAM_NOISE = 1, 2


def gust_force(pl: Plant, t):
    """The gust force (3,) [N] at time ``t``, inertial frame: per axis j,

        F_j(t) = gust_j sqrt(2 / K) sum_k cos(omega_jk t + phi_jk),  K = GUST_MODES,

    with phases phi_jk uniform on [0, 2 pi) and frequencies omega_jk = u_jk / gust_time, u_jk
    standard Cauchy (truncated at the 98 % quantile, |u| < 31.8), all drawn from the
    vehicle's seed.  Over the draws this is a stationary process of variance gust_j^2 (slightly
    less, for the truncation) and autocorrelation exp(-|s| / gust_time): the spectrum of an
    Ornstein-Uhlenbeck (first-order filtered white noise, Dryden-like) gust, by random Fourier
    features.  A smooth function of t, differentiable in gust and gust_time."""
    dtype = jnp.result_type(t)
    j = jnp.arange(3, dtype=jnp.uint32)[:, None]
    k = jnp.arange(GUST_MODES, dtype=jnp.uint32)[None, :]
    h1 = _mix(pl.seed, _STREAM_GUST, j * _u32(GUST_MODES) + k, 0)
    h2 = _mix(pl.seed, _STREAM_GUST, j * _u32(GUST_MODES) + k, 1)
    u = jnp.tan(math.pi * _GUST_Q * (_uniform(h1, dtype) - 0.5))
    phi = 2.0 * math.pi * _uniform(h2, dtype)
    omega = u / pl.gust_time
    return pl.gust * math.sqrt(2.0 / GUST_MODES) * jnp.sum(jnp.cos(omega * t + phi), axis=1)


def measured_state(s: State, pl: Plant, n):
    """The state the controller sees at step ``n`` (the same at every stage of the step):
    x + sx z, v + sv z, R exp(hat(sR z)), Omega + sO z with (sx, sv, sR, sO) = noise and z
    independent standard normal components drawn from (seed, n, component)."""
    if pl.noise is None:
        return s
    dt = s.x.dtype
    n = jnp.asarray(n).astype(jnp.uint32)
    z = standard_normal(pl.seed, _STREAM_NOISE, n, jnp.arange(12, dtype=jnp.uint32), dtype=dt)
    sx, sv, sR, sO = pl.noise[0], pl.noise[1], pl.noise[2], pl.noise[3]
    R = _so3.mm(s.R, _so3.exp(sR * z[6:9]))
    return s.replace(x=s.x + sx * z[0:3], v=s.v + sv * z[3:6], R=R, omega=s.omega + sO * z[9:12])


def plant_wrench(out, s: State, pl: Plant, motor_limit):
    """The wrench the plant applies under the controller's output ``out`` (its f, M: the
    commanded wrench): ``(f, M, saturated, f_cmd)``.  The mixer inverts eq. (1) with the
    NOMINAL d, c_tf within the rotor limits (``_dynamics.rotor_commands``: "clip" or
    "prioritized"), giving the rotor commands ``f_cmd`` (4,); the rotors are those commands
    (instantaneous) or ``State.rotor`` (the lag); eq. (1) with the ACTUAL d, c_tf gives (f, M).
    With no rotor-level part (no mismatch, lag or limit) it is ``out``'s wrench itself and
    ``f_cmd`` None; with only today's per-rotor clip, ``saturate_wrench`` as without a Plant."""
    act = actual_params(pl)
    if pl.actual is None and pl.tau is None and pl.f_min is None:
        if motor_limit is None:
            return out.f, out.M, jnp.asarray(False), None
        if pl.mixer == "clip":
            f, M, sat = saturate_wrench(out.f, out.M, pl.nominal, motor_limit)
            return f, M, sat, ()  # (rotor commands not needed without a lag)
    f_cmd, sat = rotor_commands(out.f, out.M, pl.nominal, motor_limit, pl.f_min, pl.mixer)
    f, M = wrench_from_thrusts(f_cmd if pl.tau is None else s.rotor, act)
    return f, M, sat, f_cmd


def plant_dynamics(s: State, t, f, M, f_cmd, pl: Plant):
    """The StateDot of the plant under the applied wrench (f, M) (:func:`plant_wrench`):
    eqs. (2)-(5) with the actual m, J, g and the disturbances (force: constant + gust,
    inertial frame; moment: constant, body frame), and with rotor dynamics the lag
    f_i' = (f_cmd_i - f_i) / tau of ``State.rotor``."""
    force = pl.force
    if pl.gust is not None:
        g = gust_force(pl, t)
        force = g if force is None else force + g
    d = dynamics(s, f, M, actual_params(pl), force=force, moment=pl.moment)
    if pl.tau is not None:
        d = d.replace(rotor_dot=(f_cmd - s.rotor) / pl.tau)
    return d


def initial_rotors(s0: State, params, motor_limit=None) -> State:
    """``s0`` with ``rotor`` filled where a Plant has rotor dynamics and s0 has none: every
    rotor at the actual vehicle's hover thrust m g / 4, within the rotor limits (batch last
    or single vehicle).  Otherwise ``s0`` unchanged."""
    if not isinstance(params, Plant) or params.tau is None or s0.rotor is not None:
        return s0
    act = actual_params(params)
    fh = act.m * act.g / 4
    if params.f_min is not None:
        fh = jnp.maximum(fh, params.f_min)
    if motor_limit is not None:
        fh = jnp.minimum(fh, motor_limit)
    rotor = jnp.broadcast_to(jnp.asarray(fh, s0.x.dtype)[None], (4,) + tuple(np.shape(s0.x)[1:]))
    return s0.replace(rotor=rotor)


# --------------------------------------------------------------------------------------
# a study's plant: a host-side, JSON-able description that builds each sample's Plant

_SPEC_VECS = {"force": 3, "moment": 3, "gust": 3, "noise": 4}


@dataclasses.dataclass(frozen=True)
class PlantSpec:
    """The plant of a study (basin, falsifier, tuner), as numbers that a manifest records;
    :meth:`build` makes sample ``i``'s :class:`Plant` from the controller's params.

    mixer: "clip" | "prioritized";  tau: rotor time constant [s] (None: instantaneous);
    f_min: lower rotor limit [N] (None: 0);  mass_scale, inertia_scale: the actual m, J as
    multiples of the nominal ones; mass_spread, inertia_spread: per sample, each scale times
    a factor uniform on [1 - spread, 1 + spread] (drawn from ``seed`` and the sample index);
    force (3,) [N], moment (3,) [N m]: constant disturbances; gust (3,) [N] with gust_time
    [s]: the gust process of :func:`gust_force`; noise (4,): the sensor noise of
    :func:`measured_state`; seed: the study's plant seed (sample i's seed is
    :func:`sample_seed` (seed, i)).  The default is the trivial plant (= the model)."""

    mixer: str = "clip"
    tau: float | None = None
    f_min: float | None = None
    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    mass_spread: float = 0.0
    inertia_spread: float = 0.0
    force: tuple | None = None
    moment: tuple | None = None
    gust: tuple | None = None
    gust_time: float | None = None
    noise: tuple | None = None
    seed: int = 0

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        if self.mixer not in MIXERS:
            raise ValueError(f"plant mixer must be one of {MIXERS}, got {self.mixer!r}")
        for name, lo, strict in (("tau", 0, True), ("f_min", 0, False), ("gust_time", 0, True)):
            v = getattr(self, name)
            if v is not None:
                v = float(v)
                if not (math.isfinite(v) and (v > lo if strict else v >= lo)):
                    raise ValueError(f"plant {name} must be finite and {'>' if strict else '>='} {lo}, got {v}")
                set_(name, v)
        for name in ("mass_scale", "inertia_scale"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant {name} must be finite and > 0, got {v}")
            set_(name, v)
        for name in ("mass_spread", "inertia_spread"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"plant {name} must be in [0, 1), got {v}")
            set_(name, v)
        for name, n in _SPEC_VECS.items():
            v = getattr(self, name)
            if v is not None:
                v = tuple(float(a) for a in np.atleast_1d(np.asarray(v, np.float64)))
                if len(v) != n or not all(math.isfinite(a) for a in v):
                    raise ValueError(f"plant {name} must be {n} finite numbers, got {getattr(self, name)!r}")
                if name in ("gust", "noise") and min(v) < 0:
                    raise ValueError(f"plant {name} must be >= 0, got {v}")
                set_(name, v)
        if (self.gust is None) != (self.gust_time is None):
            raise ValueError("plant gust and gust_time go together (both or neither)")
        if isinstance(self.seed, bool) or not 0 <= int(self.seed) < 2**32:
            raise ValueError(f"plant seed must be an integer in [0, 2**32), got {self.seed!r}")
        set_("seed", int(self.seed))

    @property
    def trivial(self) -> bool:
        """Whether this is the model itself (then studies pass plain params: today's program)."""
        return self == PlantSpec(seed=self.seed)

    @property
    def mismatched(self) -> bool:
        return (self.mass_scale, self.inertia_scale, self.mass_spread, self.inertia_spread) != (1.0, 1.0, 0.0, 0.0)

    def to_dict(self) -> dict:
        return {
            f.name: (list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(self)
            for v in [getattr(self, f.name)]
        }

    @classmethod
    def from_dict(cls, d: dict) -> PlantSpec:
        return cls(**d)

    def describe(self) -> str:
        parts = [f"mixer {self.mixer}"]
        if self.tau is not None:
            parts.append(f"rotor lag tau = {self.tau:g} s")
        if self.f_min is not None:
            parts.append(f"f_min = {self.f_min:g} N")
        if self.mismatched:
            parts.append(
                f"actual m x {self.mass_scale:g} (+-{self.mass_spread:g}), J x {self.inertia_scale:g} "
                f"(+-{self.inertia_spread:g})"
            )
        for name in ("force", "moment", "gust", "noise"):
            if getattr(self, name) is not None:
                parts.append(f"{name} {list(getattr(self, name))}")
        if self.gust_time is not None:
            parts.append(f"gust time {self.gust_time:g} s")
        return ", ".join(parts)

    def build(self, nominal: QuadParams, index=0) -> Plant:
        """Sample ``index``'s Plant (one vehicle; traceable in ``index``, vmap it for a batch)
        around the controller's ``nominal`` params, in their dtype."""
        dt = jnp.result_type(nominal.m)
        seed = sample_seed(self.seed, index)
        arr = lambda v: None if v is None else jnp.asarray(v, dt)  # noqa: E731
        actual = None
        if self.mismatched:

            def factor(spread, stream):
                if spread == 0:
                    return 1.0
                return 1.0 + spread * (2.0 * _uniform(_mix(seed, 3, stream), dt) - 1.0)

            sm = self.mass_scale * factor(self.mass_spread, 0)
            sJ = self.inertia_scale * factor(self.inertia_spread, 1)
            actual = nominal.replace(m=nominal.m * sm, J=nominal.J * sJ)
        random = self.gust is not None or self.noise is not None
        return Plant(
            nominal=nominal,
            actual=actual,
            tau=arr(self.tau),
            f_min=arr(self.f_min),
            force=arr(self.force),
            moment=arr(self.moment),
            gust=arr(self.gust),
            gust_time=arr(self.gust_time),
            noise=arr(self.noise),
            seed=seed if random else None,
            mixer=self.mixer,
        )
