"""The three flight-mode controllers: attitude (eq. 11, 15), position (eqs. 17-23, 36),
velocity (eqs. 37-42, 52), and the computed attitude with its exact derivatives."""

from ._attitude import THRUST_KINDS, AttitudeThrust, attitude_control, attitude_errors, attitude_moment
from ._computed_attitude import computed_attitude, rc_from_force
from ._position import position_control
from ._velocity import velocity_control

__all__ = [
    "THRUST_KINDS",
    "AttitudeThrust",
    "attitude_control",
    "attitude_errors",
    "attitude_moment",
    "computed_attitude",
    "rc_from_force",
    "position_control",
    "velocity_control",
]
