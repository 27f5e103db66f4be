"""Statistics of a basin study: class counts, Haar-weighted fractions with Wilson bands,
certified-region results (Props. 1, 3, 4, 6, 7), and a printed summary table.

Weighted fractions (stratified sampling) use the Haar importance weights w_i and the
Kish effective sample size n_eff = (sum w)^2 / sum w^2 in the Wilson interval.
Non-finite samples are counted, listed and excluded from every fraction.
"""

from __future__ import annotations

import math

import numpy as np

from ..certificates import REGIONS, certified_regions
from ._study import CLASS_NAMES, CONVERGED, DIVERGED, FELL, NONFINITE, NOT_CONVERGED, BasinConfig, early_rule

__all__ = [
    "wilson_interval",
    "weighted_fraction",
    "summarize",
    "summary_table",
    "write_summary",
    "binned_fraction",
    "vehicle_of",
    "SUMMARY_FILE",
]

SUMMARY_FILE = "summary.txt"


def vehicle_of(result) -> dict:
    """The record of the study's vehicle, gains and rotor limit (``geoquad_jax.vehicles.record``):
    the manifest's (which names where each value came from), else built from the config."""
    rec = (getattr(result, "manifest", None) or {}).get("vehicle")
    if isinstance(rec, dict) and isinstance(rec.get("label"), str):
        return rec
    from ..vehicles import record

    cfg = result.config
    return record(cfg.params, cfg.gains, cfg.motor_limit)


def wilson_interval(p, n, z: float = 1.96):
    """Wilson score interval for a proportion ``p`` from ``n`` (effective) trials -> (lo, hi)."""
    p = np.asarray(p, float)
    n = np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = 1.0 + z * z / n
        center = (p + z * z / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = np.where(n > 0, center - half, 0.0)
    hi = np.where(n > 0, center + half, 1.0)
    return np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)


def weighted_fraction(success, weight=None):
    """(fraction, n_eff) of ``success`` under weights (uniform if None).

    NaN (and n_eff 0) for an empty set only: weights that are not finite and >= 0, or that sum
    to 0 over a non-empty set, are a ValueError (a fraction of them would be NaN or wrong)."""
    s = np.asarray(success, bool)
    if s.size == 0:
        return float("nan"), 0.0
    w = np.ones(s.shape) if weight is None else np.asarray(weight, np.float64)
    if w.shape != s.shape or not np.all(np.isfinite(w) & (w >= 0)):
        raise ValueError(f"the sample weights must be finite and >= 0, one per sample (got {w.size} for {s.size})")
    sw = w.sum()
    if not sw > 0:
        raise ValueError(f"the sample weights of {s.size} samples sum to 0: no fraction can be formed")
    return float((w * s).sum() / sw), float(sw * sw / (w * w).sum())


def binned_fraction(x, success, weight, edges, z=1.96):
    """Per bin of ``x``: (fraction, lo, hi, count)."""
    x = np.asarray(x, float)
    k = np.clip(np.digitize(x, edges) - 1, 0, len(edges) - 2)
    nb = len(edges) - 1
    frac = np.full(nb, np.nan)
    neff = np.zeros(nb)
    count = np.zeros(nb, int)
    for b in range(nb):
        sel = k == b
        count[b] = int(sel.sum())
        if count[b]:
            frac[b], neff[b] = weighted_fraction(np.asarray(success)[sel], np.asarray(weight)[sel])
    lo, hi = wilson_interval(np.nan_to_num(frac), neff, z)
    return frac, lo, hi, count


_COMPUTE = "compute"


def summarize(result, psi1=None, max_list: int = 20, gain_cert=_COMPUTE) -> dict:
    """A dict of the study's statistics (see :func:`summary_table` for the printed form).
    ``gain_cert``: the :func:`gain_certificate` entry if already computed (a sweep computes
    its cells' in one batch)."""
    cfg = result.config
    d = result.data
    cls = np.asarray(d["cls"])
    idx = np.asarray(d["index"])
    finite = cls != NONFINITE
    w = np.asarray(d["weight"], float)
    n = len(cls)
    counts = {name: int((cls == c).sum()) for c, name in enumerate(CLASS_NAMES)}
    frac, neff = weighted_fraction(cls[finite] == CONVERGED, w[finite])
    lo, hi = wilson_interval(frac, neff)
    regions = certified_regions(
        cfg.mode, d["psi0"], d["eomega0"], cfg.lam_max, cfg.kR, cfg.psi1 if psi1 is None else psi1
    )
    reg = {}
    for name in REGIONS[cfg.mode]:
        # certified counts include non-finite samples (a certified sample that goes non-finite
        # is a failure to report); the fractions exclude them
        inside = np.asarray(regions[name])
        outside = ~inside & finite
        c_in = cls[inside]
        fail = inside & (cls != CONVERGED)
        fail_hard = inside & ((cls == DIVERGED) | (cls == NONFINITE) | (cls == FELL))
        f_out, n_out = weighted_fraction(cls[outside] == CONVERGED, w[outside])
        f_in, n_in = weighted_fraction(c_in[c_in != NONFINITE] == CONVERGED, w[inside & finite])
        reg[name] = {
            "certified": int(inside.sum()),
            "certified_nonfinite": int((c_in == NONFINITE).sum()),
            "certified_converged": int((c_in == CONVERGED).sum()),
            "certified_not_converged": int((c_in == NOT_CONVERGED).sum()),
            "certified_diverged": int((c_in == DIVERGED).sum()),
            "certified_fell": int((c_in == FELL).sum()),
            "certified_failing_indices": idx[fail][:max_list].tolist(),
            "certified_diverged_or_nonfinite_indices": idx[fail_hard][:max_list].tolist(),
            "n_certified_failing": int(fail.sum()),
            "n_certified_diverged_or_nonfinite": int(fail_hard.sum()),
            "certified_mass": weighted_fraction(inside, w)[0],
            "converged_fraction_inside": f_in,
            "outside": int(outside.sum()),
            "converged_fraction_outside": f_out,
            "converged_fraction_outside_wilson": tuple(float(v) for v in wilson_interval(f_out, n_out)),
        }
    tc = np.asarray(d["t_conv"], float)
    conv = cls == CONVERGED
    out = {
        "mode": cfg.mode,
        "vehicle": vehicle_of(result),
        "omega_range": _omega_range(cfg),
        "n": n,
        "t_final": cfg.t_final,
        "dt": cfg.dt,
        "dtype": cfg.dtype,
        "sampling": cfg.sampling,
        "counts": counts,
        "converged_fraction": frac,
        "converged_fraction_wilson": (float(lo), float(hi)),
        "n_eff": neff,
        "nonfinite_indices": idx[cls == NONFINITE][:max_list].tolist(),
        "diverged_indices": idx[cls == DIVERGED][:max_list].tolist(),
        "fell_indices": idx[cls == FELL][:max_list].tolist(),
        "bad_set": int(np.asarray(d["bad_set"]).sum()),
        "t_conv_median": float(np.median(tc[conv])) if conv.any() else float("nan"),
        "t_conv_p95": float(np.percentile(tc[conv], 95)) if conv.any() else float("nan"),
        "regions": reg,
        "psi1": cfg.psi1 if psi1 is None else psi1,
    }
    out["gain_certificate"] = gain_certificate(result, out["psi1"]) if gain_cert is _COMPUTE else gain_cert
    if "steps_run" in d and isinstance(cfg, BasinConfig):  # (chunks written before early decisions: no field)
        dec = np.asarray(d["decided_step"]) >= 0
        out["early_decisions"] = early_rule(cfg)[1]
        out["decided_early"] = int(dec.sum())
        out["steps_computed_fraction"] = float(
            np.sum(np.asarray(d["steps_run"], np.float64)) / (len(dec) * cfg.n_steps)
        )
    t = getattr(result, "timing", None) or {}
    if t.get("run_s"):
        out["samples_per_s"] = t["samples"] / t["run_s"]
        out["vehicle_steps_per_s"] = t["samples"] * cfg.n_steps / t["run_s"]  # the effective rate
    return out


def _omega_range(cfg) -> str:
    if cfg.omega_magnitudes is not None:
        return f"||Omega(0)|| in {{{', '.join(f'{w:g}' for w in cfg.omega_magnitudes)}}} rad/s"
    return f"||Omega(0)|| uniform on [0, {cfg.omega_max:g}] rad/s"


def gain_certificate(result, psi1) -> dict | None:
    """Prop. 3 (position) / Prop. 6 (velocity) gain conditions, (27)-(32) / (46)-(48), at
    ``psi1`` from :mod:`geoquad_jax.certificates` (None in attitude mode: Prop. 1 has no
    gain condition beyond kR, kOmega > 0).  B is the command's bound (25)/(44) over the
    horizon (times 1.01) and ||e_v(0)|| the largest over the samples."""
    cfg = result.config
    if cfg.mode == "attitude":
        return None
    try:
        import jax

        from .. import certificates as C
        from .._types import Gains, QuadParams

        with jax.enable_x64(True):
            p = QuadParams(**{k: jax.numpy.asarray(getattr(cfg.params, k)) for k in ("m", "J", "d", "c_tf", "g")})
            k = Gains(**{n: jax.numpy.asarray(getattr(cfg.gains, n)) for n in ("kx", "kv", "kR", "kOmega")})
            B = C.default_B(cfg.command, p, cfg.t_final)
            a_max = C.required_accel(cfg.command, cfg.t_final)  # the same grid: B > m (g - a_max)
            if cfg.mode == "position":
                ev0 = float(np.max(result.data["ev0"])) if len(result.data.get("ev0", [])) else 0.0
                cert = C.prop3_certificate(k, p, psi1=psi1, B=B, ev0_norm=ev0, accel_max=a_max)
                name = "prop3 (27)-(32)"
            else:
                cert = C.prop6_certificate(k, p, psi1=psi1, B=B, accel_max=a_max)
                name = "prop6 (46)-(48)"
            d = cert.summary()
        return {
            "conditions": name,
            "psi1": psi1,
            "B": float(B),
            "margin": d["margin"],
            "certified": d["certified"],
            "binding": d["binding"],
        }
    except Exception as err:  # noqa: BLE001 - the certificate is an optional extra
        return {"error": f"{type(err).__name__}: {err}"}


def summary_table(result, psi1=None) -> str:
    """The printed summary: class counts, converged fraction (Wilson 95%), per-region
    certified counts and outcomes, the converged fraction outside each region, rates."""
    s = summarize(result, psi1=psi1)
    lines = []
    lines.append(
        f"basin study: mode={s['mode']}  N={s['n']}  t_final={s['t_final']:g} s  dt={s['dt']:g} s  "
        f"{s['dtype']}  sampling={s['sampling']}  {s['omega_range']}"
    )
    from ..vehicles import source_lines

    lines.append(f"  {s['vehicle']['label']}")
    lines += [f"    {ln}" for ln in source_lines(s["vehicle"])]
    c = s["counts"]
    lines.append("  classes: " + "  ".join(f"{k}={v}" for k, v in c.items()) + f"  (bad set Psi(0)~2: {s['bad_set']})")
    cfg = result.config
    tx, tv = cfg.tracks
    tx, tv = tx and cfg.x_fall is not None, tv and cfg.v_fall is not None
    if tx or tv:
        what = " or ".join(
            t
            for t, on in (
                (f"||e_x|| > ||e_x(0)|| + {cfg.x_fall:g} m" if tx else "", tx),
                (f"||e_v|| > ||e_v(0)|| + {cfg.v_fall:g} m/s" if tv else "", tv),
            )
            if on
        )
        lines.append(f"  (fell: not converged and, at t_final, {what}: outside the workspace)")
    lo, hi = s["converged_fraction_wilson"]
    w = " (Haar-weighted)" if s["sampling"] == "stratified" else ""
    if math.isnan(s["converged_fraction"]):  # (NaN only for an empty set)
        lines.append(f"  converged fraction{w}: - (no finite sample)")
    else:
        lines.append(f"  converged fraction{w}: {s['converged_fraction']:.4f}  [95% Wilson {lo:.4f}, {hi:.4f}]")
    if not math.isnan(s["t_conv_median"]):
        lines.append(f"  convergence time: median {s['t_conv_median']:.3f} s, 95th percentile {s['t_conv_p95']:.3f} s")
    if s["nonfinite_indices"]:
        lines.append(f"  non-finite sample indices (replay): {s['nonfinite_indices']}")
    hdr = f"  {'region':<12} {'certified':>9} {'mass':>7} {'conv':>7} {'not-yet':>7} {'div/fell/nan':>12} {'outside':>8} {'conv.frac.outside':>18}"
    note = "Prop. 1 needs only kR, kOmega > 0" if s["mode"] == "attitude" else "gain conditions: see the last line"
    if result.config.motor_limit is not None:
        note += f"; motor limit {result.config.motor_limit:g} N: the propositions assume unsaturated inputs"
    lines.append(f"  certified regions (psi1 = {s['psi1']:g}; initial-condition tests; {note}):")
    lines.append(hdr)
    for name, r in s["regions"].items():
        lo, hi = r["converged_fraction_outside_wilson"]
        fo = r["converged_fraction_outside"]
        fo_s = "   -" if math.isnan(fo) else f"{fo:.4f} [{lo:.3f},{hi:.3f}]"
        lines.append(
            f"  {name:<12} {r['certified']:>9d} {r['certified_mass']:>7.4f} {r['certified_converged']:>7d} "
            f"{r['certified_not_converged']:>7d} {r['n_certified_diverged_or_nonfinite']:>12d} {r['outside']:>8d} {fo_s:>18}"
        )
        if r["n_certified_diverged_or_nonfinite"]:
            lines.append(
                f"    !! {r['n_certified_diverged_or_nonfinite']} certified samples diverged, fell or went non-finite: a bug or a "
                f"finding; replay indices {r['certified_diverged_or_nonfinite_indices']}"
            )
        elif r["certified_not_converged"]:
            lines.append(
                f"    certified but not yet converged at t_final (horizon/tolerance, not a violation): indices "
                f"{r['certified_failing_indices']}"
            )
    g = s.get("gain_certificate")
    if g and "margin" in g:
        verdict = "hold" if g["certified"] else "do NOT hold: the region is not certified for these gains"
        lines.append(
            f"  gain conditions {g['conditions']} at psi1={g['psi1']:g}, B={g['B']:.4g}: margin {g['margin']:.4g} -> "
            f"{verdict}"
        )
    if "early_decisions" in s:
        lines.append(
            f"  early decisions {s['early_decisions']}: {s['decided_early']} samples decided converged before "
            f"t_final; {100.0 * s['steps_computed_fraction']:.1f} % of the samples x {result.config.n_steps} "
            "vehicle-steps computed"
        )
    if "samples_per_s" in s:
        lines.append(
            f"  rate: {s['samples_per_s']:.1f} samples/s = {s['vehicle_steps_per_s']:.3g} vehicle-steps/s "
            "(samples x horizon steps / run time)"
        )
    return "\n".join(lines)


def write_summary(result, out_dir: str, psi1=None) -> str:
    """Write :func:`summary_table` to ``out_dir/summary.txt`` (atomically); the one writer of
    that file (``run_study(..., out=DIR)`` and ``geoquad basin`` call it).  Returns the path."""
    import os

    from ._store import atomic_write

    path = os.path.join(out_dir, SUMMARY_FILE)
    atomic_write(path, (summary_table(result, psi1=psi1) + "\n").encode())
    return path
