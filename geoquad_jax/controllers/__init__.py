"""The three flight-mode control laws: attitude (eq. 11, 15), position (eqs. 17-23, 36),
velocity (eqs. 37-42, 52), and the computed attitude with its exact derivatives.

Each law is a function ``(state, ref, params, gains) -> ControlOutput`` and a frozen value
(:class:`AttitudeControl`, :class:`PositionControl`, :class:`VelocityControl`) holding its
options, which a :class:`~geoquad_jax.Segment` carries next to its command."""

from ._attitude import THRUST_KINDS, AttitudeControl, AttitudeThrust, attitude_control, attitude_errors, attitude_moment
from ._computed_attitude import computed_attitude, rc_from_force, rc_jet
from ._position import (
    FEEDFORWARD_KINDS,
    PositionControl,
    VelocityControl,
    position_control,
    translational_control,
    velocity_control,
)

__all__ = [
    "THRUST_KINDS",
    "FEEDFORWARD_KINDS",
    "AttitudeThrust",
    "AttitudeControl",
    "PositionControl",
    "VelocityControl",
    "attitude_control",
    "attitude_errors",
    "attitude_moment",
    "computed_attitude",
    "rc_from_force",
    "rc_jet",
    "position_control",
    "translational_control",
    "velocity_control",
]

#: the default control law of each command's flight mode
DEFAULT_CONTROLLERS = {"attitude": AttitudeControl, "position": PositionControl, "velocity": VelocityControl}
