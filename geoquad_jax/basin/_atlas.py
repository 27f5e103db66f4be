"""The atlas figure of a sweep (matplotlib, Agg), drawn from its ``sweep.json`` document.

* two axes: a heatmap of the converged fraction over the grid (cell edges at the midpoints,
  log axes for geometric grids), the marks (the base config's / vehicle's gains, tuned gains)
  as stars, and the certified-gain boundary: the zero contour of the Prop. 3 (position) or
  Prop. 6 (velocity) margin, with the certified side hatched; in attitude mode, where Prop. 1
  certifies every kR, kOmega > 0, contours of the fraction of the sampled initial conditions
  inside Prop. 1's region (eq. 13) instead, and an x on every cell in which a sample started
  inside a certified region and did not converge (under a rotor limit the propositions, which
  assume unsaturated inputs, do not apply);
* one axis: the converged fraction with its 95 % Wilson band, the fractions of the other
  classes, the marks as vertical lines and the certified range shaded;
* more axes: one heatmap of the first two per combination of the others (at most 16 panels).
"""

from __future__ import annotations

import itertools
import textwrap

import numpy as np

__all__ = ["plot_atlas"]

_MAX_PANELS = 16


def _is_geometric(v) -> bool:
    v = np.asarray(v, float)
    if len(v) < 3 or np.any(v <= 0):
        return False
    r = np.diff(np.log(v))
    d = np.diff(v)
    return bool(np.allclose(r, r[0], rtol=1e-6) and not np.allclose(d, d[0], rtol=1e-6))


def _edges(v, log: bool) -> np.ndarray:
    v = np.asarray(v, float)
    if len(v) == 1:
        return np.array([v[0] / 1.1, v[0] * 1.1]) if log or v[0] > 0 else np.array([v[0] - 0.5, v[0] + 0.5])
    t = np.log(v) if log else v
    mid = 0.5 * (t[1:] + t[:-1])
    e = np.concatenate([[t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _label(doc, i) -> str:
    a = doc["axes"][i]
    return f"{a['name']} [{a['unit']}]"


def _cert_key(doc):
    return {"attitude": "prop1", "position": "prop3", "velocity": "prop6"}[doc["mode"]]


def _title(doc, width=110) -> str:
    v = doc.get("vehicle") or {}
    from ..vehicles import describe

    head = (
        f"stability atlas: {doc['mode']} mode, {doc['n_cells']} cells x {doc['samples_per_cell']} samples "
        f"(common random numbers), t_final={doc['t_final']:g} s, dt={doc['dt']:g} s, {doc['integrator']}, "
        f"{doc['dtype']}, {doc['omega_range']}"
    )
    lines = textwrap.wrap(head, width)
    if v.get("label"):
        lines += textwrap.wrap("off the grid: " + describe(v), width)
    return "\n".join(lines)


def _grids(doc):
    shape = tuple(doc["shape"])
    cells = [_BLANK if c.get("missing") else c for c in doc["cells"]]  # (a partial sweep: blank cells)
    frac = np.asarray([np.nan if c["converged_fraction"] is None else c["converged_fraction"] for c in cells], float)
    key = _cert_key(doc)
    if doc["mode"] == "attitude":
        cert = np.asarray([c["regions"].get("prop1", {}).get("certified_mass", np.nan) for c in cells], float)
    else:
        g = [c.get("gain_certificate") or {} for c in cells]
        cert = np.asarray([-np.inf if x.get("margin") is None else x["margin"] for x in g], float)
    certified = np.asarray([bool(c["gains_certified"].get(key)) for c in cells])
    fails = np.asarray([any(r["n_certified_diverged_or_nonfinite"] > 0 for r in c["regions"].values()) for c in cells])
    return frac.reshape(shape), cert.reshape(shape), certified.reshape(shape), fails.reshape(shape)


_BLANK = {
    "converged_fraction": None,
    "converged_fraction_wilson": [np.nan, np.nan],
    "fractions": {},
    "gains_certified": {},
    "regions": {},
}


def _log_axis(axis, set_scale, log: bool):
    if not log:
        return
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    set_scale("log")
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def _heatmap(ax, doc, frac, cert, certified, fails, cmap):
    xv, yv = doc["axes"][0]["values"], doc["axes"][1]["values"]
    # rows: the first axis on x, the second on y
    xlog, ylog = _is_geometric(xv), _is_geometric(yv)
    xe, ye = _edges(xv, xlog), _edges(yv, ylog)
    im = ax.pcolormesh(xe, ye, frac.T, cmap=cmap, vmin=0.0, vmax=1.0, shading="flat")
    _log_axis(ax.xaxis, ax.set_xscale, xlog)
    _log_axis(ax.yaxis, ax.set_yscale, ylog)
    X, Y = np.meshgrid(np.asarray(xv, float), np.asarray(yv, float), indexing="ij")
    if doc["mode"] == "attitude":
        if len(xv) > 1 and len(yv) > 1 and np.nanmax(cert) > np.nanmin(cert):
            levels = [lv for lv in (0.1, 0.25, 0.5, 0.75, 0.9) if np.nanmin(cert) < lv < np.nanmax(cert)]
            if levels:
                cs = ax.contour(X, Y, cert, levels=levels, colors="white", linewidths=0.9, linestyles="--")
                ax.clabel(cs, fmt=lambda v: f"Prop. 1: {v:.0%}", fontsize=7)
    elif len(xv) > 1 and len(yv) > 1:
        m = np.where(np.isfinite(cert), cert, np.nanmin(np.where(np.isfinite(cert), cert, 0.0)) - 1.0)
        if m.max() > 0 > m.min():
            ax.contour(X, Y, m, levels=[0.0], colors="white", linewidths=1.6)
        if certified.any():
            ax.contourf(X, Y, certified.astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
    if fails.any():
        ax.plot(X[fails], Y[fails], "x", color="red", ms=4, mew=0.8, ls="none")
    for i, (label, vals) in enumerate((doc.get("marks") or {}).items()):
        names = (doc["axes"][0]["name"], doc["axes"][1]["name"])
        if all(n in vals for n in names):
            ax.plot(
                vals[names[0]],
                vals[names[1]],
                marker="*oDsP"[i % 5],
                ms=(15, 9, 7, 7, 7)[min(i, 4)],  # (later marks smaller: marks close together stay visible)
                mec="black",
                mfc=("white", "orange", "cyan", "magenta", "yellow")[i % 5],
                ls="none",
                label=label,
            )
    return im


def _legend_note(doc) -> str:
    if doc["mode"] == "attitude":
        note = "dashed: fraction of samples inside Prop. 1's region (eq. 13; every kR, kOmega > 0 is certified)"
    else:
        p = "Prop. 3 (27)-(32)" if doc["mode"] == "position" else "Prop. 6 (46)-(48)"
        note = f"white line: {p} margin = 0; hatched: gains certified at psi1 = {doc['psi1']:g}"
    note += "; x: a sample that started in a certified region diverged, fell or went non-finite"
    if (doc.get("vehicle") or {}).get("motor_limit") is not None or any(
        a["name"] == "motor_limit" for a in doc["axes"]
    ):
        note += " (the propositions assume unsaturated rotors)"
    return note


def plot_atlas(doc: dict, path: str, formats=("png",), dpi: int = 110) -> list:
    """Draw the atlas of a ``sweep.json`` document into ``path`` (extension replaced by each
    of ``formats``, ``geoquad_jax.plots.save_figure``); returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plots import save_figure

    shape = tuple(doc["shape"])
    frac, cert, certified, fails = _grids(doc)
    cmap = plt.get_cmap("viridis")
    if len(shape) == 1:
        fig, ax = plt.subplots(figsize=(8, 6))
        _curves(ax, doc, frac, certified, fails)
        ncol, nrow = 1, 1
    else:
        rest = list(itertools.product(*[range(s) for s in shape[2:]]))
        shown = rest[:_MAX_PANELS]
        ncol = min(4, len(shown))
        nrow = -(-len(shown) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(8.0 * ncol, 6.4 * nrow), squeeze=False)
        im = None
        for k, r in enumerate(shown):
            ax = axes[k // ncol][k % ncol]
            sl = (slice(None), slice(None)) + tuple(r)
            im = _heatmap(ax, doc, frac[sl], cert[sl], certified[sl], fails[sl], cmap)
            ax.set_xlabel(_label(doc, 0))
            ax.set_ylabel(_label(doc, 1))
            if r:
                ax.set_title(
                    ", ".join(
                        f"{doc['axes'][2 + j]['name']} = {doc['axes'][2 + j]['values'][i]:.4g}" for j, i in enumerate(r)
                    ),
                    fontsize=9,
                )
            if k == 0 and (doc.get("marks") or {}):
                ax.legend(loc="best", fontsize=8, framealpha=0.8)
        for k in range(len(shown), nrow * ncol):
            axes[k // ncol][k % ncol].axis("off")
        fig.subplots_adjust(top=0.86 if nrow == 1 else 0.92, bottom=0.15 if nrow == 1 else 0.08)
        cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.9)
        cb.set_label("converged fraction")
        if len(rest) > len(shown):
            fig.text(0.01, 0.01, f"first {len(shown)} of {len(rest)} panels shown (see sweep.json)", fontsize=8)
    width = 95 * ncol
    missing = sum(bool(c.get("missing")) for c in doc["cells"])
    title = _title(doc, width) + (
        f"\nPARTIAL: {missing} of {doc['n_cells']} cells not computed yet (blank)" if missing else ""
    )
    fig.suptitle(title, fontsize=9)
    if len(shape) == 1:
        fig.subplots_adjust(top=0.86, bottom=0.15)
    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(_legend_note(doc), int(width * 1.15))), fontsize=7.5)
    out = save_figure(fig, path, formats=formats, dpi=dpi)
    plt.close(fig)
    return out


def _curves(ax, doc, frac, certified, fails):
    a = doc["axes"][0]
    x = np.asarray(a["values"], float)
    cells = [_BLANK if c.get("missing") else c for c in doc["cells"]]
    lo = np.asarray([c["converged_fraction_wilson"][0] for c in cells], float)
    hi = np.asarray([c["converged_fraction_wilson"][1] for c in cells], float)
    ax.fill_between(x, lo, hi, color="C0", alpha=0.25, label="95% Wilson band")
    ax.plot(x, frac, "o-", color="C0", label="converged")
    for i, name in enumerate(("not converged", "diverged", "fell", "non-finite")):
        f = np.asarray([c["fractions"].get(name, 0.0) for c in cells], float)
        if np.any(f > 0):
            ax.plot(x, f, ".--", color=f"C{i + 1}", lw=1, label=name)
    _log_axis(ax.xaxis, ax.set_xscale, _is_geometric(x))
    if doc["mode"] == "attitude":
        mass = np.asarray([c["regions"].get("prop1", {}).get("certified_mass", np.nan) for c in cells], float)
        ax.plot(x, mass, ":", color="k", lw=1, label="inside Prop. 1 region (eq. 13)")
    elif certified.any():
        e = _edges(x, _is_geometric(x))
        for i in np.nonzero(certified)[0]:
            ax.axvspan(e[i], e[i + 1], color="0.85", zorder=0, lw=0)
        ax.plot([], [], "s", color="0.85", label="gains certified")
    if fails.any():
        ax.plot(x[fails], frac[fails], "x", color="red", ms=7, ls="none", label="a certified sample diverged or fell")
    for i, (label, vals) in enumerate((doc.get("marks") or {}).items()):
        if a["name"] in vals:
            ax.axvline(vals[a["name"]], color=f"C{5 + i}", ls="-.", lw=1.2, label=label)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(_label(doc, 0))
    ax.set_ylabel("fraction of samples")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
