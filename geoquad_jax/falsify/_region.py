"""Regions of initial conditions and the falsifier's configuration (see the package docstring)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..basin._study import BasinConfig

REGION_KINDS = ("prop1", "prop3", "prop4", "prop6", "prop7", "box")
_REGION_MODE = {"prop1": "attitude", "prop3": "position", "prop4": "position", "prop6": "velocity", "prop7": "velocity"}


def region_mode(kind: str) -> str | None:
    """The flight mode a certified region belongs to (None for "box")."""
    return _REGION_MODE.get(kind)


def _ball_check(name, c, r):
    c = tuple(float(t) for t in np.asarray(c, float).reshape(3))
    r = float(r)
    if not (all(math.isfinite(t) for t in c) and math.isfinite(r) and r >= 0):
        raise ValueError(f"{name}: center must be 3 finite numbers and radius finite >= 0")
    return c, r


@dataclass(frozen=True)
class Region:
    """A region of initial conditions (see the module docstring).

    kind: one of :data:`REGION_KINDS`.  Certified: ``psi_margin`` (absolute, Psi <= top -
    psi_margin) and ``omega_margin`` (relative, on the bound on ||e_Omega(0)||^2) keep the strict
    inequalities strict.  Box: ``angle_min``, ``angle_max`` [rad] in [0, pi], ``axis`` (None: any),
    ``omega_max`` [rad/s].  All kinds: x(0), v(0) in the balls (center, radius)."""

    kind: str = "box"
    psi_margin: float = 1e-4
    omega_margin: float = 1e-3
    angle_min: float = 0.0
    angle_max: float = math.pi
    axis: tuple | None = None
    omega_max: float = 20.0
    x_center: tuple = (0.0, 0.0, 0.0)
    x_radius: float = 0.0
    v_center: tuple = (0.0, 0.0, 0.0)
    v_radius: float = 0.0

    def __post_init__(self):
        if self.kind not in REGION_KINDS:
            raise ValueError(f"region kind must be one of {REGION_KINDS}, got {self.kind!r}")
        for name in ("psi_margin", "omega_margin", "angle_min", "angle_max", "omega_max"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
            object.__setattr__(self, name, v)
        if not self.psi_margin < 1.0 or not self.omega_margin < 1.0:
            raise ValueError("psi_margin and omega_margin must be < 1")
        if not self.angle_min <= self.angle_max <= math.pi:
            raise ValueError(f"need 0 <= angle_min <= angle_max <= pi, got [{self.angle_min}, {self.angle_max}]")
        if self.axis is not None:
            a = np.asarray(self.axis, float).reshape(3)
            n = float(np.linalg.norm(a))
            if not (math.isfinite(n) and n > 0):
                raise ValueError(f"axis must be a nonzero 3-vector, got {self.axis!r}")
            object.__setattr__(self, "axis", tuple(float(t) for t in a / n))
        xc, xr = _ball_check("x", self.x_center, self.x_radius)
        vc, vr = _ball_check("v", self.v_center, self.v_radius)
        object.__setattr__(self, "x_center", xc)
        object.__setattr__(self, "x_radius", xr)
        object.__setattr__(self, "v_center", vc)
        object.__setattr__(self, "v_radius", vr)

    @property
    def certified(self) -> bool:
        return self.kind != "box"

    def psi_range(self, psi1: float) -> tuple[float, float, float]:
        """(Psi_lo, Psi_hi, top) of a certified region: Psi in [lo, hi], e_Omega bound uses top."""
        top = psi1 if self.kind in ("prop3", "prop6") else 2.0
        lo = 1.0 if self.kind in ("prop4", "prop7") else 0.0
        return lo, top - self.psi_margin, top

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True, eq=False)
class FalsifyConfig:
    """What the falsifier searches.  mode, command (None: the study's default), params, gains
    (None: the paper's), t_final, dt, integrator, motor_limit, psi1 and the tolerances /
    thresholds are those of a basin study (``basin_config()`` builds it); region: a
    :class:`Region`; n_starts: starts searched at once; iterations; lr: Adam step (in the
    scaled coordinates: rad for rotations, ``omega_scale`` rad/s for angular velocities, m,
    m/s); tail: fraction of the horizon the score averages; w_div, beta: the soft divergence
    term; seed; dtype "float32" | "float64"."""

    mode: str = "attitude"
    region: Region = field(default_factory=lambda: Region("prop1"))
    command: Any = None
    params: Any = None
    gains: Any = None
    t_final: float = 4.0
    dt: float = 2e-3
    integrator: str = "rk4"
    motor_limit: float | None = None
    psi1: float = 0.9
    n_starts: int = 32
    iterations: int = 50
    lr: float = 0.05
    omega_scale: float = 5.0
    tail: float = 0.25
    w_div: float = 1.0
    beta: float = 4.0
    seed: int = 0
    dtype: str = "float32"
    tolerances: dict = field(default_factory=dict)  # psi_tol, omega_tol, x_tol, v_tol, omega_div, x_div, v_div
    plant: Any = None  # a PlantSpec (or its dict): the vehicle flown (every start: sample 0's plant)

    def __post_init__(self):
        if self.region.certified and region_mode(self.region.kind) != self.mode:
            raise ValueError(
                f"region {self.region.kind!r} belongs to {region_mode(self.region.kind)} mode, not {self.mode!r}"
            )
        for name in ("n_starts", "iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (1 if name == "n_starts" else 0):
                raise ValueError(f"{name} must be an integer >= {1 if name == 'n_starts' else 0}, got {v!r}")
        for name in ("lr", "omega_scale", "beta"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not 0.0 < float(self.tail) <= 1.0:
            raise ValueError(f"tail must be in (0, 1], got {self.tail}")
        if not (math.isfinite(float(self.w_div)) and self.w_div >= 0):
            raise ValueError(f"w_div must be finite and >= 0, got {self.w_div}")
        object.__setattr__(self, "_basin", self.basin_config())
        big = float(np.finfo(self.basin.jnp_dtype).max)
        for name in ("omega_max", "x_center", "x_radius", "v_center", "v_radius"):
            v = getattr(self.region, name)
            if np.any(np.abs(np.asarray(v, np.float64)) > big):  # the starts would be inf in the rollout
                raise ValueError(
                    f"region {name} = {v} overflows {self.dtype} (largest {big:.3g}): give a smaller bound, or float64"
                )

    def basin_config(self, n_samples: int = 1) -> BasinConfig:
        """The basin study whose summary and classifier the falsifier uses."""
        return BasinConfig(
            mode=self.mode,
            n_samples=n_samples,
            t_final=self.t_final,
            dt=self.dt,
            integrator=self.integrator,
            motor_limit=self.motor_limit,
            psi1=self.psi1,
            params=self.params,
            gains=self.gains,
            command=self.command,
            dtype=self.dtype,
            omega_max=0.0,
            plant=self.plant,
            **self.tolerances,
        )

    @property
    def basin(self) -> BasinConfig:
        return self._basin

    def to_dict(self) -> dict:
        b = self.basin.to_dict()
        d = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("region", "command", "params", "gains", "plant")
        }
        if "plant" in b:  # a plant apart from the model (absent: the model, as before plants)
            d["plant"] = b["plant"]
        d["region"] = self.region.to_dict()
        d["command"], d["params"], d["gains"] = b["command"], b["params"], b["gains"]
        d["command_fingerprint"] = b["command_fingerprint"]  # geoquad_jax.command_fingerprint, the study's dtype
        d["basin_tolerances"] = {
            k: b[k] for k in ("psi_tol", "omega_tol", "x_tol", "v_tol", "omega_div", "x_div", "v_div")
        }
        return d
