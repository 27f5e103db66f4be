"""Helpers shared by the three controllers."""

from __future__ import annotations

import jax.numpy as jnp

from .._types import FLAG_NONFINITE, ControlOutput

E3 = (0.0, 0.0, 1.0)


def e3(dtype):
    return jnp.asarray(E3, dtype)


def finite_flag(out: ControlOutput) -> ControlOutput:
    """Set FLAG_NONFINITE where f or M is not finite (a NaN never passes silently)."""
    bad = ~(jnp.isfinite(out.f) & jnp.all(jnp.isfinite(out.M)))
    flags = out.flags | jnp.where(bad, FLAG_NONFINITE, 0).astype(jnp.int32)
    return out.replace(flags=flags)
