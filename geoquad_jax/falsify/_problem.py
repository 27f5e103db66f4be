"""The falsification problem: the region's chart (decode / encode), the projection onto the
region and the membership tests, all batch-last and jit-able (see the package docstring)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import _so3
from .._parallel import COMPILER_OPTIONS
from .._rollout import Summary
from .._step import make_step
from .._types import State
from ..basin import _study
from ..certificates import certified_regions
from ._region import FalsifyConfig
from ._score import failure_summary, tail_start


class Problem:
    """The pieces of one falsification problem (built by :func:`make_problem`)."""

    def __init__(self, cfg: FalsifyConfig):
        self.cfg = cfg
        bc = cfg.basin
        self.bc = bc
        self.dtype = bc.jnp_dtype
        self.p, self.k = _study.cast_params(bc)
        self.p = _study.sample_plant(bc, self.p, 0)  # a plant: one realization for every start
        self.man = bc.command
        self.step0 = make_step(self.man, bc.dt, bc.integrator, bc.motor_limit)
        self.region = cfg.region
        self.lam_max = bc.lam_max
        self.kR_min = float(np.min(bc.kR))
        self.scale = jnp.asarray([1.0] * 3 + [cfg.omega_scale] * 3 + [1.0] * 6, self.dtype)
        tx, tv = bc.tracks
        self.tracks = (tx, tv)
        self.n_steps = bc.n_steps
        self.n_tail0 = tail_start(self.n_steps, cfg.tail)

    # ---- single start (12,) -> State
    def _ctrl0(self, s: State):
        out, _, _ = self.step0.sample(s, jnp.asarray(0, jnp.int32), self.p, self.k)
        return out

    def decode1(self, z):
        z = jnp.asarray(z, self.dtype)
        x, v = z[6:9], z[9:12]
        if not self.region.certified:
            return State(x=x, v=v, R=_so3.exp(z[0:3]), omega=z[3:6])
        # R_c(0), Omega_c(0) from the controller at (x, v) (they do not depend on Omega; R_c not on R)
        probe = self._ctrl0(State(x=x, v=v, R=jnp.eye(3, dtype=self.dtype), omega=jnp.zeros(3, self.dtype)))
        R = _so3.mm(probe.Rc, _so3.exp(z[0:3]))
        out0 = self._ctrl0(State(x=x, v=v, R=R, omega=jnp.zeros(3, self.dtype)))
        a = -out0.eOmega  # e_Omega = Omega - a
        return State(x=x, v=v, R=R, omega=a + z[3:6])

    def _ball(self, y, c, r):
        c = jnp.asarray(c, self.dtype)
        d = y - c
        n = _so3.safe_norm(d)
        return c + d * jnp.minimum(1.0, r / jnp.maximum(n, 1e-30))

    def project1(self, z):
        z = jnp.asarray(z, self.dtype)
        reg = self.region
        rot, om = z[0:3], z[3:6]
        x = self._ball(z[6:9], reg.x_center, reg.x_radius)
        v = self._ball(z[9:12], reg.v_center, reg.v_radius)
        th = _so3.safe_norm(rot)
        e1 = jnp.asarray([1.0, 0.0, 0.0], self.dtype)
        u = jnp.where(th > 1e-12, rot / jnp.maximum(th, 1e-30), e1)
        if not reg.certified:
            if reg.axis is not None:
                ax = jnp.asarray(reg.axis, self.dtype)
                rot = jnp.clip(jnp.dot(rot, ax), reg.angle_min, reg.angle_max) * ax
            else:
                rot = u * jnp.clip(th, reg.angle_min, reg.angle_max)
            om = self._ball(om, (0.0, 0.0, 0.0), reg.omega_max)
            return jnp.concatenate([rot, om, x, v])
        lo, hi, top = reg.psi_range(self.cfg.psi1)
        # slack: Psi as the controller computes it (in the rollout dtype) differs from 1 - cos||r||
        # by rounding; keep the strict tests strict for it too
        slack = 64.0 * float(jnp.finfo(self.dtype).eps)
        lo_s = lo + slack if lo > 0 else lo
        th_lo, th_hi = math.acos(1.0 - lo_s), math.acos(max(-1.0, 1.0 - hi))
        th_c = jnp.clip(th, th_lo, th_hi)
        rot = u * th_c
        psi = 1.0 - jnp.cos(th_c)
        bound2 = (1.0 - reg.omega_margin) * 2.0 / self.lam_max * self.kR_min * jnp.maximum(top - psi - slack, 0.0)
        om = self._ball(om, (0.0, 0.0, 0.0), jnp.sqrt(bound2))
        return jnp.concatenate([rot, om, x, v])

    def initial_errors1(self, z):
        """(Psi(R(0), R_c(0)), ||e_Omega(0)||) of a start, from the controller at t = 0."""
        out = self._ctrl0(self.decode1(z))
        return out.Psi, _so3.safe_norm(out.eOmega)

    def inside_host(self, psi0, eom0):
        """The study's own membership test (numpy, float64) for a certified region; the box test otherwise."""
        reg = self.region
        if reg.certified:
            return np.asarray(
                certified_regions(self.cfg.mode, psi0, eom0, self.lam_max, self.bc.kR, self.cfg.psi1)[reg.kind]
            )
        return None

    def inside_box_host(self, z):
        z = np.asarray(z, np.float64)
        reg = self.region
        tol = 1e-5
        th = np.linalg.norm(z[0:3], axis=0)
        ok = (th >= reg.angle_min - tol) & (th <= reg.angle_max + tol)
        if reg.axis is not None:
            perp = z[0:3] - np.asarray(reg.axis)[:, None] * (np.asarray(reg.axis) @ z[0:3])[None]
            ok &= np.linalg.norm(perp, axis=0) <= tol
        ok &= np.linalg.norm(z[3:6], axis=0) <= reg.omega_max * (1 + tol) + tol
        ok &= np.linalg.norm(z[6:9] - np.asarray(reg.x_center)[:, None], axis=0) <= reg.x_radius * (1 + tol) + tol
        ok &= np.linalg.norm(z[9:12] - np.asarray(reg.v_center)[:, None], axis=0) <= reg.v_radius * (1 + tol) + tol
        return ok

    def inside(self, z, psi0, eom0):
        return self.inside_box_host(z) if not self.region.certified else self.inside_host(psi0, eom0)

    # ---- the summary: the basin study's, plus the score
    def summary(self) -> Summary:
        """The rollout's summary for this problem (:func:`._score.failure_summary`)."""
        return failure_summary(self)


def make_problem(cfg: FalsifyConfig) -> Problem:
    return Problem(cfg)


def _jit(f, **kw):
    return jax.jit(f, compiler_options=COMPILER_OPTIONS, **kw)


def encode(prob: Problem, s0: State) -> np.ndarray:
    """States (leading axis = sample) -> coordinates (12, n) of the region's chart."""
    R, om = np.asarray(s0.R, np.float64), np.asarray(s0.omega, np.float64)
    x, v = np.asarray(s0.x, np.float64), np.asarray(s0.v, np.float64)
    n = R.shape[0]
    if not prob.region.certified:
        w = np.asarray(jax.vmap(_so3.log)(jnp.asarray(R, prob.dtype)))
        return np.concatenate([w, om, x, v], axis=1).T
    out = []
    for i in range(n):
        s = State(*(jnp.asarray(a[i], prob.dtype) for a in (x, v, R, om)))
        o = prob._ctrl0(s)
        r = _so3.log(_so3.mm(o.Rc.T, s.R))
        out.append(np.concatenate([np.asarray(r), np.asarray(o.eOmega), x[i], v[i]]))
    return np.asarray(out).T
