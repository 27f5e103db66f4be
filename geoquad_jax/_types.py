"""Immutable pytrees: vehicle state, parameters, gains, reference samples, controller output.

All are frozen dataclasses registered with ``jax.tree_util.register_dataclass``: every
field is a data field (a leaf that ``vmap``/``grad`` see) unless listed as meta.
Shapes are for one vehicle; a batch adds leading axes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "State",
    "QuadParams",
    "Gains",
    "PositionRef",
    "VelocityRef",
    "AttitudeRef",
    "ControlOutput",
    "FLAG_THRUST_DEGENERATE",
    "FLAG_HEADING_DEGENERATE",
    "FLAG_ATTITUDE_THRUST_GUARD",
    "FLAG_NONFINITE",
    "FLAG_BAD_INITIAL_R",
    "FLAG_BAD_PARAMS",
    "FLAG_HEADING_NEAR_DEGENERATE",
    "FLAG_R_NOT_ROTATION",
    "FLAG_MOTOR_SATURATED",
    "FLAG_BAD_COMMAND",
    "FLAG_BAD_GAINS",
    "HEADING_WARN_SIN",
    "ROTATION_DRIFT_TOL",
    "FLAG_NAMES",
    "describe_flags",
]

Array = Any

# Per-sample flags (bit mask, int32) carried in ControlOutput.flags and Trajectory.flags.
FLAG_THRUST_DEGENERATE = 1  # eq. (24)/(43) violated: ||-kx ex - kv ev - m g e3 + m xdd|| ~ 0
FLAG_HEADING_DEGENERATE = 2  # b1d (nearly) parallel to b3c: Proj[b1d] of eq. (36)/(52) undefined
FLAG_ATTITUDE_THRUST_GUARD = 4  # eq. (16) violated: |e3 . R e3| below the guard of eq. (15)
FLAG_NONFINITE = 8  # a state or control value is not finite (the sample is frozen from then on)
FLAG_BAD_INITIAL_R = 16  # (batched input) initial R is not a rotation
FLAG_BAD_PARAMS = 32  # (batched input) m <= 0, g <= 0, J not SPD, d or c_tf zero, or a non-finite value
FLAG_HEADING_NEAR_DEGENERATE = 64  # sin(b3c, b1d) < HEADING_WARN_SIN: eq. (36) exact but Omega_c ~ 1/sin is large
FLAG_R_NOT_ROTATION = 128  # the integrated R left SO(3): ||R^T R - I|| above ROTATION_DRIFT_TOL
FLAG_MOTOR_SATURATED = 256  # a rotor thrust of eq. (1) was clipped to [0, motor_limit]
FLAG_BAD_COMMAND = 512  # the command is invalid there (R_d not a rotation, or a non-finite command value)
FLAG_BAD_GAINS = 1024  # (batched input) a gain is not finite and > 0
HEADING_WARN_SIN = 0.05
ROTATION_DRIFT_TOL = 1e-3
FLAG_NAMES = {
    FLAG_THRUST_DEGENERATE: "thrust direction degenerate (eq. 24/43)",
    FLAG_HEADING_DEGENERATE: "b1d parallel to b3c (eq. 36/52)",
    FLAG_ATTITUDE_THRUST_GUARD: "e3.Re3 below the eq. (15) guard (eq. 16)",
    FLAG_NONFINITE: "non-finite state or control",
    FLAG_BAD_INITIAL_R: "initial R not in SO(3)",
    FLAG_BAD_PARAMS: "bad params (m <= 0, g <= 0, J not SPD, d or c_tf zero, or a non-finite value)",
    FLAG_HEADING_NEAR_DEGENERATE: f"b1d within asin({HEADING_WARN_SIN}) of b3c: Omega_c ~ 1/sin large (eq. 36/52)",
    FLAG_R_NOT_ROTATION: f"R left SO(3) (||R^T R - I|| > {ROTATION_DRIFT_TOL:g})",
    FLAG_MOTOR_SATURATED: "a rotor thrust was clipped to [0, motor_limit] (eq. 1)",
    FLAG_BAD_COMMAND: "command invalid (R_d not a rotation, or a non-finite command value)",
    FLAG_BAD_GAINS: "a gain is not finite and > 0",
}


def describe_flags(flags: int) -> list[str]:
    """Names of the bits set in an integer flag mask."""
    flags = int(flags)
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


def _pytree(cls=None, *, meta=()):
    """Freeze a dataclass and register it as a pytree (all fields data unless in ``meta``)."""

    def wrap(c):
        c = dataclass(frozen=True)(c)
        names = [f.name for f in dataclasses.fields(c)]
        jax.tree_util.register_dataclass(
            c,
            data_fields=[n for n in names if n not in meta],
            meta_fields=[n for n in names if n in meta],
        )
        c.replace = lambda self, **kw: dataclasses.replace(self, **kw)
        return c

    return wrap if cls is None else wrap(cls)


def _f(x, dtype=None):
    return jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


@_pytree
class State:
    """Vehicle state on SE(3) x R^6 (Section 2).

    x: (3,) position in the inertial frame (e3 points down);  v: (3,) inertial velocity;
    R: (3, 3) rotation body -> inertial;  omega: (3,) body angular velocity Omega;
    rotor: None (rotors respond instantly: today's plant), or (4,) the rotor thrusts
    f_1..f_4 of eq. (1) [N] when a :class:`~geoquad_jax.Plant` has rotor dynamics (a
    first-order lag; ``rollout`` fills it with the hover thrust where it is None).
    """

    x: Array
    v: Array
    R: Array
    omega: Array
    rotor: Array = None

    @classmethod
    def hover(cls, x=(0.0, 0.0, 0.0), R=None, dtype=None):
        """At rest at ``x`` with attitude ``R`` (identity by default)."""
        R = jnp.eye(3) if R is None else R
        return cls(x=_f(x, dtype), v=_f(jnp.zeros(3), dtype), R=_f(R, dtype), omega=_f(jnp.zeros(3), dtype))

    def astype(self, dtype):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)


# --------------------------------------------------------------------------------------
# Vehicle presets: the numbers in one place (QuadParams.preset / Gains.preset build pytrees
# from them; geoquad_jax.vehicles builds host copies without touching a JAX backend).

#: the paper's inertia (Section 7), the reference of the gain scaling rule of Gains.for_vehicle
_PAPER_J = np.diag([0.0820, 0.0845, 0.1377])


def x_frame_inertia(J) -> np.ndarray:
    """An 'x'-frame vehicle's inertia (3, 3), given in its own body axes (b1 between two
    arms, b3 down), expressed in the axes in which the '+' mixer of eq. (1) describes it: the
    body frame turned 45 degrees about b3, so that b1 points along a rotor arm.

    With that turn every rotor lies on a body axis at the arm length, so an 'x' vehicle IS the
    '+' vehicle of eq. (1) with ``d`` = its arm length (centre-to-rotor distance) and this
    J; nothing else changes (rotor limits are per rotor).  The new b1 (the heading that b1d
    commands) is 45 degrees from the airframe's nose: b1' = (e1 - e2)/sqrt(2),
    b2' = (e1 + e2)/sqrt(2), b3' = e3 in the airframe's axes."""
    J = np.asarray(J, np.float64)
    s = 1.0 / np.sqrt(2.0)
    Q = np.array([[s, s, 0.0], [-s, s, 0.0], [0.0, 0.0, 1.0]])  # columns: b1', b2', b3'
    return Q.T @ J @ Q


# Foerster (2015), Crazyflie 2.0 inertia in its body axes (x forward, y left, z up) [kg m^2]
_CF_J_FLU = 1e-6 * np.array(
    [[16.571710, 0.830806, 0.718277], [0.830806, 16.655602, 1.800197], [0.718277, 1.800197, 29.261652]]
)
_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])  # (x, y, z up) -> (x, -y, z down): ours has e3 down

#: name -> (m [kg], J (3, 3) [kg m^2], d [m], c_tf [m]) in the axes of eq. (1); sources in
#: the QuadParams class methods of the same name
VEHICLE_VALUES = {
    "paper": (4.34, _PAPER_J, 0.315, 8.004e-3),
    "fdcl": (1.95, np.diag([0.02, 0.02, 0.04]), 0.23, 0.0135),
    "crazyflie": (0.027, x_frame_inertia(_FLU_TO_FRD @ _CF_J_FLU @ _FLU_TO_FRD), 0.046, 0.005964552),
}
G_DEFAULT = 9.81


def preset_gain_values(name: str, m: float, J) -> dict:
    """The preset gains of vehicle ``name`` for a vehicle of mass ``m`` and inertia ``J``
    (numbers; see :meth:`Gains.preset`): "paper": Section 7; "fdcl": the authors' lab
    gains (their ``uav_geometric_control``, ``cpp/uav.cfg``); anything else: the scaling
    rule of :meth:`Gains.for_vehicle`."""
    if name == "paper":
        return {"kx": 16.0 * m, "kv": 5.6 * m, "kR": 8.81, "kOmega": 2.54}
    if name == "fdcl":
        return {"kx": 16.0, "kv": 13.0, "kR": (1.6, 1.6, 0.6), "kOmega": (0.40, 0.40, 0.10)}
    s = float(np.trace(np.asarray(J, np.float64)) / np.trace(_PAPER_J))
    return {"kx": 16.0 * m, "kv": 5.6 * m, "kR": 8.81 * s, "kOmega": 2.54 * s}


@_pytree
class QuadParams:
    """Vehicle parameters (Section 2): m: mass [kg];  J: (3, 3) inertia [kg m^2];  d: arm
    length [m] (centre to rotor, the '+' mixer of eq. 1);  c_tf: torque/thrust coefficient
    c_{tau f} [m] of eq. (1);  g: gravity [m/s^2] (default 9.81).

    Presets (class methods, sources in each docstring): :meth:`paper` (Section 7),
    :meth:`fdcl` (the authors' lab vehicle), :meth:`crazyflie` (a Crazyflie 2.x);
    ``QuadParams.preset(name)``.  Their rotor limits and provenance: ``geoquad_jax.vehicles``.
    """

    m: Array
    J: Array
    d: Array
    c_tf: Array
    g: Array = G_DEFAULT

    @classmethod
    def preset(cls, name: str, dtype=None):
        """The preset vehicle ``name`` (one of ``VEHICLE_VALUES``: "paper", "fdcl", "crazyflie")."""
        if name not in VEHICLE_VALUES:
            raise ValueError(f"unknown vehicle preset {name!r}; choose one of {sorted(VEHICLE_VALUES)}")
        m, J, d, c = VEHICLE_VALUES[name]
        return cls(m=_f(m, dtype), J=_f(J, dtype), d=_f(d, dtype), c_tf=_f(c, dtype), g=_f(G_DEFAULT, dtype))

    @classmethod
    def paper(cls, dtype=None):
        """Section 7 of the paper: J = diag(0.0820, 0.0845, 0.1377) kg m^2, m = 4.34 kg,
        d = 0.315 m, c_tf = 8.004e-3 m, g = 9.81 m/s^2.  (The paper gives no rotor limit.)"""
        return cls.preset("paper", dtype)

    @classmethod
    def fdcl(cls, dtype=None):
        """The authors' lab quadrotor, as their own controller code configures it (FDCL, George
        Washington University; github.com/fdcl-gwu/uav_geometric_control, ``cpp/uav.cfg``:
        ``uav.m``, ``uav.J``, ``control.l``, ``control.c_tf``; the same numbers in their
        ``uav_simulator``): m = 1.95 kg, J = diag(0.02, 0.02, 0.04) kg m^2, arm d = 0.23 m,
        c_tf = 0.0135 m, g = 9.81; a '+' mixer, the matrix of eq. (1) in their code."""
        return cls.preset("fdcl", dtype)

    @classmethod
    def crazyflie(cls, dtype=None):
        """A Crazyflie 2.x (Bitcraze), from the identification of J. Foerster, "System
        Identification of the Crazyflie 2.0 Nano Quadrocopter", Bachelor thesis, ETH Zurich,
        IDSC, 2015: m = 0.027 kg, the full inertia tensor
        1e-6 [[16.571710, 0.830806, 0.718277], [0.830806, 16.655602, 1.800197],
        [0.718277, 1.800197, 29.261652]] kg m^2 (its body axes: x forward, y left, z up), rotor
        torque/thrust ratio c_tf = 0.005964552 m, arm (centre to rotor) 0.046 m (the constants
        the Crazyflie firmware uses).

        The Crazyflie is an 'x' frame, eq. (1) a '+' frame: here the body frame is turned 45
        degrees about b3 so that b1 points along the front-left arm (:func:`x_frame_inertia`),
        where every rotor lies on a body axis: then it IS the '+' vehicle of eq. (1) with
        d = 0.046 m, and J is the tensor above expressed in that frame (z down, e3 down as the
        paper's).  Rotors 1-4 of eq. (1) are the firmware's M4 (front left, CW), M1 (front
        right, CCW), M2 (back right, CW), M3 (back left, CCW), which gives the yaw signs of
        eq. (1) with c_tf > 0.  b1d commands the direction of the front-left arm."""
        return cls.preset("crazyflie", dtype)

    def astype(self, dtype):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)


@_pytree
class Gains:
    """Controller gains of eqs. (11), (19)-(20), (38)-(39).

    Each of kx, kv, kR, kOmega is a scalar or a length-3 array (a diagonal gain, applied
    component-wise to the error vector).  Presets: :meth:`paper`, :meth:`fdcl`,
    :meth:`for_vehicle` (the paper's closed-loop frequencies on any vehicle),
    ``Gains.preset(name)``.
    """

    kx: Array
    kv: Array
    kR: Array
    kOmega: Array

    @classmethod
    def paper(cls, p: QuadParams | None = None, mass_scaled: bool = True, dtype=None):
        """Section 7: kx = 16 m, kv = 5.6 m, kR = 8.81, kOmega = 2.54.

        ``m`` is the vehicle mass (the paper's reading: kx = 69.44, kv = 24.304 for
        m = 4.34).  ``mass_scaled=False`` gives kx = 16, kv = 5.6, as some later
        reproductions (e.g. DiffTune) use.
        """
        p = QuadParams.paper(dtype) if p is None else p
        s = p.m if mass_scaled else 1.0
        return cls(kx=_f(16.0 * s, dtype), kv=_f(5.6 * s, dtype), kR=_f(8.81, dtype), kOmega=_f(2.54, dtype))

    @classmethod
    def fdcl(cls, dtype=None):
        """The gains the authors' lab flies :meth:`QuadParams.fdcl` with
        (github.com/fdcl-gwu/uav_geometric_control, ``cpp/uav.cfg``): kx = 16, kv = 13 (not
        mass-scaled), kR = (1.6, 1.6, 0.6), kOmega = (0.40, 0.40, 0.10) per axis.  (Their code
        uses them with a decoupled-yaw attitude law; here they are the diagonal gains of the
        paper's eq. 20.)"""
        return cls._of(preset_gain_values("fdcl", 0.0, None), dtype)

    @classmethod
    def for_vehicle(cls, p: QuadParams, dtype=None):
        """Gains that give any vehicle the paper's closed-loop natural frequencies: kx = 16 m,
        kv = 5.6 m (translational kx/m, kv/m as in Section 7) and kR = 8.81 s, kOmega =
        2.54 s with s = tr(J) / tr(J_paper) (the attitude loop's kR/J, kOmega/J as for the
        paper's vehicle, exactly so for a J proportional to the paper's).  For the paper's
        vehicle these are :meth:`paper`.  ``p`` must be concrete (a preset constructor, not
        for traced params)."""
        return cls._of(preset_gain_values("scaled", float(np.asarray(p.m)), np.asarray(p.J)), dtype)

    @classmethod
    def preset(cls, name: str, p: QuadParams | None = None, dtype=None):
        """The preset gains of vehicle ``name``: "paper": :meth:`paper`; "fdcl": the authors'
        own (:meth:`fdcl`); "crazyflie": :meth:`for_vehicle` of :meth:`QuadParams.crazyflie`
        (no geometric-controller gains are published with its identification).  ``p``: the
        vehicle (default: the preset's)."""
        p = QuadParams.preset(name, dtype) if p is None else p
        return cls._of(preset_gain_values(name, float(np.asarray(p.m)), np.asarray(p.J)), dtype)

    @classmethod
    def _of(cls, vals: dict, dtype):
        return cls(**{n: _f(v, dtype) for n, v in vals.items()})

    def astype(self, dtype):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)


@_pytree
class PositionRef:
    """One sample of a position command (Section 5): x_d and its derivatives up to the
    4th (needed by the exact Omega_c_dot), and the heading b1d with two derivatives."""

    xd: Array
    xd_dot: Array
    xd_ddot: Array
    xd_dddot: Array
    xd_ddddot: Array
    b1d: Array
    b1d_dot: Array
    b1d_ddot: Array


@_pytree
class VelocityRef:
    """One sample of a velocity command (Section 6): v_d and derivatives to the 3rd; b1d."""

    vd: Array
    vd_dot: Array
    vd_ddot: Array
    vd_dddot: Array
    b1d: Array
    b1d_dot: Array
    b1d_ddot: Array


@_pytree
class AttitudeRef:
    """One sample of an attitude command (Section 4): R_d, Omega_d = (R_d^T dR_d/dt)^vee,
    its derivative, and (optional) the altitude command x3d with two derivatives for the
    thrust of eq. (15)."""

    Rd: Array
    Omegad: Array
    Omegad_dot: Array
    x3d: Array = 0.0
    x3d_dot: Array = 0.0
    x3d_ddot: Array = 0.0


@_pytree
class ControlOutput:
    """What a controller returns: the inputs (f, M) and its diagnostics.

    f: () thrust;  M: (3,) moment;  ex, ev: (3,) position/velocity errors (zeros where the
    mode does not define them; attitude mode reports the altitude error in ex[2], ev[2]);
    eR, eOmega: (3,) attitude errors (eqs. 8-9 / 21 / 40);  Psi: () eq. (6) against R_c;
    Rc, Omegac, Omegac_dot: the computed (or, in attitude mode, commanded) attitude, its
    angular velocity and acceleration;  flags: () int32 bit mask (FLAG_*).
    """

    f: Array
    M: Array
    ex: Array
    ev: Array
    eR: Array
    eOmega: Array
    Psi: Array
    Rc: Array
    Omegac: Array
    Omegac_dot: Array
    flags: Array
