"""Basin-of-attraction study: configuration, the compiled summary rollout, classification.

One sample is simulated by scanning :func:`geoquad_jax.make_step` (eqs. 2-5 closed with the
controller of the study's mode: eq. 11, eqs. 19-20 or eqs. 38-39) and keeping only a
per-sample summary carry, never the trajectory:

* ``last_bad``: the last step index n (t = n dt, n = 0..n_steps) at which some tracked
  error was above its tolerance; the sample has converged iff the errors are under
  tolerance at t_final and it then converged at ``(last_bad + 1) dt`` (first time after
  which every tracked error stays under tolerance to the end);
* max and final error norms (Psi, ||e_Omega||, ||e_x||, ||e_v||);
* ``diverged`` (||Omega|| or a tracked ||e_x||, ||e_v|| beyond a blow-up threshold) and
  ``nonfinite`` (a NaN/Inf in the control or the next state).  Either freezes the sample:
  its state is held, so a NaN never propagates into the statistics;
* ``ex0``, ``ev0`` (the tracked errors at t = 0) and ``outside``: whether, at the latest
  sample, a tracked translational error lies outside the workspace, ||e_x|| > ||e_x(0)|| +
  x_fall or ||e_v|| > ||e_v(0)|| + v_fall (at the end: the sample ended more than x_fall
  farther from its target than it started, or v_fall faster); a sample not converged at
  t_final and outside there is classed FELL (it fell or left the workspace), the others
  not converged are NOT_CONVERGED (slow, or not settled, but within the workspace);
* the OR of the controller's flags (FLAG_*).

Tracked errors: attitude mode Psi and ||e_Omega|| (and the altitude error ex3, ev3 when
the thrust law tracks altitude, eq. 15); position mode Psi, ||e_Omega||, ||e_x||, ||e_v||;
velocity mode Psi, ||e_Omega||, ||e_v||.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._commands import MODE_NAMES, AttitudeCommand, Constant, VelocityCommand
from .._maneuver import Maneuver, as_maneuver
from .._plant import initial_rotors
from .._step import make_step
from .._types import Gains, QuadParams, _pytree
from .._validate import real_number, validate_gains, validate_params, validate_time
from . import _sampling

__all__ = [
    "BasinConfig",
    "MODES",
    "CONVERGED",
    "NOT_CONVERGED",
    "DIVERGED",
    "NONFINITE",
    "FELL",
    "CLASS_NAMES",
    "BAD_SET_TOL",
    "SampleSummary",
    "StepErrors",
    "summary_init",
    "summary_update",
    "summarize_errors",
    "classify",
    "default_command",
    "make_sample_fn",
    "make_chunk_fn",
    "basin_summary",
]

MODES = ("attitude", "position", "velocity")
CONVERGED, NOT_CONVERGED, DIVERGED, NONFINITE, FELL = 0, 1, 2, 3, 4
CLASS_NAMES = ("converged", "not converged", "diverged", "non-finite", "fell")
BAD_SET_TOL = 1e-6  # |Psi(0) - 2| below this: started in the measure-zero bad set (R(0) = Rc(0) exp(pi hat v))
_FALL_KEYS = ("x_fall", "v_fall")  # the workspace of the FELL class (BasinConfig)


def _pos(name, v, allow_zero=False):
    v = real_number(name, v)  # a TypeError naming it for a string, bool, sequence, ...
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {v}")
    return v


def _vec3(name, v):
    a = np.asarray(v, float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return tuple(float(t) for t in a)


def _fn_label(fn):
    if isinstance(fn, Constant):
        return list(fn.value)
    mod = getattr(fn, "__module__", "?")
    return f"{mod}.{getattr(fn, '__qualname__', repr(fn))}"


def describe_command(m, dtype=None) -> list:
    """A JSON-able description of a maneuver, per segment: the values of constants, the names
    of callables, the controller options, the params; with ``dtype`` also the segment's
    ``fingerprint`` (what it computes in that dtype, :func:`geoquad_jax.command_fingerprint`)
    and its ``fingerprint_parts`` (16 hex digits per part, to tell what differs)."""
    from .._fingerprint import segment_fingerprints

    m = as_maneuver(m)
    fps = segment_fingerprints(m, dtype) if dtype is not None else None
    out = []
    for i, seg in enumerate(m.segments):
        c = seg.command
        d = {"t_start": seg.t_start, "mode": MODE_NAMES[c.mode]}
        for name in ("xd", "vd", "Rd", "b1d", "x3d"):
            if hasattr(c, name) and getattr(c, name) is not None:
                d[name] = _fn_label(getattr(c, name))
        ctrl = seg.controller
        if hasattr(ctrl, "thrust"):
            d["thrust"] = {k: v for k, v in dataclasses.asdict(ctrl.thrust).items() if v is not None}
        if getattr(ctrl, "heading_tol", None) is not None:
            d["heading_tol"] = ctrl.heading_tol
        if getattr(ctrl, "feedforward", "exact") != "exact":
            d["feedforward"] = ctrl.feedforward
        if getattr(c, "params", None) is not None:
            d["params"] = jax.tree_util.tree_map(lambda a: np.asarray(a).tolist(), c.params)
        if fps is not None:
            d["fingerprint"] = fps[i]["fingerprint"]
            d["fingerprint_parts"] = {k: v[:16] for k, v in fps[i]["parts"].items()}
        out.append(d)
    return out


def _labels(description: list) -> list:
    """Per segment, the readable names of a description's callables (to quote in messages)."""
    return [{k: str(v) for k, v in seg.items() if k in ("xd", "vd", "Rd", "b1d", "x3d")} for seg in description]


def command_fingerprint_of(description: list) -> str | None:
    """The maneuver fingerprint of a :func:`describe_command` description made with a dtype
    (None if it has no per-segment fingerprints: a description without a dtype, or one read
    from a manifest older than fingerprints)."""
    from .._fingerprint import combine

    if not description or any("fingerprint" not in seg for seg in description):
        return None
    return combine(description)


def default_command(mode: str) -> Maneuver:
    """The study's default command: R_d = I with hover thrust (attitude), hover at the
    origin with b1d = e1 (position), v_d = 0 with b1d = e1 (velocity)."""
    from .._maneuver import Segment

    if mode == "attitude":
        from ..controllers import AttitudeControl

        return _DefaultCommand(
            [Segment(0.0, AttitudeCommand(Rd=np.eye(3)), AttitudeControl(thrust="hover"))], name="attitude R_d = I"
        )
    if mode == "position":
        from ..maneuvers import hover

        return _DefaultCommand(hover().segments, name="hover at origin")
    if mode == "velocity":
        return _DefaultCommand([Segment(0.0, VelocityCommand(vd=(0.0, 0.0, 0.0)))], name="v_d = 0")
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


class _DefaultCommand(Maneuver):
    """Marks the study's default command (equal configs then share one compilation)."""


jax.tree_util.register_pytree_node(_DefaultCommand, lambda m: m._flatten(), _DefaultCommand._unflatten)


@dataclass(frozen=True, eq=False)
class BasinConfig:
    """Everything that determines a basin study's results (not how it is cut into chunks).

    mode: "attitude" | "position" | "velocity".  n_samples > 0, seed (int).
    t_final, dt: horizon and step (t_final a whole number of steps); integrator: a key of
    ``geoquad_jax.INTEGRATORS``.
    sampling: "haar" | "stratified" (n_strata angle strata, Haar-reweighted; see _sampling).
    omega_max: ||Omega(0)|| uniform on [0, omega_max]; or omega_magnitudes: a grid cycled over
    samples.  x_center/x_radius, v_center/v_radius: x(0), v(0) = center + radius * (point in unit ball).
    psi_tol, omega_tol, x_tol, v_tol: convergence tolerances on Psi, ||e_Omega||, ||e_x||, ||e_v|| (> 0).
    omega_div, x_div, v_div: blow-up thresholds on ||Omega||, ||e_x||, ||e_v|| (> 0).
    x_fall, v_fall: the workspace (> 0): a sample not converged at t_final whose tracked
    ||e_x|| exceeds ||e_x(0)|| + x_fall, or tracked ||e_v|| exceeds ||e_v(0)|| + v_fall, there
    is classed FELL (default 10 m, 10 m/s: a vehicle in free fall leaves it within 1.5 s);
    None: no such bound (``from_dict`` of a config written before the FELL class).
    motor_limit: clip each rotor thrust to [0, motor_limit] through eq. (1) (None: no limit).
    psi1: the psi1 of Props. 3 and 6 (eqs. 26/33, 45/49), in (0, 1).
    params, gains: QuadParams / Gains (None: the paper's, Section 7, mass-scaled gains).
    command: a command or Maneuver of the study's mode (None: :func:`default_command`).
    dtype: "float32" (throughput) or "float64" (needs jax_enable_x64).
    plant: a :class:`~geoquad_jax._plant.PlantSpec` (or its dict) of the vehicle flown apart
    from the controller's ``params``: mixer, rotor lag, mismatch (sampled per sample),
    disturbances, gusts, sensor noise; None (or the trivial spec): the model itself.
    early_decisions: decide a sample converged before t_final where the rule of
    ``basin._decide`` proves it, and give its lane the next sample (docs/basins.md, "Early
    decisions"); False: every sample runs the whole horizon (``--full-horizon``).  Only the
    ``final_*`` fields of a sample decided early differ (taken at its ``decided_step``);
    where the rule is off for the study (its ``reason``), the study runs the full horizon.
    (``from_dict`` of a config written before this field: False.)
    """

    mode: str = "attitude"
    n_samples: int = 2048
    seed: int = 0
    t_final: float = 4.0
    dt: float = 2e-3
    integrator: str = "rk4"
    sampling: str = "haar"
    n_strata: int = 36
    omega_max: float = 20.0
    omega_magnitudes: tuple | None = None
    x_center: tuple = (0.0, 0.0, 0.0)
    x_radius: float = 0.0
    v_center: tuple = (0.0, 0.0, 0.0)
    v_radius: float = 0.0
    psi_tol: float = 1e-4
    omega_tol: float = 1e-2
    x_tol: float = 1e-2
    v_tol: float = 1e-2
    omega_div: float = 1e3
    x_div: float = 1e4
    v_div: float = 1e3
    x_fall: float | None = 10.0
    v_fall: float | None = 10.0
    motor_limit: float | None = None
    psi1: float = 0.9
    params: Any = None
    gains: Any = None
    command: Any = None
    dtype: str = "float32"
    plant: Any = None
    early_decisions: bool = True

    def __post_init__(self):
        from .._integrators import INTEGRATORS

        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if isinstance(self.n_samples, bool) or not isinstance(self.n_samples, (int, np.integer)) or self.n_samples <= 0:
            raise ValueError(f"n_samples must be a positive integer, got {self.n_samples!r}")
        if self.n_samples >= 2**31 - 2**20:
            raise ValueError(f"n_samples must be below 2**31 - 2**20 (int32 sample indices), got {self.n_samples}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {self.seed!r}")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("n_samples", int(self.n_samples))
        set_("seed", int(self.seed))
        set_("dt", _pos("dt", self.dt))
        set_("t_final", _pos("t_final", self.t_final))
        validate_time(self.dt, self.t_final)
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        for name in ("psi_tol", "omega_tol", "x_tol", "v_tol", "omega_div", "x_div", "v_div"):
            set_(name, _pos(name, getattr(self, name)))
        for name in _FALL_KEYS:
            if getattr(self, name) is not None:
                set_(name, _pos(name, getattr(self, name)))
        set_("omega_max", _pos("omega_max", self.omega_max, allow_zero=True))
        set_("x_radius", _pos("x_radius", self.x_radius, allow_zero=True))
        set_("v_radius", _pos("v_radius", self.v_radius, allow_zero=True))
        set_("x_center", _vec3("x_center", self.x_center))
        set_("v_center", _vec3("v_center", self.v_center))
        if self.omega_magnitudes is not None:
            try:
                mags = tuple(float(w) for w in np.atleast_1d(np.asarray(self.omega_magnitudes, float)))
            except (TypeError, ValueError) as err:
                raise TypeError(
                    f"omega_magnitudes must be a sequence of numbers, got {self.omega_magnitudes!r}"
                ) from err
            set_("omega_magnitudes", mags)
        _sampling._check_sampling_args(
            self.sampling, self.n_strata, self.omega_max, self.omega_magnitudes, self.x_radius, self.v_radius
        )
        if self.sampling == "stratified" and self.n_strata > self.n_samples:
            raise ValueError(
                f"n_strata = {self.n_strata} exceeds n_samples = {self.n_samples}: strata {self.n_samples} and up "
                "would hold no sample, so the Haar-weighted fractions would cover small angles only"
            )
        if self.motor_limit is not None:
            set_("motor_limit", _pos("motor_limit", self.motor_limit))
        try:
            psi1 = float(self.psi1)
        except (TypeError, ValueError) as err:
            raise TypeError(f"psi1 must be a number, got {self.psi1!r}") from err
        if not 0.0 < psi1 < 1.0:
            raise ValueError(f"psi1 (Props. 3 and 6) must be in (0, 1), got {psi1}")
        set_("psi1", psi1)
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if not isinstance(self.early_decisions, (bool, np.bool_)):
            raise TypeError(f"early_decisions must be True or False, got {self.early_decisions!r}")
        set_("early_decisions", bool(self.early_decisions))
        # keep host copies (numpy float64) so the config is independent of the jax dtype setting
        host = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
        with jax.enable_x64(True):
            p = host(QuadParams.paper(np.float64) if self.params is None else self.params)
            validate_params(p)
            k = host(Gains.paper(p, dtype=np.float64) if self.gains is None else self.gains)
            validate_gains(k)
        set_("params", p)
        set_("gains", k)
        if self.plant is not None:
            from .._plant import PlantSpec

            spec = PlantSpec.from_dict(self.plant) if isinstance(self.plant, dict) else self.plant
            if not isinstance(spec, PlantSpec):
                raise TypeError(f"plant must be a PlantSpec, its dict or None, got {type(self.plant).__name__}")
            set_("plant", None if spec.trivial else spec)
        object.__setattr__(
            self, "_user_command", self.command is not None and not isinstance(self.command, _DefaultCommand)
        )
        m = default_command(self.mode) if self.command is None else as_maneuver(self.command)
        modes = {MODE_NAMES[c.mode] for c in m.commands}
        if modes != {self.mode}:
            raise ValueError(f"the command's flight modes {sorted(modes)} do not match the study mode {self.mode!r}")
        set_("command", m)

    # ----------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return validate_time(self.dt, self.t_final)

    @property
    def jnp_dtype(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def lam_max(self) -> float:
        return float(np.linalg.eigvalsh(np.asarray(self.params.J, np.float64)).max())

    @property
    def kR(self):
        return np.asarray(self.gains.kR, np.float64)

    @property
    def tracks(self) -> tuple[bool, bool]:
        """(tracks e_x, tracks e_v) for the study's mode."""
        if self.mode == "position":
            return True, True
        if self.mode == "velocity":
            return False, True
        alt = any(getattr(c, "thrust", None) is not None and c.thrust.needs_altitude for c in self.command.controllers)
        return alt, alt

    def sampling_kwargs(self) -> dict:
        return dict(
            dtype=self.jnp_dtype,
            sampling=self.sampling,
            n_strata=self.n_strata,
            omega_max=self.omega_max,
            omega_magnitudes=self.omega_magnitudes,
            x_center=self.x_center,
            x_radius=self.x_radius,
            v_center=self.v_center,
            v_radius=self.v_radius,
        )

    def replace(self, **kw) -> BasinConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        """A JSON-able dict (params, gains as lists; the command described, with per-segment
        fingerprints for the study's dtype, see describe_command; ``command_fingerprint``: the
        command's :func:`geoquad_jax.command_fingerprint` in the study's dtype)."""
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("params", "gains"):
                v = {k: np.asarray(getattr(v, k)).tolist() for k in (fl.name for fl in dataclasses.fields(v))}
            elif f.name == "command":
                v = self._command_description()
            elif isinstance(v, tuple):
                v = list(v)
            elif f.name in _FALL_KEYS and v is None:
                continue  # no workspace rule (a study from before the FELL class): not recorded, as then
            elif f.name == "plant":
                if v is None:
                    continue  # the model itself: recorded as before plants existed (same key)
                v = v.to_dict()
            elif f.name == "early_decisions" and not v:
                continue  # the full horizon: recorded as before early decisions existed (same key)
            d[f.name] = v
        d["command_fingerprint"] = command_fingerprint_of(d["command"])
        return d

    def _command_description(self) -> list:
        # traced once per config (a config is a frozen value; tracing a long maneuver takes a while)
        cached = self.__dict__.get("_command_desc")
        if cached is None:
            cached = describe_command(self.command, self.dtype)
            object.__setattr__(self, "_command_desc", cached)
        return json.loads(json.dumps(cached))  # a copy: callers may edit theirs

    def key(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, command=None) -> BasinConfig:
        """Rebuild from :meth:`to_dict` output.  A default command is rebuilt; any other must be
        passed as ``command`` (callables cannot be stored).

        When ``d`` records a ``command_fingerprint``, a given ``command`` must have it (a
        ``CommandMismatchError``, a ``ValueError``, names the segments and what differs:
        another command, even one with the same readable labels, is refused); without
        ``command``, a study that ran another command than the default is rebuilt with the
        default and a ``UserWarning`` says so (its ``command`` and ``key()`` then differ from
        the stored ones).  A ``d`` without a
        fingerprint (a manifest older than fingerprints) cannot be checked."""
        d = dict(d)
        for k in _FALL_KEYS:  # a config written before the FELL class has no workspace rule
            d.setdefault(k, None)
        d.setdefault("early_decisions", False)  # written before early decisions: the full horizon
        stored = d.pop("command", None)
        stored_fp = d.pop("command_fingerprint", None)
        d["params"] = QuadParams(**{k: np.asarray(v) for k, v in d["params"].items()})
        d["gains"] = Gains(**{k: np.asarray(v) for k, v in d["gains"].items()})
        for k in ("x_center", "v_center", "omega_magnitudes"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        cfg = cls(**d, command=command)
        if stored_fp is not None and stored is not None:
            from .._fingerprint import CommandMismatchError, fingerprint_differences

            got = cfg._command_description()
            if command_fingerprint_of(got) != stored_fp:
                what = "; ".join(fingerprint_differences(stored, got, labels=(_labels(stored), _labels(got))))
                if command is not None:
                    raise CommandMismatchError(
                        f"the given command is not the one the study ran (fingerprint {stored_fp[:16]}..., "
                        f"given {command_fingerprint_of(got)[:16]}...: {what})"
                    )
                warnings.warn(
                    "the study ran another command than the default (fingerprint "
                    f"{stored_fp[:16]}...: {what}); pass command= to rebuild it. The config's command is "
                    "the default here",
                    stacklevel=2,
                )
        return cfg

    def __repr__(self):
        skip = ("params", "gains", "command", "plant")
        body = ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in dataclasses.fields(self) if f.name not in skip)
        return f"BasinConfig({body})"


# --------------------------------------------------------------------------------------
# the summary carry
@_pytree
class StepErrors:
    """Tracked quantities at one time sample: Psi, ||e_Omega||, ||e_x||, ||e_v||, ||Omega||,
    whether everything (control and next state) is finite, and the controller flags."""

    psi: Any
    eomega: Any
    ex: Any
    ev: Any
    omega: Any
    finite: Any
    flags: Any


@_pytree
class SampleSummary:
    """Per-sample summary carried through the scan (see the module docstring)."""

    last_bad: Any
    max_psi: Any
    max_eomega: Any
    max_ex: Any
    max_ev: Any
    diverged: Any
    nonfinite: Any
    stop_step: Any
    flags: Any
    ex0: Any
    ev0: Any
    outside: Any

    @property
    def frozen(self):
        return self.diverged | self.nonfinite


def summary_init(dtype) -> SampleSummary:
    z = jnp.zeros((), dtype)
    return SampleSummary(
        last_bad=jnp.asarray(-1, jnp.int32),
        max_psi=z,
        max_eomega=z,
        max_ex=z,
        max_ev=z,
        diverged=jnp.asarray(False),
        nonfinite=jnp.asarray(False),
        stop_step=jnp.asarray(-1, jnp.int32),
        flags=jnp.asarray(0, jnp.int32),
        ex0=z,
        ev0=z,
        outside=jnp.asarray(False),
    )


def summary_update(s: SampleSummary, e: StepErrors, n, tol, div, tracks, fall=(math.inf, math.inf)) -> SampleSummary:
    """Fold the errors at step ``n`` into the summary.

    tol = (psi_tol, omega_tol, x_tol, v_tol);  div = (omega_div, x_div, v_div);
    tracks = (tracks e_x, tracks e_v) (static booleans);  fall = (x_fall, v_fall), the
    workspace of the FELL class (module docstring).  The errors at n = 0 are the reference
    ``ex0``, ``ev0``.  A frozen sample (diverged or non-finite earlier) is left unchanged.
    """
    psi_tol, omega_tol, x_tol, v_tol = tol
    omega_div, x_div, v_div = div
    tx, tv = tracks
    active = ~s.frozen
    fin = e.finite & jnp.isfinite(e.psi) & jnp.isfinite(e.eomega) & jnp.isfinite(e.ex) & jnp.isfinite(e.ev)
    fin = fin & jnp.isfinite(e.omega)
    above = (e.psi > psi_tol) | (e.eomega > omega_tol)
    blow = e.omega > omega_div
    if tx:
        above = above | (e.ex > x_tol)
        blow = blow | (e.ex > x_div)
    if tv:
        above = above | (e.ev > v_tol)
        blow = blow | (e.ev > v_div)
    ok = active & fin
    nonfin_now = active & ~fin
    div_now = ok & blow
    upd = lambda old, new: jnp.where(ok, jnp.maximum(old, new), old)  # noqa: E731
    n = jnp.asarray(n, jnp.int32)
    first = n == 0
    ex0 = jnp.where(first & ok, e.ex, s.ex0)
    ev0 = jnp.where(first & ok, e.ev, s.ev0)
    out_now = jnp.asarray(False)
    if tx:
        out_now = out_now | (e.ex > ex0 + fall[0])
    if tv:
        out_now = out_now | (e.ev > ev0 + fall[1])
    return SampleSummary(
        last_bad=jnp.where(active & (above | ~fin), n, s.last_bad),
        max_psi=upd(s.max_psi, e.psi),
        max_eomega=upd(s.max_eomega, e.eomega),
        max_ex=upd(s.max_ex, e.ex),
        max_ev=upd(s.max_ev, e.ev),
        diverged=s.diverged | div_now,
        nonfinite=s.nonfinite | nonfin_now,
        stop_step=jnp.where(nonfin_now | div_now, n, s.stop_step),
        flags=s.flags | jnp.where(active, e.flags, 0).astype(jnp.int32),
        ex0=ex0,
        ev0=ev0,
        outside=jnp.where(ok, out_now, s.outside),
    )


def _tol(cfg):
    return (cfg.psi_tol, cfg.omega_tol, cfg.x_tol, cfg.v_tol), (cfg.omega_div, cfg.x_div, cfg.v_div)


def _fall(cfg):
    return tuple(math.inf if v is None else v for v in (cfg.x_fall, cfg.v_fall))


def summarize_errors(errors: StepErrors, config: BasinConfig) -> SampleSummary:
    """Run the study's summary over a given error sequence (leading axis = time sample
    n = 0..n_steps; a hand-made trajectory).  The same update the study scans."""
    tol, div = _tol(config)
    fall = _fall(config)
    tracks = config.tracks
    n = errors.psi.shape[0]

    def body(s, xs):
        e, i = xs
        return summary_update(s, e, i, tol, div, tracks, fall), None

    s, _ = jax.lax.scan(body, summary_init(jnp.asarray(errors.psi).dtype), (errors, jnp.arange(n, dtype=jnp.int32)))
    return s


def classify(summary: dict | SampleSummary, n_final: int, dt: float | None = None):
    """Class per sample from its summary: CONVERGED (0), NOT_CONVERGED (1), DIVERGED (2),
    NONFINITE (3), FELL (4: not converged and outside the workspace at t_final, see the
    module docstring); non-finite takes precedence over diverged over the rest.

    ``n_final`` is the index of the last time sample (n_steps).  With ``dt``, also returns
    the convergence time ``(last_bad + 1) dt`` (NaN unless converged).  (A summary without
    ``outside``, e.g. from a study written before the FELL class, has no FELL samples.)
    """
    get = (
        (lambda k: np.asarray(summary[k])) if isinstance(summary, dict) else (lambda k: np.asarray(getattr(summary, k)))
    )
    last_bad = get("last_bad")
    cls = np.where(last_bad < n_final, CONVERGED, NOT_CONVERGED)
    has_out = ("outside" in summary) if isinstance(summary, dict) else hasattr(summary, "outside")
    if has_out:
        cls = np.where((cls == NOT_CONVERGED) & get("outside"), FELL, cls)
    cls = np.where(get("diverged"), DIVERGED, cls)
    cls = np.where(get("nonfinite"), NONFINITE, cls).astype(np.int8)
    if dt is None:
        return cls
    t_conv = np.where(cls == CONVERGED, (last_bad + 1) * float(dt), np.nan)
    return cls, t_conv


# --------------------------------------------------------------------------------------
def _errors(out, s, finite) -> StepErrors:
    nrm = lambda a: jnp.sqrt(jnp.sum(a * a))  # noqa: E731
    return StepErrors(
        psi=out.Psi,
        eomega=nrm(out.eOmega),
        ex=nrm(out.ex),
        ev=nrm(out.ev),
        omega=nrm(s.omega),
        finite=finite,
        flags=out.flags,
    )


def basin_summary(config: BasinConfig):
    """The study's per-sample summary as a rollout :class:`~geoquad_jax.SampleSummary`: the
    update of :func:`summary_update` at every sample, ``stop`` on divergence (the frozen
    sample keeps its last state), and the final sample folded in by ``finalize``, which
    returns ``(summary, errors at t_final)``."""
    from .._rollout import Summary as RolloutSummary

    tol, div = _tol(config)
    fall = _fall(config)
    tracks = config.tracks

    def update(summ, info):
        return summary_update(summ, _errors(info.out, info.state, info.finite), info.n, tol, div, tracks, fall)

    def finalize(summ, fin, _):
        eN = _errors(fin.out, fin.state, fin.finite)
        return summary_update(summ, eN, fin.n, tol, div, tracks, fall), eN

    return RolloutSummary(
        init=lambda s0: summary_init(s0.x.dtype), update=update, finalize=finalize, stop=lambda summ: summ.frozen
    )


def _initial(config: BasinConfig):
    """``init(index, p, k) -> (initial condition, ControlOutput at t = 0)`` of one sample."""
    cfg = config
    man = cfg.command
    skw = cfg.sampling_kwargs()
    seed = cfg.seed
    step = make_step(man, cfg.dt, cfg.integrator, cfg.motor_limit)

    def init(index, p, k):
        ic = _sampling.sample_one(jax.random.key(seed), index, **skw)
        pl = sample_plant(cfg, p, index)
        out0, _, _ = step.sample(initial_rotors(ic.state, pl, cfg.motor_limit), jnp.asarray(0, jnp.int32), pl, k)
        return ic, out0

    return init


def _results(ic, out0, summ, eN, nrm, decided=None, steps_run=None, n_steps=0) -> dict:
    if decided is None:  # the full horizon: no sample decided early
        decided = jnp.full(jnp.shape(summ.last_bad), -1, jnp.int32)
        steps_run = jnp.full(jnp.shape(summ.last_bad), n_steps, jnp.int32)
    return dict(
        index=ic.index,
        theta0=ic.theta,
        axis0=ic.axis,
        omega0=ic.omega_norm,
        weight=ic.weight,
        stratum=ic.stratum,
        x0=ic.state.x,
        v0=ic.state.v,
        psi0=out0.Psi,
        eomega0=nrm(out0.eOmega),
        ex0=nrm(out0.ex),
        ev0=nrm(out0.ev),
        flags0=out0.flags,
        last_bad=summ.last_bad,
        max_psi=summ.max_psi,
        max_eomega=summ.max_eomega,
        max_ex=summ.max_ex,
        max_ev=summ.max_ev,
        final_psi=eN.psi,
        final_eomega=eN.eomega,
        final_ex=eN.ex,
        final_ev=eN.ev,
        final_omega=eN.omega,
        diverged=summ.diverged,
        nonfinite=summ.nonfinite,
        stop_step=summ.stop_step,
        flags=summ.flags,
        outside=summ.outside,
        decided_step=decided,
        steps_run=steps_run,
    )


def _rollout_kw(cfg: BasinConfig) -> dict:
    return dict(dt=cfg.dt, n_steps=cfg.n_steps, integrator=cfg.integrator, motor_limit=cfg.motor_limit)


def make_sample_fn(config: BasinConfig):
    """``fn(index, params, gains) -> dict`` of per-sample results (one sample).

    Samples the initial condition of global ``index`` and runs the rollout with the study's
    summary (:func:`basin_summary`).  The study itself runs :func:`make_chunk_fn`, the same
    rollout batched.
    """
    from .._rollout import rollout

    init = _initial(config)
    summary = basin_summary(config)

    def fn(index, p, k):
        ic, out0 = init(index, p, k)
        pl = sample_plant(config, p, index)
        summ, eN = rollout(config.command, ic.state, pl, k, summary, **_rollout_kw(config))
        return _results(ic, out0, summ, eN, lambda a: jnp.sqrt(jnp.sum(a * a)), n_steps=config.n_steps)

    return fn


def make_chunk_fn(
    config: BasinConfig,
    layout: str = "soa",
    min_fanout: int | None = None,
    cell_size: int | None = None,
    params_batched: bool = False,
    gains_batched: bool = False,
    lanes: int | None = None,
):
    """``fn(indices int32[B], params, gains) -> dict`` of per-sample results with the sample
    axis LAST: the study's rollout for a batch (:func:`make_sample_fn` batched).

    With ``config.early_decisions`` and the rule of ``basin._decide`` on for the study
    (:func:`early_rule`), the B samples run on ``lanes`` lanes that refill
    (``geoquad_jax._rollout.rollout_lanes``; default ceil(B / LANE_DIVISOR), at least
    MIN_LANES): a sample decided converged early gives its lane the next one, and its
    ``final_*`` fields are those at its ``decided_step``.  Every other field equals the
    full-horizon rollout's.  (Not in a sweep (``cell_size``): a sweep runs the full
    horizon.)

    The initial conditions are sampled per index (``jax.vmap``), then the rollout runs
    batched (``layout="soa"``: struct-of-arrays; ``"vmap"``: plain ``jax.vmap``), the batch
    as the last axis of every leaf.

    ``cell_size`` (a sweep, :func:`geoquad_jax.basin.sweep`): global index ``i`` is sample
    ``i % cell_size`` of cell ``i // cell_size`` (its initial condition that of sample
    ``i % cell_size``: every cell sees the same ones), and ``params`` / ``gains`` hold one
    vehicle per cell on their last axis where ``params_batched`` / ``gains_batched``
    (gathered per sample; the rollout then batches them per vehicle).  The results then hold
    ``index`` (global), ``cell`` and ``sample``.
    """
    from .._rollout import Batch, batched, rollout, rollout_lanes

    cfg = config
    pb, kb = (bool(params_batched), bool(gains_batched)) if cell_size is not None else (False, False)
    skw = cfg.sampling_kwargs()
    step = make_step(cfg.command, cfg.dt, cfg.integrator, cfg.motor_limit)
    sample = jax.vmap(lambda i: _sampling.sample_one(jax.random.key(cfg.seed), i, **skw), in_axes=-1, out_axes=-1)
    # the control at t = 0 in the rollout's layout: element-wise, independent of the batch size
    has_plant = cfg.plant is not None  # a plant: each sample's own (params batched)
    if has_plant and cell_size is not None:
        raise ValueError("a sweep over a study with a plant (BasinConfig.plant) is not supported yet")
    pr = pb or has_plant  # params batched in the rollout
    control0 = batched(
        lambda s, p, k: step.sample(initial_rotors(s, p, cfg.motor_limit), jnp.asarray(0, jnp.int32), p, k)[0],
        (True, pr, kb),
        layout,
        0,
    )
    summary = basin_summary(config)
    bkw = dict(layout=layout, params=pr, gains=kb)
    batch = Batch(**bkw) if min_fanout is None else Batch(**bkw, min_fanout=min_fanout)
    plants = jax.vmap(lambda p, i: sample_plant(cfg, p, i), in_axes=(None, -1), out_axes=-1)
    rule = early_rule(cfg)[0] if cell_size is None else None  # (a sweep runs the full horizon)

    def fn(indices, p, k):
        sidx = indices
        valid = None
        if cell_size is None:  # a negative index: the runner's padding (sampled as 0, never stored)
            valid = indices >= 0
            sidx = jnp.maximum(indices, 0)
        if cell_size is not None:
            n_cells = jax.tree_util.tree_leaves(p if pb else k)[0].shape[-1] if (pb or kb) else None
            cell = indices // cell_size
            if n_cells is not None:  # (padding beyond the last cell is computed with it, then dropped)
                cell = jnp.minimum(cell, n_cells - 1)
            sidx = indices - cell * cell_size
            take = lambda t: jax.tree_util.tree_map(lambda a: jnp.take(a, cell, axis=-1), t)  # noqa: E731
            p, k = (take(p) if pb else p), (take(k) if kb else k)
        ic = sample(sidx)
        if has_plant:
            p = plants(p, sidx)
        out0 = control0(ic.state, p, k)
        decided = steps_run = None
        if rule is None:
            summ, eN = rollout(config.command, ic.state, p, k, summary, batch=batch, **_rollout_kw(config))
        else:
            C = indices.shape[-1]
            n_lanes = max(-(-C // LANE_DIVISOR), min(C, MIN_LANES)) if lanes is None else lanes
            (summ, eN), decided, steps_run = rollout_lanes(
                config.command,
                ic.state,
                p,
                k,
                summary,
                lanes=n_lanes,
                batch=batch,
                decide=rule.converged,
                decide_args=(rule.constants(p, k),),
                time_invariant=True,  # the rule needs a constant command
                valid=valid,  # padding takes no lane
                **_rollout_kw(config),
            )
        nrm = lambda a: jnp.sqrt(jnp.sum(a * a, axis=0))  # noqa: E731  (components first, batch last)
        res = _results(ic, out0, summ, eN, nrm, decided, steps_run, cfg.n_steps)
        if cell_size is not None:
            res.update(index=indices, cell=cell, sample=sidx)
        return res

    return fn


#: lanes of the refilling rollout per sample of a block (1 / LANE_DIVISOR), and the least number
#: of lanes.  A block ends when its last lane is done, so a lane should serve many samples (the
#: idle tail is about one sample's time per block); but 256 lanes stepped ~10 % slower per
#: vehicle than 512, so lanes stay at least 512 wide (docs/basins.md, "Lanes that refill")
LANE_DIVISOR = 16
MIN_LANES = 512


def early_rule(cfg: BasinConfig):
    """``(rule, reason)``: the study's early-decision rule (``basin._decide.decision_rule``)
    when the study decides early, else None and why not (``early_decisions=False``; the
    rule is off for the study, its reason; a horizon of one decision period)."""
    if not cfg.early_decisions:
        return None, "off (early_decisions=False, --full-horizon)"
    from .._rollout import lane_period
    from ._decide import decision_rule

    rule = decision_rule(cfg)
    if not rule.enabled:
        return None, f"off for this study: {rule.reason}"
    if cfg.n_steps < 2 * lane_period(cfg.n_steps):
        return None, f"off: the horizon ({cfg.n_steps} steps) is one decision period"
    return rule, "on"


def sample_plant(cfg: BasinConfig, p, index):
    """The params the rollout of sample ``index`` gets: ``p`` itself without a plant, else the
    study's Plant of that sample (its seed and sampled mismatch from the index)."""
    return p if cfg.plant is None else cfg.plant.build(p, index)


def cast_params(cfg: BasinConfig):
    dt = cfg.jnp_dtype
    cast = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), t)  # noqa: E731
    return cast(cfg.params), cast(cfg.gains)
