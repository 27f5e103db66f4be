"""Results: distinct failures, a replay of one start through the basin study's summary and
classifier, and the Python snippet that rebuilds a start exactly."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._fingerprint import CommandMismatchError
from .._rollout import rollout
from .._step import make_step
from .._types import State
from .._validate import validate_state
from ..basin import _study
from ..basin._study import basin_summary, classify
from ..certificates import certified_regions
from ._problem import _jit
from ._region import FalsifyConfig, Region


def distinct_failures(
    R, omega, failing, angle_tol: float = 0.05, omega_tol: float = 0.5, x=None, v=None, xv_tol: float = 0.05
) -> np.ndarray:
    """Indices of pairwise DISTINCT failing starts (greedy, in the given order): a failing start
    is new if, against every start kept so far, its rotation distance ||log(R_i^T R_j)|| exceeds
    ``angle_tol`` rad, or ||Omega_i - Omega_j|| exceeds ``omega_tol`` rad/s, or (when given) x or v
    differ by more than ``xv_tol``."""
    R = np.asarray(R, np.float64)
    om = np.asarray(omega, np.float64)
    keep: list[int] = []
    for i in np.flatnonzero(np.asarray(failing)):
        new = True
        for j in keep:
            c = np.clip((np.trace(R[i].T @ R[j]) - 1) / 2, -1, 1)
            if math.acos(c) > angle_tol or np.linalg.norm(om[i] - om[j]) > omega_tol:
                continue
            if x is not None and np.linalg.norm(np.asarray(x)[i] - np.asarray(x)[j]) > xv_tol:
                continue
            if v is not None and np.linalg.norm(np.asarray(v)[i] - np.asarray(v)[j]) > xv_tol:
                continue
            new = False
            break
        if new:
            keep.append(int(i))
    return np.asarray(keep, int)


def _fmt(a) -> str:
    return (
        "["
        + ", ".join(
            repr(float(np.float32(t))) if np.asarray(a).dtype == np.float32 else repr(float(t)) for t in np.ravel(a)
        )
        + "]"
    )


def hover_or_hold(mode: str, heading_tol: float | None = None):
    """``(maneuver, code)`` of the falsifier's standard command of ``mode``: None (the basin
    study's default command) without ``heading_tol``; with it, hover at the origin
    (position mode) or v_d = 0 (velocity mode) with ``PositionControl`` / ``VelocityControl``
    ``(heading_tol=...)``, and the Python expression that builds it (for replay lines).  The one
    place ``geoquad falsify --heading-tol`` and ``--replay`` build their command."""
    if heading_tol is None:
        return None, None
    from .. import maneuvers
    from .._commands import VelocityCommand
    from .._maneuver import Maneuver, Segment
    from ..controllers import VelocityControl

    h = float(heading_tol)
    if mode == "position":
        return maneuvers.hover(heading_tol=h), f"gq.maneuvers.hover(heading_tol={h!r})"
    if mode == "velocity":
        man = Maneuver([Segment(0.0, VelocityCommand(vd=(0.0, 0.0, 0.0)), VelocityControl(heading_tol=h))])
        code = (
            "gq.Maneuver([gq.Segment(0.0, gq.VelocityCommand(vd=(0.0, 0.0, 0.0)), "
            f"gq.VelocityControl(heading_tol={h!r}))])"
        )
        return man, code
    raise ValueError(f"heading_tol applies to position and velocity mode only, not {mode!r}")


def rebuild_command(mode: str, described: list | None, command_fingerprint: str | None, dtype: str):
    """``(maneuver, code)`` of a result's command, rebuilt from its description (``config["command"]``)
    when it is one of :func:`hover_or_hold`'s, and only if its fingerprint is the stored one
    (:func:`geoquad_jax.command_fingerprint`); ``(None, None)`` for the default command.  A
    command that cannot be rebuilt is a ``ValueError`` (pass it as ``command=``)."""
    from .._fingerprint import command_fingerprint as fingerprint
    from ..basin._study import default_command

    tols = {seg.get("heading_tol") for seg in (described or []) if isinstance(seg, dict)} - {None}
    cands = [(None, None)]
    if len(tols) == 1 and mode in ("position", "velocity"):
        cands.insert(0, hover_or_hold(mode, tols.pop()))  # what the description names, first
    for man, code in cands:
        if command_fingerprint is None:  # (a result written before fingerprints: the description decides)
            return man, code
        if fingerprint(default_command(mode) if man is None else man, dtype) == command_fingerprint:
            return man, code
    raise ValueError(
        "the result's command is neither the default nor the standard heading_tol command; replay it with "
        "falsify.replay(..., command=THE_SEARCHED_COMMAND)"
    )


def _num(v) -> str:
    a = np.asarray(v, np.float64)
    return repr(float(a)) if a.ndim == 0 else "np.array(" + repr(a.tolist()) + ")"


def state_snippet(s: dict, cfg: FalsifyConfig) -> str:
    """A Python snippet that rebuilds a start exactly (its float values printed round-trip) and
    replays it through the basin study's summary and classifier with everything the search ran
    with: the vehicle (params) and gains, the command (rebuilt for the default and the
    ``heading_tol`` commands, else a ``command=`` placeholder the fingerprint check refuses to
    run without), integrator, rotor limit, psi1, tolerances and dtype.  It names the command's
    fingerprint, so the replay refuses to run another command than the one searched."""
    dt = cfg.dtype
    R = np.asarray(s["R"]).reshape(3, 3)
    rows = ", ".join(_fmt(r) for r in R)
    b = cfg.basin.to_dict()
    fp = b["command_fingerprint"]
    p = cfg.basin.params
    k = cfg.basin.gains
    params = ", ".join(f"{n}={_num(getattr(p, n))}" for n in ("m", "J", "d", "c_tf", "g"))
    gains = ", ".join(f"{n}={_num(getattr(k, n))}" for n in ("kx", "kv", "kR", "kOmega"))
    try:
        _, code = rebuild_command(cfg.mode, b["command"], fp, dt)
        command = "" if code is None else f"command={code}, "
        note = ""
    except ValueError:
        command, note = "command=COMMAND, ", "  # COMMAND: the command the search ran (not rebuildable here)"
    tol = "".join(f", {n}={v!r}" for n, v in sorted(cfg.tolerances.items()))
    if "plant" in b:  # the plant the search flew (a PlantSpec's dict)
        tol += f", plant={b['plant']!r}"
    return (
        f"import numpy as np, geoquad_jax as gq; from geoquad_jax import falsify; "
        f"s0 = gq.State(x=np.{dt}({_fmt(s['x'])}), v=np.{dt}({_fmt(s['v'])}), "
        f"R=np.{dt}([{rows}]), omega=np.{dt}({_fmt(s['omega'])})); "
        f"p = gq.QuadParams({params}); k = gq.Gains({gains}); "
        f"print(falsify.replay(s0, mode={cfg.mode!r}, {command}params=p, gains=k, t_final={cfg.t_final!r}, "
        f"dt={cfg.dt!r}, integrator={cfg.integrator!r}, motor_limit={cfg.motor_limit!r}, psi1={cfg.psi1!r}, "
        f"dtype={dt!r}, command_fingerprint={fp!r}{tol})){note}"
    )


def replay(
    s0: State,
    mode: str = "attitude",
    command=None,
    params=None,
    gains=None,
    t_final: float = 4.0,
    dt: float = 2e-3,
    integrator: str = "rk4",
    motor_limit=None,
    psi1: float = 0.9,
    dtype: str = "float32",
    command_fingerprint: str | None = None,
    plant=None,
    **tolerances,
) -> dict:
    """Re-run one start through the basin study's summary and classifier: class, Psi(0),
    ||e_Omega(0)||, the certified regions it lies in, final errors, and the
    ``command_fingerprint`` of the command it ran (:func:`geoquad_jax.command_fingerprint`, in
    ``dtype``).  Given ``command_fingerprint`` (a falsifier result's), the command must have it:
    a :class:`~geoquad_jax._fingerprint.CommandMismatchError` (a ``ValueError``) says so before
    anything runs.  ``s0`` is checked as :func:`~geoquad_jax.simulate` checks it (finite, R a
    rotation, before and after the cast to ``dtype``): a ValueError naming the field."""
    cfg = FalsifyConfig(
        mode=mode,
        region=Region("box"),
        command=command,
        params=params,
        gains=gains,
        t_final=t_final,
        dt=dt,
        integrator=integrator,
        motor_limit=motor_limit,
        psi1=psi1,
        dtype=dtype,
        tolerances=tolerances,
        plant=plant,
    )
    bc = cfg.basin
    described = bc.to_dict()
    fp = described["command_fingerprint"]
    if command_fingerprint is not None and command_fingerprint != fp:
        raise CommandMismatchError(
            f"replay: the command is not the one the result names (command_fingerprint {command_fingerprint[:16]}..., "
            f"this command {fp[:16]}...: {described['command'][0].get('mode')} command "
            f"{_study._labels(described['command'])}); pass the searched command as command="
        )
    p, k = _study.cast_params(bc)
    p = _study.sample_plant(bc, p, 0)  # the falsifier's plant realization
    validate_state(s0, "s0")  # as simulate: shapes, dtypes, values as given ...
    s0 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, bc.jnp_dtype), s0)
    validate_state(s0, "s0")  # ... and as the rollout sees them
    summ, eN = _jit(
        lambda s: rollout(
            bc.command,
            s,
            p,
            k,
            basin_summary(bc),
            dt=bc.dt,
            n_steps=bc.n_steps,
            integrator=bc.integrator,
            motor_limit=bc.motor_limit,
        )
    )(s0)
    out0, _, _ = make_step(bc.command, bc.dt, bc.integrator, bc.motor_limit).sample(s0, jnp.asarray(0, jnp.int32), p, k)
    cls = int(classify(jax.tree_util.tree_map(np.asarray, summ), bc.n_steps))
    psi0, eom0 = float(out0.Psi), float(jnp.linalg.norm(out0.eOmega))
    regs = certified_regions(mode, np.asarray([psi0]), np.asarray([eom0]), bc.lam_max, bc.kR, psi1)
    return {
        "class": cls,
        "class_name": _study.CLASS_NAMES[cls],
        "psi0": psi0,
        "eomega0": eom0,
        "regions": [k_ for k_, v in regs.items() if bool(np.asarray(v)[0])],
        "final_psi": float(eN.psi),
        "final_eomega": float(eN.eomega),
        "final_ex": float(eN.ex),
        "max_eomega": float(summ.max_eomega),
        "last_bad": int(summ.last_bad),
        "command_fingerprint": fp,
    }
