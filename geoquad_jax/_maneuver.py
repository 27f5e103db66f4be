"""Hybrid flight maneuvers (Section 3): a schedule of flight-mode segments.

A :class:`Maneuver` is a time-ordered list of :class:`Segment` s, each a start time and a
command (position, velocity or attitude).  Inside ``simulate`` the active segment is
chosen by ``lax.switch`` on its index, computed from the integer step counter (never
Python control flow on traced values).  Switching happens at step boundaries: segment
``i`` is active from the first step ``n`` with ``n dt >= t_start_i`` (to a 1e-9 relative
tolerance), so an integrator step never straddles a switch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import jax
import jax.numpy as jnp

from ._commands import MODE_NAMES, AttitudeCommand, PositionCommand, VelocityCommand

__all__ = ["Segment", "Maneuver", "as_maneuver"]

_COMMANDS = (PositionCommand, VelocityCommand, AttitudeCommand)


@dataclass(frozen=True)
class Segment:
    """One flight-mode segment: active from ``t_start`` until the next segment starts."""

    t_start: float
    command: Any

    def __post_init__(self):
        if not isinstance(self.command, _COMMANDS):
            raise TypeError(
                "Segment.command must be a PositionCommand, VelocityCommand or AttitudeCommand, "
                f"got {type(self.command).__name__}"
            )
        try:
            t = float(self.t_start)
        except TypeError as err:
            raise TypeError(f"Segment.t_start must be a number, got {self.t_start!r}") from err
        if not math.isfinite(t):
            raise ValueError(f"Segment.t_start must be finite, got {t}")
        object.__setattr__(self, "t_start", t)


class Maneuver:
    """A hybrid schedule: ``Maneuver([Segment(0.0, cmd_a), Segment(4.0, cmd_b), ...])``.

    The first segment must start at t = 0 and start times must increase strictly.
    A Maneuver is a pytree: the commands' ``params`` are its leaves, the rest is static.
    """

    def __init__(self, segments: Sequence[Segment], name: str | None = None):
        segments = tuple(segments)
        if not segments:
            raise ValueError("a Maneuver needs at least one Segment")
        for s in segments:
            if not isinstance(s, Segment):
                raise TypeError(f"Maneuver takes Segment objects, got {type(s).__name__}")
        ts = [s.t_start for s in segments]
        if ts[0] != 0.0:
            raise ValueError(f"the first segment must start at t = 0, got t_start = {ts[0]}")
        for a, b in zip(ts, ts[1:]):
            if not b > a:
                raise ValueError(f"segment start times must increase strictly, got {ts}")
        self.segments = segments
        self.name = name

    @property
    def t_starts(self) -> tuple[float, ...]:
        return tuple(s.t_start for s in self.segments)

    @property
    def commands(self):
        return tuple(s.command for s in self.segments)

    @property
    def modes(self) -> tuple[int, ...]:
        return tuple(c.mode for c in self.commands)

    def mode_names(self) -> list[str]:
        return [MODE_NAMES[m] for m in self.modes]

    def start_steps(self, dt: float) -> tuple[int, ...]:
        """Index of the first step of each segment for step size ``dt``."""
        return tuple(int(math.ceil(t / dt - 1e-9 * max(1.0, t / dt))) for t in self.t_starts)

    def segment_index(self, n, dt: float):
        """Active segment at step ``n`` (traced int)."""
        starts = self.start_steps(dt)
        if len(starts) == 1:
            return jnp.zeros((), jnp.int32)
        return (jnp.sum(n >= jnp.asarray(starts, jnp.int32)) - 1).astype(jnp.int32)

    def control(self, s, t, idx, p, k):
        """Controller output of the segment ``idx`` at state ``s`` and time ``t``."""
        cmds = self.commands
        if len(cmds) == 1:
            return cmds[0].control(s, t, p, k)
        branches = [lambda s, t, p, k, c=c: c.control(s, t, p, k) for c in cmds]
        return jax.lax.switch(idx, branches, s, t, p, k)

    def mode_at(self, idx):
        return jnp.asarray(self.modes, jnp.int32)[idx]

    def __repr__(self):
        parts = ", ".join(f"{s.t_start:g}: {MODE_NAMES[s.command.mode]}" for s in self.segments)
        return f"Maneuver({self.name + ': ' if self.name else ''}{parts})"

    # pytree protocol
    def _flatten(self):
        return self.commands, (self.t_starts, self.name)

    @classmethod
    def _unflatten(cls, aux, children):
        t_starts, name = aux
        obj = object.__new__(cls)
        obj.segments = tuple(Segment.__new__(Segment) for _ in children)
        for seg, t, c in zip(obj.segments, t_starts, children):
            object.__setattr__(seg, "t_start", t)
            object.__setattr__(seg, "command", c)
        obj.name = name
        return obj


jax.tree_util.register_pytree_node(Maneuver, lambda m: m._flatten(), Maneuver._unflatten)


def as_maneuver(m) -> Maneuver:
    """A Maneuver, or a single command wrapped as a one-segment Maneuver."""
    if isinstance(m, Maneuver):
        return m
    if isinstance(m, _COMMANDS):
        return Maneuver([Segment(0.0, m)])
    raise TypeError(f"expected a Maneuver or a command, got {type(m).__name__}")
