"""Print the Markdown tables of docs/atlas.md from the committed sweep.json artifacts (run from
the repository root: ``python docs/results/atlas/atlas_tables.py``).  Nothing is typed in:
every number is read from docs/results/atlas/*/sweep.json."""

import json
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))


def load(name):
    with open(os.path.join(HERE, name, "sweep.json"), encoding="utf-8") as f:
        return json.load(f)


def _f(v, nd=3):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def cell_row(doc, c, note=""):
    vals = ", ".join(f"{k} = {v:.3g}" for k, v in c["values"].items())
    lo, hi = c["converged_fraction_wilson"]
    fr = c["fractions"]
    return (
        f"| {c['cell']} | {vals} | {_f(c['converged_fraction'])} [{_f(lo)}, {_f(hi)}] | {_f(fr['not converged'])} | "
        f"{_f(fr['fell'])} | {_f(fr['diverged'] + fr['non-finite'])} | {_f(c['t_conv_median'], 2)} | "
        f"{_f(c['t_conv_p95'], 2)} | {note} |"
    )


def nearest(doc, point):
    names = [a["name"] for a in doc["axes"]]

    def dist(c):
        return sum(math.log(c["values"][n] / point[n]) ** 2 for n in names if n in point)

    return min((c for c in doc["cells"] if not c.get("missing")), key=dist)


def table(name):
    doc = load(name)
    names = [a["name"] for a in doc["axes"]]
    out = [
        f"`{name}`: {doc['mode']} mode, {' x '.join(str(s) for s in doc['shape'])} cells ({', '.join(names)}) x "
        f"{doc['samples_per_cell']} samples, t_final = {doc['t_final']:g} s, dt = {doc['dt']:g} s, {doc['integrator']}, "
        f"{doc['dtype']}, {doc['omega_range']}; {doc['vehicle']['label']}.",
        "",
        f"Command: `{doc['command_line']}`",
        "",
        "| cell | values | converged [95% Wilson] | not converged | fell | diverged/non-finite | t_conv median [s] | "
        "t_conv p95 [s] | |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ranked = sorted((c for c in doc["cells"] if not c.get("missing")), key=lambda c: -(c["converged_fraction"] or 0.0))
    for i, c in enumerate(ranked[:5]):
        out.append(cell_row(doc, c, "best" if i == 0 else f"#{i + 1}"))
    out.append(cell_row(doc, ranked[-1], "worst"))
    for label, point in (doc.get("marks") or {}).items():
        c = nearest(doc, point)
        where = ", ".join(f"{k} = {v:.4g}" for k, v in point.items())
        out.append(cell_row(doc, c, f"nearest to {label} ({where})"))
    key = {"attitude": "prop1", "position": "prop3", "velocity": "prop6"}[doc["mode"]]
    cert = sum(bool(c.get("gains_certified", {}).get(key)) for c in doc["cells"])
    cells = [c for c in doc["cells"] if not c.get("missing")]
    slow = sum(any(r["n_certified_failing"] > 0 for r in c["regions"].values()) for c in cells)
    hard = sum(any(r["n_certified_diverged_or_nonfinite"] > 0 for r in c["regions"].values()) for c in cells)
    out += [
        "",
        f"Cells whose gains {key} certifies: {cert} of {doc['n_cells']}; cells in which a sample that started in a "
        f"certified region did not converge by t_final: {slow}; in which one diverged, fell or went non-finite: {hard}.",
    ]
    if doc["mode"] == "attitude":
        masses = [c["regions"]["prop1"]["certified_mass"] for c in cells]
        out.append(f"Fraction of the samples inside Prop. 1's region per cell: {min(masses):.3f} to {max(masses):.3f}.")
    else:
        ms = [(c["gain_certificate"] or {}).get("margin") for c in cells]
        ms = [m for m in ms if m is not None]
        if ms:
            out.append(f"Prop. 3/6 margin over the grid: {min(ms):.3g} to {max(ms):.3g} (certified where > 0).")
    t = doc.get("timing")
    if t:
        out.append(
            f"Timing recorded in sweep.json: compile {t['compile_s']:.0f} s, rollouts {t['run_s']:.0f} s for "
            f"{t['samples']} rollouts = {t['vehicle_steps_per_s']:.3g} vehicle-steps/s ({doc['programs']} program(s))."
        )
    return "\n".join(out)


def main():
    for name in sorted(d for d in os.listdir(HERE) if os.path.exists(os.path.join(HERE, d, "sweep.json"))):
        print(table(name))
        print()


if __name__ == "__main__":
    main()
