"""A stability atlas: basin studies over a grid of gains and vehicle parameters, as one study.

A sweep is a grid over one or more axes (:data:`AXES`):

* the gains ``kx``, ``kv``, ``kR``, ``kOmega`` of eqs. (11), (19)-(20), (38)-(39): ``kR`` sets
  every axis of the gain; ``kR.3`` (or ``kR.12``, ...) only those axes (1-based), the others
  keep the base gain, so the gain becomes per axis;
* the vehicle's mass ``m`` [kg] and ``J_scale`` (the inertia is ``J_scale * J``);
* the rotor limit ``motor_limit`` [N] (each rotor thrust of eq. (1) clipped to ``[0, F]``).

Every value must be finite and > 0.  The gains not on the grid are the base config's (they are
NOT rescaled with ``m`` or ``J_scale``: the map shows what fixed gains do on another vehicle).

Cell ``c`` (C order over the axes, the last axis fastest) is a basin study of the base
:class:`~geoquad_jax.basin.BasinConfig` with that cell's values, on **common random numbers**:
sample ``i`` of every cell starts from the initial condition of sample ``i`` of the base study
(same seed, same sample indices), so two cells are a paired comparison.  The whole grid is ONE
study of ``n_cells * n_samples`` global indices (index ``j`` is sample ``j % n_samples`` of
cell ``j // n_samples``), run by :func:`~geoquad_jax.basin.run_study`: chunked, resumable,
verified on load, over every local device, through one compiled program whose per-cell params
and gains are per-vehicle arguments of the rollout (``Batch(params=True, gains=True)``), so
no cell compiles anything.  The rotor limit is a static option of the step
(``make_step(..., motor_limit)``): a grid over it compiles one program per distinct limit (a
chunk that spans two limits runs each part through its program).

:func:`sweep` runs it and writes ``sweep.json`` (strict JSON, per cell: the values, the
converged fraction with its 95 % Wilson interval, each class's fraction, the median and 95th
percentile convergence time, whether Props. 1 / 3 / 6 certify the cell's gains, and the
certified regions' outcomes) and ``atlas.png`` (:func:`plot_atlas`).  Cell ``c`` reproduces
``run_study(config.cell_config(c))`` sample for sample.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ._study import CLASS_NAMES, BasinConfig

__all__ = [
    "AXES",
    "SweepConfig",
    "SweepResult",
    "sweep",
    "load_sweep",
    "parse_grid",
    "grid_values",
    "cell_summaries",
    "SWEEP_FILE",
    "ATLAS_FILE",
]

SWEEP_FILE = "sweep.json"
ATLAS_FILE = "atlas.png"
FORMAT = "geoquad_jax.sweep"
GAIN_AXES = ("kx", "kv", "kR", "kOmega")
VEHICLE_AXES = ("m", "J_scale", "motor_limit")
#: the axis names (a gain may carry axes: ``kR.3``, ``kOmega.12``) and their units
AXES = {
    "kx": "N/m",
    "kv": "N s/m",
    "kR": "N m",
    "kOmega": "N m s",
    "m": "kg",
    "J_scale": "x J",
    "motor_limit": "N",
}
_NAME_RE = re.compile(r"^(kx|kv|kR|kOmega)(?:\.([123]{1,3}))?$")
_MAX_TOTAL = 2**31 - 2**20  # int32 global sample indices (as BasinConfig.n_samples)


# --------------------------------------------------------------------------------------
# grids


def _axis_name(name) -> tuple[str, tuple | None]:
    """``(base name, gain axes (0-based) or None)`` of an axis name; a ValueError if unknown."""
    if not isinstance(name, str):
        raise TypeError(f"a grid axis name must be a string, got {name!r}")
    if name in VEHICLE_AXES:
        return name, None
    m = _NAME_RE.match(name)
    if not m:
        raise ValueError(
            f"unknown grid axis {name!r}; choose from {', '.join(AXES)} (a gain on some axes only: e.g. kR.3, kOmega.12)"
        )
    if m.group(2) is None:
        return m.group(1), None
    ax = tuple(int(c) - 1 for c in m.group(2))
    if len(set(ax)) != len(ax):
        raise ValueError(f"grid axis {name!r} repeats an axis")
    return m.group(1), tuple(sorted(ax))


def _positive_values(name, values) -> tuple:
    try:
        vals = tuple(float(v) for v in np.atleast_1d(np.asarray(values, dtype=float)))
    except (TypeError, ValueError):
        raise ValueError(f"grid axis {name}: values must be numbers, got {values!r}") from None
    if not vals:
        raise ValueError(f"grid axis {name}: no values (an empty grid)")
    bad = [v for v in vals if not (math.isfinite(v) and v > 0)]
    if bad:
        raise ValueError(f"grid axis {name}: every value must be finite and > 0, got {bad[0]!r}")
    if len(set(vals)) != len(vals):
        raise ValueError(f"grid axis {name}: repeated values {sorted(v for v in set(vals) if vals.count(v) > 1)}")
    return vals


def grid_values(start, stop, n, log: bool = False, name: str = "grid") -> tuple:
    """``n`` values from ``start`` to ``stop`` (both included), evenly spaced (``log``: evenly
    in log, i.e. geometrically).  ``n >= 1`` (``n = 1`` needs ``start == stop``); ``start <
    stop``; with ``log`` both > 0.  A ValueError naming ``name`` otherwise."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"grid axis {name}: N must be an integer >= 1, got {n!r}")
    start, stop = float(start), float(stop)
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"grid axis {name}: START and STOP must be finite, got {start}, {stop}")
    if n == 1:
        if start != stop:
            raise ValueError(f"grid axis {name}: N = 1 needs START = STOP (or give the value as {name}=V)")
        return (start,)
    if not start < stop:
        raise ValueError(f"grid axis {name}: START must be below STOP, got {start:g}:{stop:g}")
    if log:
        if not start > 0:
            raise ValueError(f"grid axis {name}: log spacing needs START > 0, got {start:g}")
        return tuple(float(v) for v in np.geomspace(start, stop, int(n)))
    return tuple(float(v) for v in np.linspace(start, stop, int(n)))


def parse_grid(spec: str, log: bool = False) -> tuple[str, tuple]:
    """``"NAME=START:STOP:N"`` (``log``: geometric spacing) or ``"NAME=V1,V2,..."`` ->
    ``(name, values)``; a ValueError (one line, naming the problem) for a bad spec."""
    if not isinstance(spec, str) or "=" not in spec:
        raise ValueError(f"grid {spec!r}: expected NAME=START:STOP:N or NAME=V1,V2,...")
    name, _, rhs = spec.partition("=")
    name, rhs = name.strip(), rhs.strip()
    _axis_name(name)
    if not rhs:
        raise ValueError(f"grid axis {name}: no values (an empty grid)")
    if ":" in rhs:
        parts = rhs.split(":")
        if len(parts) != 3:
            raise ValueError(f"grid axis {name}: expected START:STOP:N, got {rhs!r}")
        try:
            start, stop = float(parts[0]), float(parts[1])
            n = int(parts[2])
        except ValueError:
            raise ValueError(f"grid axis {name}: expected numbers START:STOP and an integer N, got {rhs!r}") from None
        vals = grid_values(start, stop, n, log=log, name=name)
    else:
        try:
            vals = tuple(float(v) for v in rhs.split(","))
        except ValueError:
            raise ValueError(f"grid axis {name}: expected V1,V2,... (numbers), got {rhs!r}") from None
    return name, _positive_values(name, vals)


def _normalize_axes(grid) -> tuple:
    if isinstance(grid, dict):
        items = list(grid.items())
    elif isinstance(grid, str):
        items = [parse_grid(grid)]
    else:
        try:
            items = [parse_grid(g) if isinstance(g, str) else tuple(g) for g in grid]
        except TypeError:
            raise TypeError(
                f"grid must be a dict {{name: values}} or a sequence of (name, values), got {grid!r}"
            ) from None
    if not items:
        raise ValueError("the grid has no axis (an empty grid)")
    axes, seen = [], {}
    for item in items:
        if len(item) != 2:
            raise ValueError(f"a grid axis is (name, values), got {item!r}")
        name, values = item
        base, ax = _axis_name(name)
        covered = set(range(3)) if ax is None else set(ax)
        if base in seen and (seen[base] & covered or base in VEHICLE_AXES):
            raise ValueError(f"grid axis {name!r} overlaps another axis of {base}")
        seen[base] = seen.get(base, set()) | covered
        axes.append((name, _positive_values(name, values)))
    return tuple(axes)


# --------------------------------------------------------------------------------------
# the config


@dataclass(frozen=True, eq=False)
class SweepConfig:
    """A grid of basin studies (see the module docstring): ``base`` (a BasinConfig: its
    ``n_samples`` is the samples per cell) and ``axes``, ``((name, values), ...)`` (or a dict,
    or specs ``"NAME=START:STOP:N"``).  As a study, its ``n_samples`` is ``n_cells *
    base.n_samples`` (the runner's global indices)."""

    KIND: ClassVar[str] = "sweep"

    base: BasinConfig
    axes: Any

    def __post_init__(self):
        if not isinstance(self.base, BasinConfig):
            raise TypeError(f"base must be a BasinConfig, got {type(self.base).__name__}")
        object.__setattr__(self, "axes", _normalize_axes(self.axes))
        if self.n_samples >= _MAX_TOTAL:
            raise ValueError(
                f"n_cells x n_samples = {self.n_cells} x {self.base.n_samples} = {self.n_samples} must be below "
                f"2**31 - 2**20 (int32 global sample indices)"
            )
        self._cells()  # validates every cell's params and gains now

    # the study interface of run_study / load_study
    @property
    def shape(self) -> tuple:
        return tuple(len(v) for _, v in self.axes)

    @property
    def names(self) -> tuple:
        return tuple(n for n, _ in self.axes)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def samples_per_cell(self) -> int:
        return self.base.n_samples

    @property
    def n_samples(self) -> int:
        return self.n_cells * self.base.n_samples

    def __getattr__(self, name):  # mode, seed, dt, t_final, n_steps, dtype, params, gains, motor_limit, ...
        if name.startswith("_") or name in ("base", "axes"):
            raise AttributeError(name)
        return getattr(self.base, name)

    def to_dict(self) -> dict:
        b = self.base.to_dict()
        return {
            "kind": self.KIND,
            "n_samples": self.n_samples,
            "samples_per_cell": self.base.n_samples,
            "grid": [{"name": n, "values": list(v)} for n, v in self.axes],
            "base": b,
            "command_fingerprint": b["command_fingerprint"],
        }

    @classmethod
    def from_dict(cls, d: dict, command=None) -> SweepConfig:
        base = BasinConfig.from_dict(d["base"], command=command)
        cfg = cls(base=base, axes=tuple((g["name"], tuple(g["values"])) for g in d["grid"]))
        if cfg.n_samples != d.get("n_samples"):
            raise ValueError(f"sweep config: n_samples {d.get('n_samples')!r} is not n_cells x samples_per_cell")
        return cfg

    def replace(self, **kw) -> SweepConfig:
        return dataclasses.replace(self, **kw)

    # cells
    def cell_values(self, c: int) -> dict:
        """``{axis name: value}`` of cell ``c``."""
        ij = np.unravel_index(int(c), self.shape)
        return {n: v[i] for (n, v), i in zip(self.axes, ij)}

    def _cells(self):
        """Per cell ``(params, gains, motor_limit)`` (host float64), cached; the gains that some
        cell has per axis are per axis in every cell (the same numbers)."""
        cached = self.__dict__.get("_cells_cache")
        if cached is not None:
            return cached
        from .._types import Gains, QuadParams
        from .._validate import validate_gains, validate_params

        p0, k0 = self.base.params, self.base.gains
        per_axis = {_axis_name(n)[0] for n, _ in self.axes if _axis_name(n)[1] is not None}
        per_axis |= {n for n in GAIN_AXES if np.ndim(getattr(k0, n)) == 1}
        cells = []
        for c in range(self.n_cells):
            vals = self.cell_values(c)
            g = {}
            for n in GAIN_AXES:
                a = np.asarray(getattr(k0, n), np.float64)
                g[n] = np.broadcast_to(a, (3,)).copy() if n in per_axis else a.copy()
            pm = {f.name: np.asarray(getattr(p0, f.name), np.float64) for f in dataclasses.fields(p0)}
            limit = self.base.motor_limit
            for name, v in vals.items():
                base, ax = _axis_name(name)
                if base in GAIN_AXES:
                    if ax is None:
                        g[base] = np.full_like(g[base], v)
                    else:
                        g[base][list(ax)] = v
                elif base == "m":
                    pm["m"] = np.asarray(v, np.float64)
                elif base == "J_scale":
                    pm["J"] = v * np.asarray(p0.J, np.float64)
                else:
                    limit = float(v)
            p, k = QuadParams(**pm), Gains(**g)
            try:
                validate_params(p)
                validate_gains(k)
            except ValueError as err:
                raise ValueError(f"sweep cell {c} ({_fmt_values(vals)}): {err}") from err
            cells.append((p, k, limit))
        object.__setattr__(self, "_cells_cache", cells)
        return cells

    def cell_config(self, c: int) -> BasinConfig:
        """The BasinConfig of cell ``c``: ``run_study`` of it gives that cell's samples."""
        p, k, limit = self._cells()[int(c)]
        return self.base.replace(params=p, gains=k, motor_limit=limit)

    @property
    def batched(self) -> tuple[bool, bool]:
        """(params per cell, gains per cell): which the program takes per vehicle."""
        bases = {_axis_name(n)[0] for n in self.names}
        return bool(bases & {"m", "J_scale"}), bool(bases & set(GAIN_AXES))

    def limits(self) -> list:
        return [lim for _, _, lim in self._cells()]

    def compile_chunk(self, chunk_size: int, devices=None, micro_batch=None):
        """``(run, chunk_size)`` as :func:`~geoquad_jax.basin.compile_chunk`: one compiled
        program for every cell of a rotor limit (the cells' params and gains its arguments),
        one per distinct limit."""
        import jax

        from .._commands import cast_tree
        from ._runner import compile_program
        from ._study import make_chunk_fn

        pb, kb = self.batched
        dt = self.base.jnp_dtype
        cells = self._cells()
        stack = lambda i: jax.tree_util.tree_map(lambda *a: np.stack(a, axis=-1), *[c[i] for c in cells])  # noqa: E731
        P = cast_tree(stack(0) if pb else self.base.params, dt)
        K = cast_tree(stack(1) if kb else self.base.gains, dt)
        limits = self.limits()
        groups = list(dict.fromkeys(limits))
        group_of = np.asarray([groups.index(lim) for lim in limits])
        n, n_cells = self.base.n_samples, self.n_cells
        programs = []
        for lim in groups:
            cfg = self.base.replace(motor_limit=lim)
            fn = make_chunk_fn(cfg, cell_size=n, params_batched=pb, gains_batched=kb)
            key_cfg = {k: v for k, v in cfg.to_dict().items() if k not in ("n_samples", "params", "gains")}
            key = ("sweep", json.dumps(key_cfg, sort_keys=True), n, pb, kb, jax.tree_util.tree_structure(cfg.command))
            programs.append(compile_program(fn, key, (P, K), cfg.dtype, chunk_size, devices, micro_batch)[0])

        if len(programs) == 1:
            return programs[0], chunk_size

        def run(indices):
            idx = np.asarray(indices, np.int64)
            g = group_of[np.minimum(idx // n, n_cells - 1)]
            out = None
            for gi, prog in enumerate(programs):
                sel = np.nonzero(g == gi)[0]
                if not len(sel):
                    continue
                sub = idx[sel]
                r = prog(np.concatenate([sub, np.repeat(sub[-1:], len(idx) - len(sub))]))
                if out is None:
                    out = {k: np.empty((len(idx),) + v.shape[1:], v.dtype) for k, v in r.items()}
                for k, v in r.items():
                    out[k][sel] = v[: len(sel)]
            return out

        return run, chunk_size

    def __repr__(self):
        grid = ", ".join(f"{n}[{len(v)}]" for n, v in self.axes)
        return f"SweepConfig({grid} cells x {self.base.n_samples} samples of {self.base!r})"


def _fmt_values(vals: dict) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in vals.items())


# --------------------------------------------------------------------------------------
# per-cell statistics


def _cell_result(cfg: SweepConfig, data: dict, c: int):
    from ..vehicles import record
    from ._runner import StudyResult

    n = cfg.samples_per_cell
    idx = np.asarray(data["index"])
    lo = int(np.searchsorted(idx, c * n))  # (data in global index order; a partial sweep holds some cells)
    d = {k: np.asarray(v)[lo : lo + n] for k, v in data.items()}
    ccfg = cfg.cell_config(c)
    rec = record(ccfg.params, ccfg.gains, ccfg.motor_limit)
    return StudyResult(config=ccfg, data=d, manifest={"vehicle": rec})


def _gain_record(k) -> dict:
    return {
        n: (float(a) if np.ndim(a) == 0 else [float(t) for t in a]) for n, a in ((n, getattr(k, n)) for n in GAIN_AXES)
    }


def gain_certificates(results: list, psi1: float) -> list:
    """:func:`~geoquad_jax.basin._analysis.gain_certificate` of each cell's result (same
    inputs: the command's B of eq. (25)/(44) times 1.01 for the cell's mass, its largest
    ||e_v(0)||, the command's acceleration bound), the margins of Prop. 3 / Prop. 6 computed
    in one jitted, vmapped call of :func:`geoquad_jax.certificates.prop3_margin` /
    ``prop6_margin`` (None in attitude mode)."""
    if not results or results[0].config.mode == "attitude":
        return [None] * len(results)
    import jax
    import jax.numpy as jnp

    from .. import certificates as C
    from .._types import Gains, QuadParams
    from ._analysis import gain_certificate

    cfg0 = results[0].config
    position = cfg0.mode == "position"
    out: list = [None] * len(results)
    rows, where = [], []
    with jax.enable_x64(True):
        a_max = C.required_accel(cfg0.command, cfg0.t_final)
        Bs: dict = {}
        for i, r in enumerate(results):
            cfg = r.config
            p = QuadParams(
                **{n: jnp.asarray(np.asarray(getattr(cfg.params, n), np.float64)) for n in ("m", "J", "d", "c_tf", "g")}
            )
            k = Gains(**{n: jnp.asarray(np.asarray(getattr(cfg.gains, n), np.float64)) for n in GAIN_AXES})
            mkey = (float(p.m), float(p.g))
            if mkey not in Bs:
                Bs[mkey] = float(C.default_B(cfg.command, p, cfg.t_final))
            B = Bs[mkey]
            ev0 = float(np.max(r.data["ev0"])) if position and len(r.data.get("ev0", [])) else 0.0
            try:
                C._check_inputs(k, p, psi1, B, ev0, a_max)
            except ValueError:
                out[i] = gain_certificate(r, psi1)  # reports the error as summarize does
                continue
            rows.append((*C.scalar_gains(k), p.m, p.J, B, ev0, C.min_B(p, a_max)))
            where.append(i)
        if rows:
            cols = [jnp.stack([jnp.asarray(row[j], jnp.float64) for row in rows]) for j in range(len(rows[0]))]
            if position:
                fn = lambda kx, kv, kR, kO, m, J, B, ev0, bmin: C.prop3_margin(kx, kv, kR, kO, m, J, psi1, B, ev0, bmin)  # noqa: E731
            else:
                fn = lambda kx, kv, kR, kO, m, J, B, ev0, bmin: C.prop6_margin(kv, kR, kO, m, J, psi1, B, bmin)  # noqa: E731
            certs = jax.device_get(jax.jit(jax.vmap(fn))(*cols))
            for j, i in enumerate(where):
                d = jax.tree_util.tree_map(lambda a: a[j], certs).summary()  # noqa: B023
                out[i] = {
                    "conditions": "prop3 (27)-(32)" if position else "prop6 (46)-(48)",
                    "psi1": psi1,
                    "B": float(cols[6][j]),
                    "margin": d["margin"],
                    "certified": d["certified"],
                    "binding": d["binding"],
                }
    return out


def cell_summaries(cfg: SweepConfig, data: dict, psi1: float | None = None, partial: bool = False) -> list:
    """One dict per cell (cell order) from the sweep's per-sample ``data`` (global index order):
    :func:`~geoquad_jax.basin.summarize` of the cell's samples under the cell's config, reduced
    to what ``sweep.json`` stores (see the module docstring).  ``partial``: data of an
    unfinished sweep; the cells not all of whose samples are there are marked ``"missing"``."""
    from ..certificates import REGIONS
    from ._analysis import summarize, weighted_fraction

    n = cfg.samples_per_cell
    idx = np.asarray(data.get("index", ()), np.int64)
    if partial:  # the cells whose every sample is present (the others: {"cell", "values", "missing": True})
        if len(idx) and np.any(np.diff(idx) <= 0):
            raise ValueError("the sweep's data must be in global index order")
        counts = np.bincount(idx // n, minlength=cfg.n_cells) if len(idx) else np.zeros(cfg.n_cells, int)
        present = [c for c in range(cfg.n_cells) if counts[c] == n]
    else:
        if len(idx) != cfg.n_samples or not np.array_equal(idx, np.arange(cfg.n_samples)):
            raise ValueError(f"the sweep's data must hold every global index 0..{cfg.n_samples - 1} in order")
        present = list(range(cfg.n_cells))
    psi1 = cfg.base.psi1 if psi1 is None else psi1
    results = {c: _cell_result(cfg, data, c) for c in present}
    certs = dict(zip(present, gain_certificates([results[c] for c in present], psi1)))
    out = []
    for c in range(cfg.n_cells):
        if c not in results:
            out.append({"cell": c, "indices": [c * n, (c + 1) * n - 1], "values": cfg.cell_values(c), "missing": True})
            continue
        r = results[c]
        s = summarize(r, psi1=psi1, gain_cert=certs[c])
        cls = np.asarray(r.data["cls"])
        w = np.asarray(r.data["weight"], float)
        k, p = r.config.gains, r.config.params
        gc = s.get("gain_certificate")
        mode = cfg.mode
        if mode == "attitude":  # Prop. 1 asks only kR, kOmega > 0 of the gains
            gains_cert = {"prop1": bool(np.all(np.asarray(k.kR) > 0) and np.all(np.asarray(k.kOmega) > 0))}
        else:
            prop = "prop3" if mode == "position" else "prop6"
            gains_cert = {prop: bool(gc.get("certified", False)) if gc else False}
        regions = {
            name: {
                key: s["regions"][name][key]
                for key in (
                    "certified",
                    "certified_mass",
                    "certified_converged",
                    "n_certified_failing",
                    "n_certified_diverged_or_nonfinite",
                )
            }
            for name in REGIONS[mode]
        }
        out.append(
            {
                "cell": c,
                "indices": [c * n, (c + 1) * n - 1],
                "values": cfg.cell_values(c),
                "m": float(np.asarray(p.m)),
                "gains": _gain_record(k),
                "motor_limit": r.config.motor_limit,
                "n": s["n"],
                "counts": s["counts"],
                "fractions": {name: weighted_fraction(cls == i, w)[0] for i, name in enumerate(CLASS_NAMES)},
                "converged_fraction": s["converged_fraction"],
                "converged_fraction_wilson": list(s["converged_fraction_wilson"]),
                "n_eff": s["n_eff"],
                "t_conv_median": s["t_conv_median"],
                "t_conv_p95": s["t_conv_p95"],
                "gains_certified": gains_cert,
                "gain_certificate": gc,
                "regions": regions,
            }
        )
        if "J_scale" in cfg.names:  # (otherwise the base vehicle's, in the document's "vehicle")
            out[-1]["J"] = np.asarray(p.J, float).tolist()
    return out


# --------------------------------------------------------------------------------------
# the run


@dataclass
class SweepResult:
    """A finished sweep: ``config``, the underlying ``study`` (a StudyResult over every global
    index), ``cells`` (:func:`cell_summaries`), ``document`` (what ``sweep.json`` holds) and the
    ``paths`` written."""

    config: SweepConfig
    study: Any
    cells: list
    document: dict
    paths: list = field(default_factory=list)

    def fraction_grid(self, key: str = "converged_fraction") -> np.ndarray:
        """A per-cell number as an array of the grid's shape."""
        vals = [np.nan if c.get("missing") or c[key] is None else c[key] for c in self.cells]
        return np.asarray(vals, float).reshape(self.config.shape)


def _document(cfg: SweepConfig, cells: list, vehicle: dict, study, marks: dict, command_line, psi1) -> dict:
    from ._analysis import _omega_range

    base = cfg.base
    b = base.to_dict()
    t = getattr(study, "timing", None) or {}
    doc = {
        "format": FORMAT,
        "version": 1,
        "mode": cfg.mode,
        "axes": [{"name": n, "unit": AXES[_axis_name(n)[0]], "values": list(v)} for n, v in cfg.axes],
        "shape": list(cfg.shape),
        "n_cells": cfg.n_cells,
        "samples_per_cell": cfg.samples_per_cell,
        "common_random_numbers": "sample i of every cell starts from the same initial condition (seed, index i)",
        "seed": base.seed,
        "t_final": base.t_final,
        "dt": base.dt,
        "n_steps": base.n_steps,
        "integrator": base.integrator,
        "dtype": base.dtype,
        "sampling": base.sampling,
        "omega_range": _omega_range(base),
        "psi1": base.psi1 if psi1 is None else psi1,
        "vehicle": vehicle,
        "command": b["command"],
        "command_fingerprint": b["command_fingerprint"],
        "command_line": command_line,
        "config": cfg.to_dict(),
        "marks": marks,
        "programs": len(dict.fromkeys(cfg.limits())),
        "cells": cells,
    }
    if t.get("run_s"):
        doc["timing"] = {
            k: t[k] for k in ("compile_s", "run_s", "write_s", "chunks", "samples", "chunks_intact") if k in t
        }
        doc["timing"]["vehicle_steps_per_s"] = t["samples"] * base.n_steps / t["run_s"]
    return doc


def default_marks(cfg: SweepConfig, label: str = "base config") -> dict:
    """``{label: {axis: value}}``: where the base config (its vehicle's gains, mass, J_scale = 1
    and rotor limit) sits on the grid's axes (an axis it has no value on is left out)."""
    vals = {}
    for name in cfg.names:
        base, ax = _axis_name(name)
        if base in GAIN_AXES:
            a = np.asarray(getattr(cfg.base.gains, base), float)
            vals[name] = float(a if a.ndim == 0 else a[ax[0] if ax else 0])
        elif base == "m":
            vals[name] = float(np.asarray(cfg.base.params.m))
        elif base == "J_scale":
            vals[name] = 1.0
        elif cfg.base.motor_limit is not None:
            vals[name] = float(cfg.base.motor_limit)
    return {label: vals}


def sweep(
    base: BasinConfig,
    grid,
    out: str | None = None,
    *,
    log: bool = False,
    resume: bool = False,
    overwrite: bool = False,
    chunk_size: int | None = None,
    progress: bool = True,
    devices=None,
    micro_batch: int | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
    max_chunks: int | None = None,
    vehicle: dict | None = None,
    marks: dict | None = None,
    plots: bool = True,
    formats=("png",),
    command_line: str | None = None,
    psi1: float | None = None,
) -> SweepResult:
    """Run (or resume) a sweep of basin studies over ``grid`` and write its atlas.

    Args:
      base: the BasinConfig of every cell (``n_samples``: samples per cell; seed, horizon,
        command, tolerances, params, gains, rotor limit).
      grid: ``{name: values}``, ``[(name, values), ...]`` or specs ``["kR=1:30:20", "kOmega=0.5,1,2"]``
        (``log``: the ``START:STOP:N`` specs geometrically spaced); names in :data:`AXES`.
      out: the folder (chunks + manifest as a basin study, then ``sweep.json`` and ``atlas.png``);
        None: in memory.  ``resume``, ``overwrite``, ``chunk_size`` (default: 4096; on resume the folder's),
        ``progress``, ``devices``, ``micro_batch``, ``process_index``, ``process_count``,
        ``max_chunks``: as :func:`~geoquad_jax.basin.run_study` (a resume of a folder that holds
        another grid or base config is refused).
      vehicle: the base vehicle's record for the artifacts (default: built from ``base``).
      marks: ``{label: {axis name: value}}`` points to mark on the atlas (default: the base
        config's own values, :func:`default_marks`).
      plots, formats: write ``atlas`` in these formats (``png``, ``pdf``, ``svg``).
      command_line: the command that ran it (recorded).  psi1: of Props. 3 / 6 (default: base's).

    Returns a :class:`SweepResult` (its ``cells`` and ``document`` empty while the study is
    incomplete, e.g. under ``max_chunks`` or with several processes).
    """
    from ..vehicles import record
    from ._runner import run_study

    if isinstance(grid, (list, tuple)) and log:
        grid = [parse_grid(g, log=True) if isinstance(g, str) else g for g in grid]
    elif isinstance(grid, str):
        grid = [parse_grid(grid, log=log)]
    cfg = SweepConfig(base=base, axes=grid)
    if vehicle is None:
        vehicle = record(base.params, base.gains, base.motor_limit)
    study = run_study(
        cfg,
        out,
        resume=resume,
        overwrite=overwrite,
        chunk_size=chunk_size,  # None: the folder's on resume, else DEFAULT_CHUNK
        progress=progress,
        devices=devices,
        micro_batch=micro_batch,
        process_index=process_index,
        process_count=process_count,
        max_chunks=max_chunks,
        vehicle=vehicle,
    )
    res = SweepResult(config=cfg, study=study, cells=[], document={})
    if study.n != cfg.n_samples:
        return res
    return _finish(
        res, vehicle, default_marks(cfg) if marks is None else marks, out, plots, formats, command_line, psi1
    )


def write_document(path: str, doc: dict):
    """Write a sweep document as strict JSON (``geoquad_jax._jsonio.to_json``: non-finite numbers
    null, named in ``nonfinite_values``), atomically, indented except ``cells``: one line per
    cell (a 400-cell atlas stays a readable, diffable file)."""
    from .._jsonio import to_json
    from ._store import atomic_write

    clean = to_json(doc)
    cells = clean.pop("cells", [])
    nonfinite = clean.pop("nonfinite_values")
    head = json.dumps(clean, indent=2, allow_nan=False)
    body = ",\n".join("    " + json.dumps(c, allow_nan=False) for c in cells)
    text = f'{head[:-2]},\n  "cells": [\n{body}\n  ],\n  "nonfinite_values": {json.dumps(nonfinite)}\n}}\n'
    json.loads(text)  # (it parses back)
    atomic_write(path, text.encode())


def _finish(res, vehicle, marks, out, plots, formats, command_line, psi1, partial=False):
    cfg = res.config
    res.cells = cell_summaries(cfg, res.study.data, psi1=psi1, partial=partial)
    res.document = _document(cfg, res.cells, vehicle, res.study, marks, command_line, psi1)
    if out is not None:
        path = os.path.join(out, SWEEP_FILE)
        write_document(path, res.document)
        res.paths.append(path)
        if plots:
            from ._atlas import plot_atlas

            res.paths += plot_atlas(res.document, os.path.join(out, ATLAS_FILE), formats=formats)
    return res


def load_sweep(
    out: str, command=None, write: bool = False, formats=("png",), allow_partial: bool = False
) -> SweepResult:
    """Read a sweep folder back (every chunk verified, as :func:`~geoquad_jax.basin.load_study`)
    and recompute its per-cell statistics; ``document``: the stored ``sweep.json`` if present
    (else rebuilt).  ``write``: (re)write ``sweep.json`` and the atlas from the chunks (e.g.
    after a multi-process sweep, whose processes each return before the grid is complete).
    ``allow_partial``: a sweep still running or interrupted (its finished cells; the others
    ``"missing"`` in ``cells`` and blank on the atlas)."""
    import warnings

    from ._runner import load_study

    with warnings.catch_warnings():
        if allow_partial:
            warnings.filterwarnings("ignore", message="load_study: .* bad chunk")
        study = load_study(out, command=command, allow_partial=allow_partial)
    cfg = study.config
    if not isinstance(cfg, SweepConfig):
        raise ValueError(f"{out!r} holds a basin study, not a sweep (load it with basin.load_study)")
    res = SweepResult(config=cfg, study=study, cells=[], document={})
    path = os.path.join(out, SWEEP_FILE)
    stored = None
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            stored = json.load(f)
    vehicle = study.manifest.get("vehicle")
    marks = (stored or {}).get("marks") or default_marks(cfg)
    cmd = (stored or {}).get("command_line")
    res = _finish(res, vehicle, marks, None, False, formats, cmd, None, partial=allow_partial)
    if stored is not None and not write:
        res.document = stored
    elif write:
        from ._atlas import plot_atlas

        if stored is not None and "timing" in stored:  # the run's own timing (not the re-reading's)
            res.document["timing"] = stored["timing"]
        write_document(path, res.document)
        res.paths = [path] + plot_atlas(res.document, os.path.join(out, ATLAS_FILE), formats=formats)
    return res
