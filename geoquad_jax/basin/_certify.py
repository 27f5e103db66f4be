"""Initial-condition regions certified by Propositions 1, 3, 4, 6 and 7.

These are membership tests on (Psi(R(0), R_c(0)), ||e_Omega(0)||) only, with R_c = R_d in
attitude mode.  They do not check the gain conditions the position and velocity
propositions also require ((27)-(32) for Prop. 3, (46)-(48) for Prop. 6); those are
separate gain certificates (``geoquad_jax.certificates``).  With c = 2 kR / lambda_max(J):

* Prop. 1 (attitude mode), eqs. (12)-(13):  Psi < 2  and  ||e_Omega||^2 < c (2 - Psi).
* Prop. 3 (position mode), eqs. (26), (33): Psi < psi1 < 1  and  ||e_Omega||^2 < c (psi1 - Psi).
* Prop. 4 (position mode), eqs. (34)-(35): 1 <= Psi < 2  and  ||e_Omega||^2 < c (2 - Psi).
* Prop. 6 (velocity mode), eqs. (45), (49): as Prop. 3 with the velocity-mode R_c.
* Prop. 7 (velocity mode), eqs. (50)-(51): as Prop. 4 with the velocity-mode R_c.

(Reading of "psi1 < Psi(R(0), R_c(0)) < 1" as Psi(0) < psi1 < 1: READING-NOTES.md.)
A diagonal kR (length 3) is reduced to its smallest entry, which keeps the region
conservative: kR Psi >= min(kR) Psi in the Lyapunov function's lower bound.
"""

from __future__ import annotations

import numpy as np

__all__ = ["REGIONS", "certified_regions", "prop1_omega_bound"]

# the regions each mode reports; "union" is the almost-global combination Prop. 3 | Prop. 4
REGIONS = {
    "attitude": ("prop1",),
    "position": ("prop3", "prop4", "prop3|prop4"),
    "velocity": ("prop6", "prop7", "prop6|prop7"),
}


def prop1_omega_bound(psi, lam_max, kR):
    """The largest ||e_Omega(0)|| allowed by eq. (13): ``sqrt(2 kR (2 - Psi) / lambda_max(J))``."""
    return np.sqrt(np.maximum(2.0 * kR * (2.0 - np.asarray(psi, float)) / lam_max, 0.0))


def certified_regions(mode: str, psi0, eomega0, lam_max: float, kR, psi1: float) -> dict:
    """Boolean arrays: for each region of ``REGIONS[mode]``, which samples start inside it.

    psi0: Psi(R(0), R_c(0));  eomega0: ||e_Omega(0)||;  lam_max: lambda_max(J);
    kR: attitude gain (scalar, or length 3: its minimum is used);  psi1: in (0, 1).
    """
    if mode not in REGIONS:
        raise ValueError(f"mode must be one of {sorted(REGIONS)}, got {mode!r}")
    if not 0.0 < psi1 < 1.0:
        raise ValueError(f"psi1 must be in (0, 1), got {psi1}")
    psi = np.asarray(psi0, np.float64)
    w2 = np.asarray(eomega0, np.float64) ** 2
    kR = float(np.min(np.asarray(kR, np.float64)))
    c = 2.0 * kR / float(lam_max)
    almost = (psi < 2.0) & (w2 < c * (2.0 - psi))  # (12)-(13), (34)-(35), (50)-(51) without the lower bound
    local = (psi < psi1) & (w2 < c * (psi1 - psi))  # (26)+(33), (45)+(49)
    upper = almost & (psi >= 1.0)  # (34)-(35), (50)-(51)
    if mode == "attitude":
        return {"prop1": almost}
    if mode == "position":
        return {"prop3": local, "prop4": upper, "prop3|prop4": local | upper}
    return {"prop6": local, "prop7": upper, "prop6|prop7": local | upper}
