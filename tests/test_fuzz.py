"""Property-based fuzzing of the input contract of issue 11 ("a suite that keeps it so").

Properties (the numbers of the issue's contract):

1. Boundary: every invalid input to ``simulate`` / ``simulate_batch`` raises a ValueError or
   TypeError with a non-empty message, BEFORE anything is traced or compiled.  The
   tests patch the two entry points of compilation (``_simulate._simulate`` and
   ``_batch.run_batched``) with a sentinel: an invalid input that passes validation hits
   the sentinel and is reported as a violation (and costs no compile).  For
   ``simulate_batch`` the bad value sits in a random vehicle, not only vehicle 0.
2. Flags: inside a traced batch (``jax.jit(jax.vmap(simulate))``) each invalid sample carries
   the flag bit that says why (FLAG_BAD_INITIAL_R, FLAG_BAD_PARAMS, FLAG_BAD_GAINS,
   FLAG_NONFINITE, FLAG_BAD_COMMAND); samples the boundary accepts carry none of the
   input bits.
3. Finite or flagged: every output (state, f, M, ex, ev, eR, eOmega, Psi, Rc, Omegac,
   Omegac_dot) of every sample at every time is finite, or ``flags[n]`` is non-zero; a
   sample whose state went non-finite is frozen from then on.
4. Independence: valid samples of a mixed batch equal the same samples with the invalid
   neighbours replaced, and equal ``simulate`` alone (float64, 1e-12 relative).
5. Layouts: ``simulate_batch(layout="soa")`` and ``layout="vmap"`` agree on flags exactly
   and on finite states/outputs to 1e-9 relative (float64).

Tests listed in KNOWN_FAILING (at the end) each isolate one contract violation that this
suite found in the library; they fail until it is fixed, and the others keep exploring.

Compile time dominates, so hypothesis only draws VALUES: each value-level property runs
through one module-level compiled function with fixed shapes, dtypes and static arguments
(a test fails if a new example recompiles).

Profiles: the default one runs the whole file in under 2 minutes on 2 cores
(derandomized, so CI is reproducible); ``GEOQUAD_FUZZ=large`` runs >= 1e5 examples, random,
by hand (``GEOQUAD_FUZZ_SCALE`` scales every count; ``GEOQUAD_FUZZ_SHRINK=1`` turns
hypothesis's shrinking of a failure back on).  A summary (inputs tried, raised, flagged,
silently non-finite, violations) is
printed to stderr at the end of the module and written to ``$GEOQUAD_FUZZ_REPORT`` if set.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import functools
import os
import re
import sys
import time
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, Phase, assume, given, note, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import geoquad_jax as gq  # noqa: E402
import geoquad_jax._batch as _batch_mod  # noqa: E402
import geoquad_jax._simulate as _sim_mod  # noqa: E402
from geoquad_jax import _types as T  # noqa: E402
from geoquad_jax._parallel import COMPILER_OPTIONS, compile_count  # noqa: E402
from geoquad_jax._validate import validate_gains, validate_params, validate_state  # noqa: E402

# ----------------------------------------------------------------------------------------
# profiles and example counts

PROFILE = "large" if os.environ.get("GEOQUAD_FUZZ", "").strip().lower() == "large" else "default"
LARGE = PROFILE == "large"
# function_scoped_fixture: the boundary tests' fixture patches compilation once for all of a
# test's examples, on purpose
_HEALTH = [
    HealthCheck.too_slow,
    HealthCheck.data_too_large,
    HealthCheck.filter_too_much,
    HealthCheck.function_scoped_fixture,
]
# Shrinking a failure re-runs hundreds of examples (minutes for the compiled properties): off
# unless GEOQUAD_FUZZ_SHRINK=1; every failure message carries its inputs (note() and the
# assertion text), which is what a reproducer needs.
_PHASES = (
    tuple(Phase) if os.environ.get("GEOQUAD_FUZZ_SHRINK") == "1" else (Phase.explicit, Phase.reuse, Phase.generate)
)
# database=None: nothing is written into the checkout (.hypothesis/ is not ignored by git)
settings.register_profile(
    "geoquad-fuzz-default",
    deadline=None,
    suppress_health_check=_HEALTH,
    database=None,
    derandomize=True,
    print_blob=True,
    phases=_PHASES,
)
settings.register_profile(
    "geoquad-fuzz-large",
    deadline=None,
    suppress_health_check=_HEALTH,
    database=None,
    derandomize=False,
    print_blob=True,
    phases=_PHASES,
)
_BASE = settings.get_profile(f"geoquad-fuzz-{PROFILE}")

#: max_examples per test: (default, large).  The large column totals >= 1e5 (boundary
#: tests are cheap: they never compile, and carry most of the count).
EXAMPLES = {
    "boundary_valid": (60, 1000),
    "boundary_simulate_state": (300, 25000),
    "boundary_simulate_params": (300, 20000),
    "boundary_simulate_gains": (200, 15000),
    "boundary_simulate_time_options": (300, 25000),
    "boundary_simulate_command_values": (60, 1000),
    "boundary_simulate_command_shapes": (40, 1000),
    "boundary_batch_s0_values": (200, 8000),
    "boundary_batch_s0_shapes": (100, 2000),
    "boundary_batch_s0_dtypes": (100, 4000),
    "boundary_batch_params": (200, 8000),
    "boundary_batch_gains": (200, 8000),
    "boundary_batch_shared_options": (150, 3000),
    "boundary_cast_to_state_dtype": (60, 1000),
    "boundary_J_asymmetry_scale": (60, 1000),
    "traced_mixed": (40, 1000),
    "traced_nonfinite_state": (30, 500),
    "traced_reflected_Rd": (20, 300),
    "traced_alone": (15, 300),
    "traced_float32": (40, 1000),
    "traced_extreme": (40, 600),  # per integrator (euler; rk4, rkmk4 in the large profile)
    "traced_saturation_nonfinite": (20, 300),
    "traced_motor_limit_bounds": (10, 200),
    "layouts": (20, 300),
    "soa_jit_mixed": (0, 200),
    "layouts_three_modes": (0, 200),
}


#: GEOQUAD_FUZZ_SCALE multiplies every count (e.g. 0.01 for a dry run of the large profile)
SCALE = float(os.environ.get("GEOQUAD_FUZZ_SCALE", "1"))


def _cfg(name):
    return settings(_BASE, max_examples=max(1, int(round(EXAMPLES[name][1 if LARGE else 0] * SCALE))))


# ----------------------------------------------------------------------------------------
# counters and the summary

_COUNTS: dict = collections.defaultdict(collections.Counter)
_VIOLATIONS: dict = collections.defaultdict(list)  # test -> first few distinct descriptions
_UNCLEAR: dict = collections.defaultdict(list)  # test -> messages that leak numpy/Python internals
_FLAG_BITS: collections.Counter = collections.Counter()


def _violation(test, desc):
    _COUNTS[test]["violations"] += 1
    v = _VIOLATIONS[test]
    key = desc.split(":")[0]
    if len(v) < 8 and not any(d.split(":")[0] == key for d in v):
        v.append(desc[:400])


_UNCLEAR_PAT = re.compile(
    r"broadcast|could not convert|unhashable|Cannot determine dtype|not understood|ufunc|"
    r"not a valid JAX array type|index|indices",
    re.I,
)


def _summary(wall):
    tot = collections.Counter()
    for c in _COUNTS.values():
        tot.update(c)
    lines = [
        f"geoquad fuzz summary (profile {PROFILE}, {wall:.1f} s): examples={tot['examples']} "
        f"inputs={tot['inputs']} raised={tot['raised']} accepted_valid={tot['accepted_valid']} "
        f"flagged={tot['flagged']} unflagged={tot['unflagged']} silent_nonfinite={tot['silent_nonfinite']} "
        f"violations={tot['violations']} unclear_messages={tot['unclear_message']} "
        f"recompiles={tot['recompiles']}"
    ]
    for name in sorted(_COUNTS):
        c = _COUNTS[name]
        lines.append(f"  {name}: " + " ".join(f"{k}={c[k]}" for k in sorted(c)))
    if _FLAG_BITS:
        lines.append(
            "  flag bits seen (samples): "
            + ", ".join(f"{T.FLAG_NAMES.get(b, b).split(' (')[0]}={n}" for b, n in sorted(_FLAG_BITS.items()))
        )
    for name, v in sorted(_VIOLATIONS.items()):
        for d in v:
            lines.append(f"  VIOLATION {name}: {d}")
    for name, v in sorted(_UNCLEAR.items()):
        for d in v:
            lines.append(f"  unclear message {name}: {d}")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module", autouse=True)
def _fuzz_summary(request):
    t0 = time.perf_counter()
    yield
    text = _summary(time.perf_counter() - t0)
    path = os.environ.get("GEOQUAD_FUZZ_REPORT")
    if path:
        with open(path, "w") as fh:
            fh.write(text)
    capman = request.config.pluginmanager.getplugin("capturemanager")
    ctx = capman.global_and_fixture_disabled() if capman is not None else contextlib.nullcontext()
    with ctx:
        sys.stderr.write("\n" + text)
        sys.stderr.flush()


# ----------------------------------------------------------------------------------------
# numpy building blocks (no JAX op: nothing here compiles)

E1 = np.array([1.0, 0.0, 0.0])
GAIN_FIELDS = ("kx", "kv", "kR", "kOmega")
STATE_FIELDS = ("x", "v", "R", "omega")
PARAM_FIELDS = ("m", "J", "d", "c_tf", "g")


def _quat_R(q):
    """Rotation of a quaternion (w, x, y, z), normalized here (identity for a ~zero one)."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q)
    w, x, y, z = (1.0, 0.0, 0.0, 0.0) if not n > 1e-6 else q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rand_R(rng):
    return _quat_R(rng.normal(size=4))


def _rand_dir(rng):
    v = rng.normal(size=3)
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else E1.copy()


def _spd(rng, lo, hi, cond_dec):
    """A random SPD inertia: eigenvalues 10^(base + [0, cond_dec]), base in [lo, hi], random axes;
    exactly symmetric."""
    base = rng.uniform(lo, hi)
    e = base + rng.uniform(0.0, cond_dec, 3)
    Q = _rand_R(rng)
    J = Q @ np.diag(10.0**e) @ Q.T
    return 0.5 * (J + J.T)


def _heading(rng):
    b = rng.normal(size=3)
    return b if np.linalg.norm(b) > 0.1 else E1.copy()


def _valid_np(rng, *, lx=1.0, lv=0.0, lw=0.0, lk=1.0, lm=0.0, jlo=-3.0, jhi=0.0, jcond=2.0, cmd=5.0):
    """One valid vehicle as numpy float64: state, params, gains (each a (3,) diagonal gain),
    and the command params of the three-mode maneuver.  ``l*``: log10 magnitudes."""
    s = dict(
        x=rng.uniform(-1, 1, 3) * 10.0**lx,
        v=rng.uniform(-1, 1, 3) * 10.0**lv,
        R=_rand_R(rng),
        omega=_rand_dir(rng) * 10.0**lw,
    )
    p = dict(
        m=np.float64(10.0**lm * rng.uniform(0.5, 2.0)),
        J=_spd(rng, jlo, jhi, jcond),
        d=np.float64(rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-2, 0.5)),
        c_tf=np.float64(rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-3, -1)),
        g=np.float64(rng.choice([9.81, 1e-3, rng.uniform(1e-3, 20.0)])),  # (g <= 0 is refused)
    )
    iso = rng.random() < 0.5
    k = {
        f: (np.full(3, 10.0 ** (lk + rng.uniform(-1, 1))) if iso else 10.0 ** (lk + rng.uniform(-1, 1, 3)))
        for f in GAIN_FIELDS
    }
    cp = dict(
        vel=dict(c=rng.uniform(-cmd, cmd, (3, 3)), b=_heading(rng)),
        att=dict(R=_rand_R(rng), w=rng.uniform(-3, 3, 3), z=np.float64(rng.uniform(-10, 10))),
        pos=dict(c=rng.uniform(-cmd, cmd, (3, 3)), b=_heading(rng)),
    )
    return dict(s=s, p=p, k=k, cp=cp)


def _tree_np(d, dtype):
    if isinstance(d, dict):
        return {key: _tree_np(v, dtype) for key, v in d.items()}
    return np.asarray(d, dtype)


def _objects(sample, dtype=np.float64):
    """(State, QuadParams, Gains, command params) of one numpy sample."""
    s, p, k = sample["s"], sample["p"], sample["k"]
    return (
        gq.State(**{f: np.asarray(s[f], dtype) for f in STATE_FIELDS}),
        gq.QuadParams(**{f: np.asarray(p[f], dtype) for f in PARAM_FIELDS}),
        gq.Gains(**{f: np.asarray(k[f], dtype) for f in GAIN_FIELDS}),
        _tree_np(sample["cp"], dtype),
    )


def _stack(samples, dtype):
    """Batch-first pytrees (for jax.vmap) of a list of samples."""
    objs = [_objects(s, dtype) for s in samples]
    return tuple(jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[o[i] for o in objs]) for i in range(4))


def _boundary_ok(sample, dtype=np.float64):
    """Does the concrete boundary accept this sample's state, params and gains?"""
    s, p, k, _ = _objects(sample, dtype)
    try:
        validate_state(s, "s0")
        validate_params(p)
        validate_gains(k)
    except (ValueError, TypeError):
        return False
    return True


# ----------------------------------------------------------------------------------------
# corruptions (numpy, in place on a sample from _valid_np)

R_VARIANTS = ("zeros", "2I", "reflect", "neg", "nonorth", "scaled", "nan", "inf")
NONFINITE_VARIANTS = tuple((f, v) for f in ("x", "v", "omega") for v in ("nan", "inf", "-inf"))
PARAM_VARIANTS = (
    "m_zero",
    "m_negzero",
    "m_neg",
    "m_nan",
    "m_inf",
    "J_asym",
    "J_indef",
    "J_singular",
    "J_zero",
    "J_negdef",
    "J_nan",
    "J_inf",
    "d_zero",
    "d_negzero",
    "d_nan",
    "c_zero",
    "c_inf",
    "g_nan",
    "g_inf",
    "g_zero",
    "g_neg",
)
GAIN_VARIANTS = tuple((f, v) for f in GAIN_FIELDS for v in ("zero", "negzero", "neg", "nan", "inf", "-inf"))
COMMAND_VARIANTS = (
    ("vel", "c", "nan"),
    ("vel", "c", "inf"),
    ("vel", "b", "nan"),
    ("att", "R", "zeros"),
    ("att", "R", "2I"),
    ("att", "R", "nonorth"),
    ("att", "R", "nan"),
    ("att", "R", "scaled"),
    ("att", "w", "nan"),
    ("att", "z", "nan"),
    ("pos", "c", "nan"),
    ("pos", "c", "inf"),
    ("pos", "b", "inf"),
)
#: R_d = a reflection (det -1, orthogonal): the boundary refuses it (det check); traced, it has
#: its own test (test_traced_reflected_Rd_is_flagged)
REFLECT_VARIANTS = (("att", "R", "reflect"), ("att", "R", "neg"))
_NF = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf}


def _bad_R(rng, R, variant):
    R = np.array(R, np.float64)
    if variant == "zeros":
        return np.zeros((3, 3))
    if variant == "2I":
        return 2.0 * np.eye(3)
    if variant == "reflect":
        return R @ np.diag([1.0, 1.0, -1.0])
    if variant == "neg":
        return -R
    if variant == "nonorth":
        return R + 10.0 ** rng.uniform(-2, 0) * _rand_dir(rng)[:, None] * _rand_dir(rng)[None, :]
    if variant == "scaled":
        return R * rng.choice([rng.uniform(0.3, 0.99), rng.uniform(1.01, 3.0)])
    i, j = rng.integers(0, 3, 2)
    R[i, j] = np.nan if variant == "nan" else rng.choice([np.inf, -np.inf])
    return R


def _corrupt_params(rng, p, variant):
    field, what = variant.split("_", 1)
    field = {"c": "c_tf"}.get(field, field)
    if field == "J":
        J = np.array(p["J"])
        mx = np.abs(J).max()
        if what == "asym":
            i, j = rng.choice(3, 2, replace=False)
            J[i, j] += max(10.0 ** rng.uniform(-3, 0) * mx, 1e-8)
        elif what == "singular":  # exactly singular: a permuted diagonal with a zero (a rotated one
            ev = np.abs(np.linalg.eigvalsh(J))  # is only singular to rounding, e.g. lambda_min = +1e-19)
            ev[rng.integers(3)] = 0.0
            perm = rng.permutation(3)
            J = np.diag(ev)[perm][:, perm]
        elif what in ("indef", "negdef"):
            Q = _rand_R(rng)
            ev = np.abs(np.linalg.eigvalsh(J))
            if what == "indef":
                ev[rng.integers(3)] *= -1
            else:
                ev = -ev
            J = Q @ np.diag(ev) @ Q.T
            J = 0.5 * (J + J.T)
        elif what == "zero":
            J = np.zeros((3, 3))
        else:
            i, j = rng.integers(0, 3, 2)
            J[i, j] = J[j, i] = _NF[what] if what == "nan" else rng.choice([np.inf, -np.inf])
        p["J"] = J
        return
    val = {
        "zero": 0.0,
        "negzero": -0.0,
        "nan": np.nan,
        "inf": rng.choice([np.inf, -np.inf]),
        "neg": -(10.0 ** rng.uniform(-3, 3)),
    }[what]
    p[field] = np.float64(val)


def _corrupt_gains(rng, k, variant):
    field, what = variant
    a = np.array(k[field])
    i = rng.integers(3)
    a[i] = {"zero": 0.0, "negzero": -0.0, "neg": -(10.0 ** rng.uniform(-3, 3))}.get(what, _NF.get(what))
    k[field] = a


def _corrupt_command(rng, cp, variant):
    seg, field, what = variant
    q = cp[seg]
    if field == "R":
        q["R"] = _bad_R(rng, q["R"], what)
        return
    a = np.array(q[field], np.float64)
    if a.ndim == 0:
        a = np.float64(_NF[what])
    else:
        a[tuple(rng.integers(0, n) for n in a.shape)] = _NF[what]
    q[field] = a


# ----------------------------------------------------------------------------------------
# the fixed maneuvers (module-level callables: equal tree structures, one compilation)

DT, TF = 0.01, 0.06
T_ATT, T_POS = 0.02, 0.04
SEG_START_STEP = {"vel": 0, "att": 2, "pos": 4}


def _vd(t, q):
    return q["c"][:, 0] + q["c"][:, 1] * t + q["c"][:, 2] * jnp.sin(t)


def _xd(t, q):
    return q["c"][:, 0] + q["c"][:, 1] * t + q["c"][:, 2] * jnp.sin(t)


def _b1d(t, q):
    return q["b"] + 0.1 * t * jnp.roll(q["b"], 1)


def _Rd(t, q):
    return gq.so3.mm(q["R"], gq.so3.exp(t * q["w"]))


def _x3d(t, q):
    return q["z"] + 0.0 * t


def _man3(cp):
    """Velocity -> attitude (eq. 15 thrust) -> position inside the 6 steps: all three laws and
    both switches; every command value comes from ``cp`` (traced under vmap)."""
    return gq.Maneuver(
        [
            gq.Segment(0.0, gq.VelocityCommand(vd=_vd, b1d=_b1d, params=cp["vel"])),
            gq.Segment(T_ATT, gq.AttitudeCommand(Rd=_Rd, x3d=_x3d, params=cp["att"])),
            gq.Segment(T_POS, gq.PositionCommand(xd=_xd, b1d=_b1d, params=cp["pos"])),
        ]
    )


# the extreme configuration: position mode, rk4 (R projection, R-drift flag), large dt, rotor limit
XDT, XTF, XMOTOR = 0.05, 0.25, 50.0


@functools.cache
def _traced_fn(dtype_name):
    """jit(vmap(simulate)) over (s0, params, gains, command params), batch first."""

    def one(s0, p, k, cp):
        return gq.simulate(s0, _man3(cp), p, k, dt=DT, t_final=TF, integrator="euler")

    return jax.jit(jax.vmap(one), compiler_options=COMPILER_OPTIONS)


@functools.cache
def _extreme_fn(integrator="euler"):
    def one(s0, p, k, cp):
        return gq.simulate(
            s0,
            gq.PositionCommand(xd=_xd, b1d=_b1d, params=cp["pos"]),
            p,
            k,
            dt=XDT,
            t_final=XTF,
            integrator=integrator,
            motor_limit=XMOTOR,
        )

    return jax.jit(jax.vmap(one), compiler_options=COMPILER_OPTIONS)


# simulate_batch (property 5): position mode with a fixed command, per-vehicle params and gains
BB, BDT, BTF = 16, 0.01, 0.05
_BCMD = gq.PositionCommand(
    xd=_xd,
    b1d=_b1d,
    params=dict(c=np.array([[0.5, 1.0, -0.3], [-0.2, 0.4, 0.8], [-1.0, 0.1, 0.2]]), b=np.array([1.0, 0.2, 0.0])),
)
_BMAN3 = _man3(_tree_np(_valid_np(np.random.default_rng(7))["cp"], np.float64))


def _batch_call(layout, S0, P, K, man=_BCMD, dt=BDT, tf=BTF):
    return gq.simulate_batch(
        S0, man, P, K, dt, tf, "euler", outputs="trajectory", params_batched=True, gains_batched=True, layout=layout
    )


@functools.cache
def _soa_jit_fn():
    return jax.jit(lambda S0, P, K: _batch_call("soa", S0, P, K), compiler_options=COMPILER_OPTIONS)


# ----------------------------------------------------------------------------------------
# trajectory checks

OUT_FIELDS = ("f", "M", "ex", "ev", "eR", "eOmega", "Psi", "Rc", "Omegac", "Omegac_dot")
CHECKED = STATE_FIELDS + OUT_FIELDS
INPUT_BITS = T.FLAG_BAD_INITIAL_R | T.FLAG_BAD_PARAMS | T.FLAG_BAD_GAINS | T.FLAG_BAD_COMMAND


def _arrays(tr, batch_last=False):
    """Every leaf of a Trajectory as numpy with shape (B, N, ...)."""
    d = {f: getattr(tr.state, f) for f in STATE_FIELDS}
    d.update({f: getattr(tr.out, f) for f in OUT_FIELDS})
    d.update(flags=tr.out.flags, t=tr.t, mode=tr.mode, segment=tr.segment)
    d = {key: np.asarray(v) for key, v in d.items()}
    if batch_last:
        d = {key: np.moveaxis(v, -1, 0) for key, v in d.items()}
    return d


def _finite(a):
    """(B, N) bool: every component finite."""
    B, N = a.shape[:2]
    return np.all(np.isfinite(a.reshape(B, N, -1)), axis=-1)


def _check_finite_or_flagged(test, arrs, labels, strict=False):
    """Property 3 (and the freeze policy).  Returns a list of failure descriptions.
    ``strict``: also fail where a non-finite value is flagged, but not as FLAG_NONFINITE (nor
    by an input bit) at that sample (counted either way)."""
    c = _COUNTS[test]
    flags = arrs["flags"]
    B, N = flags.shape
    fails = []
    for b in range(B):
        for bit in T.FLAG_NAMES:
            if flags[b, -1] & bit:
                _FLAG_BITS[bit] += 1
    c["flagged"] += int(np.sum(flags[:, -1] != 0))
    c["unflagged"] += int(np.sum(flags[:, -1] == 0))
    for f in CHECKED:
        nonfinite = ~_finite(arrs[f])
        silent = nonfinite & (flags == 0)
        n = int(silent.sum())
        if n:
            c["silent_nonfinite"] += n
            b, t = np.argwhere(silent)[0]
            fails.append(
                f"silent non-finite: {f} of sample {b} ({labels[b]}) at sample n={t} with flags 0: "
                f"{arrs[f][b, t].ravel()[:9]}"
            )
        # property 2 read strictly: what is flagged must say "non-finite" (or name a bad input),
        # not only e.g. FLAG_MOTOR_SATURATED
        unexplained = nonfinite & (flags != 0) & ((flags & (T.FLAG_NONFINITE | INPUT_BITS)) == 0)
        n = int(unexplained.sum())
        if n:
            c["nonfinite_without_FLAG_NONFINITE"] += n
            b, t = np.argwhere(unexplained)[0]
            if strict:
                fails.append(
                    f"non-finite without FLAG_NONFINITE: {f} of sample {b} ({labels[b]}) at n={t}, flags "
                    f"{T.describe_flags(flags[b, t])}: {arrs[f][b, t].ravel()[:9]}"
                )
    # freeze: from the first sample flagged FLAG_NONFINITE on, the state does not change
    for b in range(B):
        nf = np.nonzero(flags[b] & T.FLAG_NONFINITE)[0]
        if nf.size:
            n0 = nf[0]
            for f in STATE_FIELDS:
                a = arrs[f][b]
                if not all(np.array_equal(a[n], a[n0], equal_nan=True) for n in range(n0, N)):
                    c["freeze_violations"] += 1
                    fails.append(f"not frozen: {f} of sample {b} ({labels[b]}) changes after FLAG_NONFINITE at n={n0}")
    return fails


def _check_expected_bits(test, arrs, labels, expected, valid):
    """Property 2: each invalid sample has its bit (at the sample index given); accepted
    samples never carry an input bit.  ``expected[b]``: None or (bits, n)."""
    c = _COUNTS[test]
    flags = arrs["flags"]
    fails = []
    for b, exp in enumerate(expected):
        if exp is not None:
            bits, n = exp
            if not flags[b, n] & bits:
                c["missing_flag"] += 1
                fails.append(
                    f"missing flag: sample {b} ({labels[b]}) has flags[{n}] = {flags[b, n]} "
                    f"({T.describe_flags(flags[b, n])}), expected one of {T.describe_flags(bits)}; "
                    f"flags over time {flags[b].tolist()}"
                )
        if valid[b] and np.any(flags[b] & INPUT_BITS):
            c["false_input_flag"] += 1
            fails.append(
                f"false input flag: sample {b} ({labels[b]}) is accepted by the boundary but has flags "
                f"{flags[b].tolist()} ({T.describe_flags(int(np.bitwise_or.reduce(flags[b])))})"
            )
    return fails


def _close(a, b, rtol):
    """|a - b| <= rtol * (scale of that leaf at that sample and time); non-finite entries must
    match exactly (NaN == NaN).  a, b: (B, N, ...) or (N, ...)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        return False, f"shapes {a.shape} != {b.shape}"
    fa, fb = np.isfinite(a), np.isfinite(b)
    if not np.array_equal(fa, fb) or not np.array_equal(a[~fa], b[~fb], equal_nan=True):
        return False, "finiteness differs"
    lead = a.shape[:2] if a.ndim >= 2 else a.shape[:1]
    A = np.where(fa, a, 0.0).reshape(lead + (-1,))
    Bv = np.where(fb, b, 0.0).reshape(lead + (-1,))
    scale = np.maximum(np.abs(A).max(axis=-1, keepdims=True), np.abs(Bv).max(axis=-1, keepdims=True))
    err = np.abs(A - Bv)
    bad = err > rtol * scale
    if np.any(bad):
        idx = tuple(np.argwhere(bad)[0])
        return False, f"max rel err {float(np.max(err / np.where(scale > 0, scale, 1.0))):.3g} at {idx}"
    return True, ""


def _compare(arrs_a, arrs_b, rows, rtol, what):
    """Compare samples ``rows`` of two (B, N, ...) array dicts: flags, mode, segment exactly,
    float leaves to rtol.  Returns a list of failure descriptions."""
    fails = []
    for f in ("flags", "mode", "segment"):
        if not np.array_equal(arrs_a[f][rows], arrs_b[f][rows]):
            fails.append(
                f"{what}: {f} differ for samples {rows}: {arrs_a[f][rows].tolist()} vs {arrs_b[f][rows].tolist()}"
            )
    for f in CHECKED + ("t",):
        ok, why = _close(arrs_a[f][rows], arrs_b[f][rows], rtol)
        if not ok:
            fails.append(f"{what}: {f} differs ({why})")
    return fails


PERTURB = 1e-15  # relative perturbation of s0 that measures a trajectory's own sensitivity
#: |Omega_n| above this anywhere on the reference trajectory: not compared strictly.  A rotation
#: of dt |Omega| rad per step puts dt |Omega| x 1e-16 of rounding on R (1e11 rad per step when
#: an unstable loop drives Omega to 1e13), and the gyroscopic cancellation (|Omega|^2) adds
#: more; a perturbation of s0 does not see either (the growth is driven, not amplified).
STRICT_OMEGA = 1e3
DIVERGED = 1e-6  # two runs further apart than this follow different trajectories: flags may differ


def _perturb(samples, rows, seed):
    """Copies of ``samples`` with those in ``rows`` perturbed: x, v, Omega by a relative
    PERTURB, R by a rotation of angle ~PERTURB (still a rotation to rounding)."""
    rng = np.random.default_rng(seed)
    out = list(samples)
    for b in rows:
        d = copy.deepcopy(samples[b])
        for f in ("x", "v", "omega"):
            d["s"][f] = np.asarray(d["s"][f]) * (1.0 + PERTURB * rng.choice([-1.0, 1.0], 3))
        w = PERTURB * rng.choice([-1.0, 1.0], 3)
        hat = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        d["s"]["R"] = np.asarray(d["s"]["R"]) @ (np.eye(3) + hat)
        out[b] = d
    return out


def _row_errors(A, Bd, rows, n_max=None):
    """Per sample in ``rows``: the largest relative difference over every checked leaf and
    time (relative to the leaf's scale at that time; times < n_max only); inf where
    finiteness differs."""
    out = np.zeros(len(rows))
    for f in CHECKED + ("t",):
        a = np.asarray(A[f][rows][:, :n_max], np.float64)
        b = np.asarray(Bd[f][rows][:, :n_max], np.float64)
        a = a.reshape(a.shape[0], a.shape[1], -1)
        b = b.reshape(b.shape[0], b.shape[1], -1)
        fa, fb = np.isfinite(a), np.isfinite(b)
        mismatch = np.any(fa != fb, axis=(1, 2))
        a0, b0 = np.where(fa & fb, a, 0.0), np.where(fa & fb, b, 0.0)
        scale = np.maximum(np.abs(a0).max(-1, keepdims=True), np.abs(b0).max(-1, keepdims=True))
        err = (np.abs(a0 - b0) / np.where(scale > 0, scale, 1.0)).max(axis=(1, 2))
        out = np.maximum(out, np.where(mismatch, np.inf, err))
    return out


def _compare_conditioned(test, got, ref, ref_pert, rows, tol, sens_max, what, labels):
    """Samples ``rows`` of ``got`` against ``ref``: two compilations of the same computation,
    which round differently.  (Calibrated on 800 samples; docs in the report.)

    * every sample: the first two samples (the control at t = 0 and the first step) to
      ``tol`` relative, flags, mode, segment exactly;
    * strict regime -- the trajectory's own sensitivity to a PERTURB perturbation of s0
      (``ref_pert``) is <= ``sens_max`` and |Omega_n| <= STRICT_OMEGA all along ``ref``:
      the whole horizon to ``tol``, flags exactly;
    * otherwise (explicit Euler at dt = 0.01 with gains ~1e3-1e4 is unstable and amplifies
      rounding to O(1) in five steps; |Omega| ~ 1e6 puts 1e-12 rounding on the gyroscopic
      cancellation): flags exactly wherever the two runs have not diverged (<= DIVERGED) and
      ``ref``'s flags survive the perturbation; values are only counted."""
    c = _COUNTS[test]
    rows = np.asarray(rows)
    sens = _row_errors(ref, ref_pert, rows)
    err = _row_errors(got, ref, rows)
    err2 = _row_errors(got, ref, rows, n_max=2)
    om = np.asarray(ref["omega"][rows], np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # |Omega| ~ 1e300 overflows the norm: inf, as it should
        omega_max = np.where(
            np.isfinite(om).all(axis=(1, 2)), np.linalg.norm(np.nan_to_num(om), axis=-1).max(-1), np.inf
        )
    fails = []
    for j, b in enumerate(rows):
        strict = sens[j] <= sens_max and omega_max[j] <= STRICT_OMEGA
        robust = all(np.array_equal(ref[f][b], ref_pert[f][b]) for f in ("flags", "mode", "segment"))
        c["compared_strictly" if strict else "compared_ill_conditioned"] += 1
        if not err2[j] <= tol:
            fails.append(
                f"{what}: sample {b} ({labels[b]}) differs by {err2[j]:.3g} relative within the first step "
                f"(tolerance {tol:g})"
            )
        if strict and not err[j] <= tol:
            fails.append(
                f"{what}: sample {b} ({labels[b]}) differs by {err[j]:.3g} relative (tolerance {tol:g}; "
                f"sensitivity to a {PERTURB:g} perturbation of s0: {sens[j]:.3g}, max |Omega| = "
                f"{omega_max[j]:.3g})"
            )
        if not strict:
            if err[j] > DIVERGED:
                c["diverged_ill_conditioned"] += 1
            c["max_rel_err_ill_conditioned_log10"] = max(
                c["max_rel_err_ill_conditioned_log10"], int(np.ceil(np.log10(err[j]))) if 0 < err[j] < np.inf else -99
            )
        n_flags = None if (strict or (err[j] <= DIVERGED and robust)) else 2
        for f in ("flags", "mode", "segment"):
            if not np.array_equal(got[f][b][:n_flags], ref[f][b][:n_flags]):
                c["flag_mismatch"] += 1
                fails.append(
                    f"{what}: {f} of sample {b} ({labels[b]}) differ: {got[f][b].tolist()} vs {ref[f][b].tolist()}"
                )
    c["compared"] += len(rows)
    return fails


class _CompileWatch:
    """Counts XLA compilations across examples; the first example of a test may compile."""

    def __init__(self, test):
        self.test, self.first = test, True

    @contextlib.contextmanager
    def __call__(self):
        n0 = compile_count()
        yield
        if self.first:
            self.first = False
        elif compile_count() > n0:
            _COUNTS[self.test]["recompiles"] += compile_count() - n0
            _violation(self.test, f"recompiled: {compile_count() - n0} XLA compilation(s) for new VALUES")
            raise AssertionError(
                f"{self.test}: a new example recompiled ({compile_count() - n0} compilations); "
                "hypothesis must only draw values"
            )


def _fail(test, fails, labels=None):
    if fails:
        for d in fails:
            _violation(test, d)
        raise AssertionError("\n".join(fails[:6]))


# ----------------------------------------------------------------------------------------
# hypothesis strategies for samples

_SEED = st.integers(0, 2**32 - 1)


@st.composite
def _knobs(draw, extreme=False, f32=False):
    """log10 magnitudes of one valid sample (hypothesis shrinks these, numpy fills the rest)."""
    if f32:  # float32: well-conditioned J and moderate scales (its Sylvester minors lose ~7 digits)
        return dict(
            lx=draw(st.floats(-3, 3)),
            lv=draw(st.floats(-3, 2)),
            lw=draw(st.floats(-3, 6)),
            lk=draw(st.floats(-2, 3)),
            lm=draw(st.floats(-2, 2)),
            jlo=-3.0,
            jhi=0.0,
            jcond=1.0,
        )
    if extreme:
        return dict(
            lx=draw(st.floats(-3, 6)),
            lv=draw(st.floats(-3, 4)),
            lw=draw(st.floats(-3, 6)),
            lk=draw(st.floats(-3, 4)),
            lm=draw(st.floats(-2, 2)),
            jlo=-6.0,
            jhi=1.0,
            jcond=draw(st.floats(0, 4)),
            cmd=10.0 ** draw(st.floats(-1, 4)),
        )
    return dict(
        lx=draw(st.floats(-3, 3)),
        lv=draw(st.floats(-3, 2)),
        lw=draw(st.floats(-3, 6)),
        lk=draw(st.floats(-2, 4)),
        lm=draw(st.floats(-2, 2)),
        jlo=-6.0,
        jhi=1.0,
        jcond=draw(st.floats(0, 3)),
    )


EXTREMES = (
    None,
    None,
    None,
    ("x", 1e300),
    ("v", 1e200),
    ("omega", 1e150),
    ("kx", 1e300),
    ("kv", 1e-300),
    ("kR", 1e300),
    ("kOmega", 2.3e-308),  # just above the smallest normal float64 (a subnormal gain is refused)
    ("m", 1e-300),
    ("m", 1e300),
    ("g", 1e300),
    ("cmd", 1e300),
)
EXTREMES32 = (
    None,
    None,
    None,
    ("x", 1e30),
    ("v", 1e20),
    ("omega", 1e18),
    ("kx", 3e38),
    ("kv", 1e-30),
    ("kR", 1e30),
    ("m", 1e-30),
    ("m", 1e30),
    ("cmd", 1e30),
)


def _apply_extreme(rng, smp, ext):
    if ext is None:
        return
    field, val = ext
    if field in ("x", "v", "omega"):
        smp["s"][field] = _rand_dir(rng) * val
    elif field in GAIN_FIELDS:
        smp["k"][field] = np.full(3, val)
    elif field in ("m", "g"):
        smp["p"][field] = np.float64(val)
    else:
        smp["cp"]["pos"]["c"][:, 0] = _rand_dir(rng) * val


KINDS_MIXED = ("valid", "valid", "valid", "bad_R", "bad_params", "bad_gains", "bad_command")


@st.composite
def _sample(draw, kinds, dtype=np.float64, extreme=False):
    """(label, numpy sample, expected (bits, n) or None, concrete boundary accepts it)."""
    kind = draw(st.sampled_from(kinds))
    f32 = dtype == np.float32
    rng = np.random.default_rng(draw(_SEED))
    smp = _valid_np(rng, **draw(_knobs(extreme=extreme, f32=f32)))
    label, expected = kind, None
    if kind == "valid":
        ext = draw(st.sampled_from(EXTREMES32 if f32 else EXTREMES))
        _apply_extreme(rng, smp, ext)
        label = f"valid{'' if ext is None else f' extreme {ext}'}"
    elif kind == "bad_R":
        v = draw(st.sampled_from(R_VARIANTS))
        smp["s"]["R"] = _bad_R(rng, smp["s"]["R"], v)
        label, expected = f"bad_R {v}", (T.FLAG_BAD_INITIAL_R, 0)
    elif kind == "nonfinite":
        f, v = draw(st.sampled_from(NONFINITE_VARIANTS))
        smp["s"][f] = np.array(smp["s"][f])
        smp["s"][f][rng.integers(3)] = _NF[v]
        label, expected = f"nonfinite {f}={v}", (T.FLAG_NONFINITE | T.FLAG_BAD_INITIAL_R, 0)
    elif kind == "bad_params":
        v = draw(st.sampled_from(PARAM_VARIANTS))
        _corrupt_params(rng, smp["p"], v)
        label, expected = f"bad_params {v}", (T.FLAG_BAD_PARAMS, 0)
    elif kind == "bad_gains":
        v = draw(st.sampled_from(GAIN_VARIANTS))
        _corrupt_gains(rng, smp["k"], v)
        label, expected = f"bad_gains {v}", (T.FLAG_BAD_GAINS, 0)
    elif kind in ("bad_command", "reflected_Rd"):
        v = draw(st.sampled_from(COMMAND_VARIANTS if kind == "bad_command" else REFLECT_VARIANTS))
        _corrupt_command(rng, smp["cp"], v)
        label, expected = f"bad_command {v}", (T.FLAG_BAD_COMMAND | T.FLAG_NONFINITE, SEG_START_STEP[v[0]])
    accepted = _boundary_ok(smp, dtype) and kind not in ("bad_command", "reflected_Rd")
    if kind not in ("valid", "bad_command", "reflected_Rd") and accepted:
        # the boundary accepts a corrupted sample: a boundary violation of its own (recorded,
        # property 1 is the boundary tests' job); here it must at least be flagged
        label += " (ACCEPTED by the boundary)"
    return label, smp, expected, accepted


def _batch_of(kinds, B=16, dtype=np.float64, extreme=False):
    return st.lists(_sample(kinds, dtype, extreme), min_size=B, max_size=B)


def _run_traced(fn, samples, dtype):
    S, P, K, C = _stack(samples, dtype)
    return _arrays(fn(S, P, K, C))


# ----------------------------------------------------------------------------------------
# property 2-4 through ONE compiled jit(vmap(simulate)) per configuration

_watch_mixed = _CompileWatch("traced_mixed")


@pytest.mark.slow
@_cfg("traced_mixed")
@given(batch=_batch_of(KINDS_MIXED))
def test_traced_mixed_batch_flags_finite_and_independent(batch):
    """Properties 2, 3, 4 (neighbour-independence) on a float64 mixed batch of 16."""
    test = "traced_mixed"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    samples = [b[1] for b in batch]
    valid = [b[3] for b in batch]
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(valid)
    with _watch_mixed():
        arrs = _run_traced(_traced_fn("float64"), samples, np.float64)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, [b[2] for b in batch], valid)
        # property 4a: valid samples do not see their invalid neighbours
        if any(valid) and not all(valid):
            repl = next(s for s, ok in zip(samples, valid) if ok)
            clean = _run_traced(_traced_fn("float64"), [s if ok else repl for s, ok in zip(samples, valid)], np.float64)
            rows = np.nonzero(valid)[0]
            f4 = _compare(arrs, clean, rows, 1e-12, "neighbours")
            if f4:
                c["neighbour_mismatch"] += 1
            fails += f4
    _fail(test, fails)


_watch_nonfinite = _CompileWatch("traced_nonfinite_state")


@pytest.mark.slow
@_cfg("traced_nonfinite_state")
@given(batch=_batch_of(("valid", "nonfinite", "nonfinite", "bad_R")))
def test_traced_nonfinite_initial_state_is_flagged(batch):
    """Property 2/3 for NaN/inf in x, v, omega of a traced s0: flagged at sample 0 and never
    silently non-finite (the first segment is velocity mode, whose law does not read x)."""
    test = "traced_nonfinite_state"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_nonfinite():
        arrs = _run_traced(_traced_fn("float64"), [b[1] for b in batch], np.float64)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, [b[2] for b in batch], [b[3] for b in batch])
    _fail(test, fails)


_watch_reflect = _CompileWatch("traced_reflected_Rd")


@pytest.mark.slow
@_cfg("traced_reflected_Rd")
@given(batch=_batch_of(("valid", "reflected_Rd")))
def test_traced_reflected_Rd_is_flagged(batch):
    """Property 2 for an attitude command whose R_d is orthogonal with det R_d = -1 (a
    reflection, refused at the boundary): traced, it must carry FLAG_BAD_COMMAND from the
    attitude segment's first sample on."""
    test = "traced_reflected_Rd"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_reflect():
        arrs = _run_traced(_traced_fn("float64"), [b[1] for b in batch], np.float64)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, [b[2] for b in batch], [b[3] for b in batch])
    _fail(test, fails)


_watch_alone = _CompileWatch("traced_alone")


@pytest.mark.slow
@_cfg("traced_alone")
@given(batch=_batch_of(KINDS_MIXED), pick=st.integers(0, 15))
def test_traced_valid_sample_equals_simulate_alone(batch, pick):
    """Property 4: a valid sample of a mixed vmapped batch equals simulate() of it alone
    (float64): flags exactly and values to 1e-12 relative -- over the whole horizon where the
    trajectory is well-conditioned, over the first step everywhere (two compilations round
    differently, and unstable or |Omega| ~ 1e6 trajectories amplify it; _compare_conditioned)."""
    test = "traced_alone"
    labels = [b[0] for b in batch]
    valid = [b[3] for b in batch]
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(valid)
    rows = np.nonzero(valid)[0]
    if rows.size == 0:
        return
    i = int(rows[pick % rows.size])
    note(f"samples: {labels}; compared: {i}")
    samples = [b[1] for b in batch]
    with _watch_alone():
        arrs = _run_traced(_traced_fn("float64"), samples, np.float64)
        pert = _run_traced(_traced_fn("float64"), _perturb(samples, [i], pick), np.float64)
        s0, p, k, cp = _objects(batch[i][1])
        alone = {key: v[None] for key, v in _arrays(gq.simulate(s0, _man3(cp), p, k, DT, TF, "euler")).items()}
        one = {key: v[i : i + 1] for key, v in arrs.items()}
        one_pert = {key: v[i : i + 1] for key, v in pert.items()}
        fails = _compare_conditioned(
            test, one, alone, one_pert, [0], 1e-12, 1e-13, "vmapped vs simulate alone", [labels[i]]
        )
        if fails:
            c["alone_mismatch"] += 1
    _fail(test, fails)


_watch_f32 = _CompileWatch("traced_float32")


@pytest.mark.slow
@_cfg("traced_float32")
@given(batch=_batch_of(KINDS_MIXED, dtype=np.float32))
def test_traced_float32_flags_and_finite_or_flagged(batch):
    """Properties 2 and 3 in float32 (its own tolerances and overflow range)."""
    test = "traced_float32"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_f32():
        arrs = _run_traced(_traced_fn("float32"), [b[1] for b in batch], np.float32)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, [b[2] for b in batch], [b[3] for b in batch])
    _fail(test, fails)


_watch_extreme = {i: _CompileWatch(f"traced_extreme_{i}") for i in ("euler", "rk4", "rkmk4")}


@pytest.mark.parametrize(
    "integrator",
    [
        "euler",
        pytest.param("rk4", marks=pytest.mark.skipif(not LARGE, reason="large profile only (rk4 compiles ~15 s)")),
        pytest.param("rkmk4", marks=pytest.mark.skipif(not LARGE, reason="large profile only (rkmk4 compiles ~15 s)")),
    ],
)
@pytest.mark.slow
@_cfg("traced_extreme")
@given(batch=_batch_of(("valid",), extreme=True))
def test_traced_extreme_valid_inputs_finite_or_flagged(integrator, batch):
    """Property 3 for extreme-but-valid inputs: |Omega(0)| to 1e6, |x| to 1e6, gains over 7
    decades, commands to 1e4 (and single values near the float64 range), dt = 0.05, rotor
    limit 50 N; Euler (rk4 with its SO(3) projection and rkmk4 in the large profile)."""
    test = f"traced_extreme_{integrator}"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_extreme[integrator]():
        arrs = _run_traced(_extreme_fn(integrator), [b[1] for b in batch], np.float64)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, [None] * len(batch), [b[3] for b in batch])
    _fail(test, fails)


_watch_motor = _CompileWatch("traced_motor_limit_bounds")


@pytest.mark.slow
@_cfg("traced_motor_limit_bounds")
@given(batch=_batch_of(("valid",)))
def test_traced_motor_limit_bounds_every_applied_thrust(batch):
    """With motor_limit, the Trajectory reports the APPLIED wrench (closed_loop's docstring):
    at every sample, the last one included, the total thrust f is a sum of four rotor
    thrusts clipped to [0, motor_limit], so 0 <= f <= 4 motor_limit wherever it is finite."""
    test = "traced_motor_limit_bounds"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_motor():
        arrs = _run_traced(_extreme_fn("euler"), [b[1] for b in batch], np.float64)
    f = arrs["f"]
    fin = np.isfinite(f)
    out = fin & ((f < -1e-9 * 4 * XMOTOR) | (f > (1 + 1e-9) * 4 * XMOTOR))
    fails = []
    if out.any():
        c["thrust_out_of_bounds"] += int(out.sum())
        b, n = np.argwhere(out)[0]
        fails.append(
            f"applied thrust out of [0, 4 motor_limit = {4 * XMOTOR:g}]: f = {f[b, n]:.6g} at sample n={n} of "
            f"{f.shape[1] - 1} (sample {b}, {labels[b]}), flags {T.describe_flags(arrs['flags'][b, n])}; "
            f"samples out of bounds at n = {sorted(set(np.argwhere(out)[:, 1].tolist()))}"
        )
    _fail(test, fails)


_watch_sat = _CompileWatch("traced_saturation_nonfinite")
#: huge-but-finite commanded wrenches: the rotor mixer's inverse (eq. 1) overflows
SAT_EXTREMES = (("kR", 1e300), ("kOmega", 1e300), ("kx", 1e300), ("omega", 1e150), ("x", 1e300), ("m", 1e300))


@st.composite
def _saturation_sample(draw):
    rng = np.random.default_rng(draw(_SEED))
    smp = _valid_np(rng, **draw(_knobs(extreme=True)))
    ext = draw(st.sampled_from(SAT_EXTREMES))
    _apply_extreme(rng, smp, ext)
    return f"valid extreme {ext}", smp, None, _boundary_ok(smp)


@pytest.mark.slow
@_cfg("traced_saturation_nonfinite")
@given(batch=st.lists(_saturation_sample(), min_size=16, max_size=16))
def test_traced_saturated_wrench_nonfinite_is_flagged_nonfinite(batch):
    """Property 2, strictly: with motor_limit, a huge finite commanded wrench can make the
    APPLIED (clipped) f, M non-finite (inf - inf in the inverse of eq. 1); that sample must
    say FLAG_NONFINITE (FLAG_MOTOR_SATURATED alone does not say the output is NaN)."""
    test = "traced_saturation_nonfinite"
    labels = [b[0] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(b[3] for b in batch)
    with _watch_sat():
        arrs = _run_traced(_extreme_fn("euler"), [b[1] for b in batch], np.float64)
        fails = _check_finite_or_flagged(test, arrs, labels, strict=True)
    _fail(test, fails)


# ----------------------------------------------------------------------------------------
# property 5: the soa and vmap layouts of simulate_batch (concrete calls, fixed shapes)


@st.composite
def _layout_batch(draw, B=BB):
    """Valid-ish batch-last inputs: hypothesis-normalized quaternions, |Omega(0)| over 9
    decades (to 1e6), per-vehicle gains over 6 decades and params."""
    seed = draw(_SEED)
    rng = np.random.default_rng(seed)
    qs = draw(st.lists(st.lists(st.floats(-1, 1), min_size=4, max_size=4), min_size=B, max_size=B))
    lw = draw(st.lists(st.floats(-3, 6), min_size=B, max_size=B))
    lk = draw(st.lists(st.floats(-2, 4), min_size=B, max_size=B))
    smp = []
    for b in range(B):
        d = _valid_np(rng, lw=lw[b], lk=lk[b], lx=1.0, lv=0.5, jlo=-4.0, jhi=0.0, jcond=2.0)
        d["s"]["R"] = _quat_R(qs[b])
        smp.append(d)
    return smp, seed, [f"|Omega0|=1e{lw[b]:.2f} gains~1e{lk[b]:.2f}" for b in range(B)]


def _last(t):
    return jax.tree_util.tree_map(lambda a: np.moveaxis(a, 0, -1), t)


def _batch_arrays(layout, samples, man=_BCMD, dt=BDT, tf=BTF):
    S, P, K, _ = _stack(samples, np.float64)
    return _arrays(_batch_call(layout, _last(S), _last(P), _last(K), man, dt, tf), batch_last=True)


def _layouts_case(test, watch, case, man, dt, tf):
    samples, seed, labels = case
    B = len(samples)
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += B
    c["accepted_valid"] += B
    with watch():
        soa = _batch_arrays("soa", samples, man, dt, tf)
        vm = _batch_arrays("vmap", samples, man, dt, tf)
        vm_pert = _batch_arrays("vmap", _perturb(samples, range(B), seed), man, dt, tf)
    fails = _check_finite_or_flagged(test, soa, labels) + _check_finite_or_flagged(test, vm, labels)
    fails += _compare_conditioned(test, soa, vm, vm_pert, np.arange(B), 1e-9, 1e-12, "soa vs vmap", labels)
    if any("soa vs vmap" in f for f in fails):
        c["layout_mismatch"] += 1
    _fail(test, fails)


_watch_layouts = _CompileWatch("layouts")


@pytest.mark.slow
@_cfg("layouts")
@given(case=_layout_batch())
def test_soa_and_vmap_layouts_agree(case):
    """Property 5: flags exactly, finite states and outputs to 1e-9 relative (float64) -- over
    the whole horizon where the trajectory is well-conditioned, over the first step
    everywhere (gains ~1e4 with explicit Euler at dt = 0.01 are unstable: rounding
    differences of 1e-16 after one step grow to O(1) in five; _compare_conditioned)."""
    _layouts_case("layouts", _watch_layouts, case, _BCMD, BDT, BTF)


_watch_layouts3 = _CompileWatch("layouts_three_modes")


@pytest.mark.skipif(not LARGE, reason="large profile only (two more compilations)")
@_cfg("layouts_three_modes")
@given(case=_layout_batch())
def test_soa_and_vmap_layouts_agree_three_modes(case):
    """Property 5 on the three-mode maneuver (velocity -> attitude -> position, two switches)."""
    _layouts_case("layouts_three_modes", _watch_layouts3, case, _BMAN3, DT, TF)


_watch_soa_jit = _CompileWatch("soa_jit_mixed")


@pytest.mark.skipif(not LARGE, reason="large profile only (one more compilation, ~10 s)")
@_cfg("soa_jit_mixed")
@given(batch=_batch_of(KINDS_MIXED), pick=st.integers(0, 15))
def test_soa_under_jit_mixed_batch(batch, pick):
    """Properties 2-4 for simulate_batch(layout="soa") under jax.jit (traced: no raise):
    invalid vehicles flagged, finite or flagged, valid vehicles equal to the same batch with
    the invalid ones replaced and to the concrete simulate_batch of the valid batch."""
    test = "soa_jit_mixed"
    labels = [b[0] for b in batch]
    samples = [b[1] for b in batch]
    valid = [b[3] or b[0].startswith("bad_command") for b in batch]
    # the command is the batch's fixed _BCMD (position mode): command corruptions do not apply
    expected = [None if b[0].startswith("bad_command") else b[2] for b in batch]
    note(f"samples: {labels}")
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += len(batch)
    c["accepted_valid"] += sum(valid)
    with _watch_soa_jit():
        S, P, K, _ = _stack(samples, np.float64)
        arrs = _arrays(_soa_jit_fn()(_last(S), _last(P), _last(K)), batch_last=True)
        fails = _check_finite_or_flagged(test, arrs, labels)
        fails += _check_expected_bits(test, arrs, labels, expected, valid)
        rows = np.nonzero(valid)[0]
        if rows.size:
            repl = samples[int(rows[pick % rows.size])]
            clean_samples = [s if ok else repl for s, ok in zip(samples, valid)]
            S, P, K, _ = _stack(clean_samples, np.float64)
            clean = _arrays(_soa_jit_fn()(_last(S), _last(P), _last(K)), batch_last=True)
            fails += _compare(arrs, clean, rows, 1e-12, "soa-jit neighbours")  # same executable: exact
            conc = _batch_arrays("soa", clean_samples)
            conc_pert = _batch_arrays("soa", _perturb(clean_samples, rows, pick))
            fails += _compare_conditioned(
                test, arrs, conc, conc_pert, rows, 1e-12, 1e-13, "soa-jit vs concrete soa", labels
            )
    _fail(test, fails)


# ----------------------------------------------------------------------------------------
# property 1: the boundary (no compilation: the entry points of compilation are patched)


class _Reached(Exception):
    """Validation passed: the call got to the compiled rollout."""


def _reach_simulate(*_, **__):
    raise _Reached("simulate's compiled rollout")


def _reach_batch(*_, **__):
    raise _Reached("simulate_batch's run_batched")


@pytest.fixture
def no_compile():
    """For one test (all its examples): the two entry points of compilation raise _Reached."""
    with (
        mock.patch.object(_sim_mod, "_simulate", _reach_simulate),
        mock.patch.object(_batch_mod, "run_batched", _reach_batch),
    ):
        yield


def _expect_error(test, desc, fn, kwargs):
    """Property 1: ``fn(**kwargs)`` raises ValueError/TypeError with a message, before compiling."""
    assert _sim_mod._simulate is _reach_simulate, "boundary tests take the no_compile fixture"
    c = _COUNTS[test]
    c["examples"] += 1
    c["inputs"] += 1
    note(desc)
    n0 = compile_count()
    try:
        fn(**kwargs)
    except (ValueError, TypeError) as err:
        msg = str(err).strip()
        if not msg:
            _violation(test, f"empty message: {desc}: {type(err).__name__}")
            raise AssertionError(f"{desc}: {type(err).__name__} with an empty message") from err
        c["raised"] += 1
        if _UNCLEAR_PAT.search(msg) and not re.search(
            r"s0\.|params|gains|command|segment|dt|t_final|save_every|"
            r"motor_limit|integrator|batch|layout|outputs",
            msg,
        ):
            c["unclear_message"] += 1
            u = f"{type(err).__name__}: {msg[:120]}"
            if len(_UNCLEAR[test]) < 6 and not any(x.endswith(u) for x in _UNCLEAR[test]):
                _UNCLEAR[test].append(f"{desc[:80]} -> {u}")
        return
    except _Reached as err:
        c["reached_compile"] += 1
        _violation(test, f"accepted (reached compilation): {desc}")
        raise AssertionError(f"invalid input passed the boundary and reached compilation ({err}): {desc}") from None
    except Exception as err:  # noqa: BLE001
        c["wrong_exception"] += 1
        _violation(test, f"{type(err).__name__} (not ValueError/TypeError): {desc}: {str(err)[:160]}")
        raise AssertionError(f"{desc}: raised {type(err).__name__}: {err}") from err
    finally:
        if compile_count() > n0:  # an eager op compiled (e.g. a command sampled at a new shape): not a rollout
            c["eager_compiles"] += compile_count() - n0
    raise AssertionError(f"{desc}: returned without error")  # unreachable: compilation is patched


def _expect_accept(test, desc, fn, kwargs, new_example=True):
    assert _sim_mod._simulate is _reach_simulate, "boundary tests take the no_compile fixture"
    c = _COUNTS[test]
    c["examples"] += int(new_example)
    c["inputs"] += 1
    note(desc)
    try:
        fn(**kwargs)
    except _Reached:
        c["accepted_valid"] += 1
        return
    except Exception as err:  # noqa: BLE001
        c["false_rejections"] += 1
        _violation(test, f"valid input rejected: {desc}: {type(err).__name__}: {str(err)[:200]}")
        raise AssertionError(f"valid input rejected: {desc}: {type(err).__name__}: {err}") from err


# --- valid single-vehicle calls (cheap constant commands: check_commands is eager)

_CONST_MANS = (
    gq.PositionCommand(xd=(0.0, 0.0, -1.0)),
    gq.VelocityCommand(vd=(1.0, 0.0, 0.0), b1d=(0.0, 1.0, 0.0)),
    gq.Segment(0.0, gq.AttitudeCommand(Rd=np.eye(3)), gq.AttitudeControl("hover")),
    gq.Maneuver(
        [
            gq.Segment(0.0, gq.VelocityCommand(vd=(0.5, 0.0, 0.0))),
            gq.Segment(0.02, gq.AttitudeCommand(Rd=_quat_R([1.0, 0.2, 0.0, 0.1]), x3d=-1.0)),
            gq.Segment(0.04, gq.PositionCommand(xd=(1.0, 0.0, -1.0))),
        ]
    ),
)
DTYPES_OK = (np.float64, np.float32)


def _valid_call_np(rng):
    """A valid ``simulate`` call, all from ``rng`` (one hypothesis draw per example: the
    boundary tests run ~1e5 examples, and hypothesis's per-draw overhead dominated)."""
    dtype = DTYPES_OK[rng.integers(2)]
    smp = _valid_np(
        rng,
        lx=rng.uniform(-3, 3),
        lw=rng.uniform(-3, 6),
        lk=rng.uniform(-2, 3),
        jlo=-6.0,
        jhi=1.0,
        jcond=rng.uniform(0, 3),
    )
    s0, p, k, _ = _objects(smp, dtype)
    if rng.random() < 0.5:  # params and gains as Python floats / float64 (cast to s0's dtype)
        p = gq.QuadParams(m=float(p.m), J=np.asarray(p.J, np.float64), d=float(p.d), c_tf=float(p.c_tf), g=float(p.g))
        k = gq.Gains(
            **{
                f: (float(getattr(k, f)[0]) if rng.random() < 0.5 else np.asarray(getattr(k, f), np.float64))
                for f in GAIN_FIELDS
            }
        )
    dt = (
        float(rng.choice((1e-3, 2e-3, 5e-3, 0.01, 0.02, 0.05)))
        if rng.random() < 0.5
        else float(10.0 ** rng.uniform(-4, -1))
    )
    n = int(rng.integers(1, 301))
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    return dict(
        s0=s0,
        maneuver=_CONST_MANS[rng.integers(len(_CONST_MANS))],
        params=p,
        gains=k,
        dt=dt,
        t_final=n * dt,
        integrator=sorted(gq.INTEGRATORS)[rng.integers(len(gq.INTEGRATORS))],
        save_every=int(rng.choice(divisors)),
        motor_limit=(None, None, 1.0, 50.0, 1e4)[rng.integers(5)],
    )


@st.composite
def _valid_call(draw):
    return _valid_call_np(np.random.default_rng(draw(_SEED)))


def _batch_from_call(draw, call, B):
    """A valid simulate_batch call from a valid simulate call: B vehicles, batch last."""
    rng = np.random.default_rng(draw(_SEED))
    dtype = np.asarray(call["s0"].x).dtype
    smp = [_valid_np(rng, lw=rng.uniform(-3, 6)) for _ in range(B)]
    S0, P, K, _ = _stack(smp, dtype)
    last = lambda t: jax.tree_util.tree_map(lambda a: np.moveaxis(a, 0, -1), t)  # noqa: E731
    kw = dict(call)
    kw["s0"] = last(S0)
    kw["params_batched"] = pb = bool(rng.random() < 0.5)
    kw["gains_batched"] = gb = bool(rng.random() < 0.5)
    if pb:
        kw["params"] = last(P)
    if gb:
        K = last(K)
        if rng.random() < 0.5:  # scalar gains per vehicle: (B,)
            K = gq.Gains(**{f: np.asarray(getattr(K, f))[0] for f in GAIN_FIELDS})
        kw["gains"] = K
    kw["outputs"] = ("final", "trajectory")[rng.integers(2)]
    kw["layout"] = ("soa", "vmap")[rng.integers(2)]
    return kw


@st.composite
def _valid_batch_call(draw):
    return _batch_from_call(draw, draw(_valid_call()), draw(st.integers(1, 6)))


@_cfg("boundary_valid")
@given(call=_valid_call(), bcall=_valid_batch_call())
def test_boundary_accepts_valid_inputs(no_compile, call, bcall):
    """Control: valid inputs pass the boundary (reach the patched compilation), so the error
    tests below are not vacuous."""
    _expect_accept("boundary_valid", "valid simulate call", gq.simulate, call)
    _expect_accept("boundary_valid", "valid simulate_batch call", gq.simulate_batch, bcall, new_example=False)


# --- simulate: state

BAD_DTYPES = ("complex64", "complex128", "float16", "bfloat16", "int32", "int64", "bool")


def _as_dtype(a, name):
    a = np.asarray(a)
    if name == "bfloat16":
        return a.astype(jnp.bfloat16)
    return a.astype(np.dtype(name)) if name != "bool" else a != 0


STATE_SHAPES = {
    "x": ((2,), (4,), (3, 1), (1, 3), (), (3, 3), (0,)),
    "v": ((2,), (4,), (3, 1), ()),
    "omega": ((2,), (4,), (1, 3), ()),
    "R": ((3,), (2, 2), (4, 4), (3, 3, 1), (1, 3, 3), (9,), ()),
}


def _reshaped(rng, shape, dtype):
    return rng.normal(size=shape).astype(dtype) if shape else np.asarray(rng.normal(), dtype)


@st.composite
def _bad_state_call(draw):
    call = draw(_valid_call())
    rng = np.random.default_rng(draw(_SEED))
    s = call["s0"]
    dtype = np.asarray(s.x).dtype
    kind = draw(st.sampled_from(("R", "nonfinite", "shape", "dtype", "type")))
    if kind == "R":
        v = draw(st.sampled_from(R_VARIANTS))
        s = s.replace(R=_bad_R(rng, s.R, v).astype(dtype))
        desc = f"s0.R {v}: {np.asarray(s.R).tolist()}"
    elif kind == "nonfinite":
        f = draw(st.sampled_from(STATE_FIELDS))
        a = np.array(getattr(s, f))
        a.reshape(-1)[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from((np.nan, np.inf, -np.inf)))
        s = s.replace(**{f: a})
        desc = f"s0.{f} non-finite: {a.tolist()}"
    elif kind == "shape":
        f = draw(st.sampled_from(STATE_FIELDS))
        shape = draw(st.sampled_from(STATE_SHAPES[f]))
        s = s.replace(**{f: _reshaped(rng, shape, dtype)})
        desc = f"s0.{f} shape {shape}"
    elif kind == "dtype":
        f = draw(st.sampled_from(STATE_FIELDS))
        dn = draw(st.sampled_from(BAD_DTYPES))
        s = s.replace(**{f: _as_dtype(getattr(s, f), dn)})
        desc = f"s0.{f} dtype {dn}"
    else:
        s = draw(st.sampled_from(((s.x, s.v, s.R, s.omega), {"x": s.x}, None, "hover")))
        desc = f"s0 of type {type(s).__name__}"
    call["s0"] = s
    return desc, call


@_cfg("boundary_simulate_state")
@given(case=_bad_state_call())
def test_boundary_simulate_rejects_bad_state(no_compile, case):
    desc, call = case
    _expect_error("boundary_simulate_state", desc, gq.simulate, call)


# --- simulate: params

PARAM_SHAPES = {
    "m": ((1,), (3,), (1, 1)),
    "d": ((1,), (2,)),
    "c_tf": ((1,),),
    "g": ((3,),),
    "J": ((3,), (2, 2), (4, 4), (3, 3, 1), (1, 3, 3), (9,), ()),
}


def _params_from(call):
    p = call["params"]
    return {f: np.asarray(getattr(p, f), np.float64) for f in PARAM_FIELDS}


@st.composite
def _bad_params_call(draw):
    call = draw(_valid_call())
    rng = np.random.default_rng(draw(_SEED))
    pd = _params_from(call)
    dtype = np.asarray(call["s0"].x).dtype
    kind = draw(st.sampled_from(("value", "value", "shape", "dtype", "type")))
    if kind == "value":
        v = draw(st.sampled_from(PARAM_VARIANTS))
        _corrupt_params(rng, pd, v)
        p = gq.QuadParams(**{f: np.asarray(a, dtype) for f, a in pd.items()})
        desc = f"params {v}: " + ", ".join(f"{f}={np.asarray(getattr(p, f)).tolist()}" for f in PARAM_FIELDS)
    elif kind == "shape":
        f = draw(st.sampled_from(PARAM_FIELDS))
        shape = draw(st.sampled_from(PARAM_SHAPES[f]))
        pd[f] = np.abs(_reshaped(rng, shape, dtype)) + 0.1
        p = gq.QuadParams(**pd)
        desc = f"params.{f} shape {shape}"
    elif kind == "dtype":
        f = draw(st.sampled_from(PARAM_FIELDS))
        dn = draw(st.sampled_from(BAD_DTYPES))
        pd[f] = _as_dtype(pd[f], dn)
        p = gq.QuadParams(**pd)
        desc = f"params.{f} dtype {dn}"
    else:
        p = draw(st.sampled_from((dict(pd), tuple(pd.values()), None, gq.Gains.paper())))
        desc = f"params of type {type(p).__name__}"
    call["params"] = p
    return desc, call


@_cfg("boundary_simulate_params")
@given(case=_bad_params_call())
def test_boundary_simulate_rejects_bad_params(no_compile, case):
    desc, call = case
    _expect_error("boundary_simulate_params", desc, gq.simulate, call)


# --- simulate: gains

GAIN_SHAPES = ((2,), (4,), (1,), (3, 1), (1, 3), (3, 3), (0,))


@st.composite
def _bad_gains_call(draw):
    call = draw(_valid_call())
    rng = np.random.default_rng(draw(_SEED))
    k = {f: np.asarray(getattr(call["gains"], f), np.float64) for f in GAIN_FIELDS}
    f = draw(st.sampled_from(GAIN_FIELDS))
    kind = draw(st.sampled_from(("value", "value", "scalar", "shape", "dtype", "type")))
    if kind == "value":
        a = np.array(np.broadcast_to(k[f], (3,)))
        what = draw(st.sampled_from(("zero", "negzero", "neg", "nan", "inf", "-inf")))
        a[draw(st.integers(0, 2))] = {"zero": 0.0, "negzero": -0.0, "neg": -(10.0 ** rng.uniform(-3, 3))}.get(
            what, _NF.get(what)
        )
        k[f] = a
        desc = f"gains.{f} = {a.tolist()}"
    elif kind == "scalar":
        val = draw(st.sampled_from((0.0, -0.0, -1.0, -1e-300, np.nan, np.inf, -np.inf)))
        k[f] = draw(st.sampled_from((val, np.float64(val), np.asarray(val, np.float32))))
        desc = f"gains.{f} = {val!r} (scalar)"
    elif kind == "shape":
        shape = draw(st.sampled_from(GAIN_SHAPES))
        k[f] = np.abs(_reshaped(rng, shape, np.float64)) + 0.5
        desc = f"gains.{f} shape {shape}"
    elif kind == "dtype":
        dn = draw(st.sampled_from(("complex64", "complex128", "bfloat16", "bool")))
        k[f] = _as_dtype(k[f], dn)
        desc = f"gains.{f} dtype {dn}"
    else:
        k = None
        g = draw(st.sampled_from(((1.0, 1.0, 1.0, 1.0), {"kx": 1.0}, None, gq.QuadParams.paper())))
        desc = f"gains of type {type(g).__name__}"
    call["gains"] = gq.Gains(**k) if k is not None else g
    return desc, call


@_cfg("boundary_simulate_gains")
@given(case=_bad_gains_call())
def test_boundary_simulate_rejects_bad_gains(no_compile, case):
    desc, call = case
    _expect_error("boundary_simulate_gains", desc, gq.simulate, call)


# --- simulate: time grid and options

BAD_INTEGRATORS = ("RK4", "rk45", "", " rk4", "rk4 ", "Euler", "lie_euler", "rkmk", None, 4, ("rk4",), ["rk4"])


@st.composite
def _bad_time_options_call(draw):
    call = draw(_valid_call())
    dt = call["dt"]
    n = int(round(call["t_final"] / dt))
    kind = draw(
        st.sampled_from(("dt", "t_final", "not_whole", "too_many", "integrator", "save_every", "motor_limit", "types"))
    )
    if kind == "dt":
        call["dt"] = draw(st.sampled_from((0.0, -0.0, -dt, -1e-300, np.nan, np.inf, -np.inf, np.float64(np.nan))))
        desc = f"dt = {call['dt']!r}"
    elif kind == "t_final":
        call["t_final"] = draw(st.sampled_from((0.0, -dt, dt * 0.5, dt * (1 - 1e-6), np.nan, np.inf, -np.inf)))
        desc = f"t_final = {call['t_final']!r} (dt = {dt!r})"
    elif kind == "not_whole":
        frac = draw(st.floats(1e-4, 1 - 1e-4))
        call["t_final"] = (n + frac) * dt
        desc = f"t_final = {call['t_final']!r} = {n} + {frac} steps of dt = {dt!r}"
    elif kind == "too_many":
        steps = draw(st.sampled_from((2.0**31, 2.0**31 + 1, 2.0**32, 1e12, 1e300)))
        call["dt"] = dt = draw(st.sampled_from((1e-3, 1.0, 1e-9)))
        call["t_final"] = steps * dt
        desc = f"{steps:g} steps (dt = {dt!r}, t_final = {call['t_final']!r})"
    elif kind == "integrator":
        call["integrator"] = draw(st.sampled_from(BAD_INTEGRATORS))
        desc = f"integrator = {call['integrator']!r}"
    elif kind == "save_every":
        bad = [0, -1, -n, n + 1, 2 * n, 1.0, 0.5, True, None, "1"] + [d for d in range(2, n + 2) if n % d]
        call["save_every"] = draw(st.sampled_from(bad))
        desc = f"save_every = {call['save_every']!r} (n_steps = {n})"
    elif kind == "motor_limit":
        call["motor_limit"] = draw(
            st.sampled_from((0.0, -0.0, -1.0, np.nan, np.inf, -np.inf, "abc", 1j, [1.0], np.array([1.0, 2.0])))
        )
        desc = f"motor_limit = {call['motor_limit']!r}"
    else:
        key = draw(st.sampled_from(("dt", "t_final")))
        call[key] = draw(st.sampled_from((None, "abc", [0.01], np.array([0.01, 0.02]), 1j, (0.01,))))
        desc = f"{key} = {call[key]!r}"
    return desc, call


@_cfg("boundary_simulate_time_options")
@given(case=_bad_time_options_call())
def test_boundary_simulate_rejects_bad_time_and_options(no_compile, case):
    desc, call = case
    _expect_error("boundary_simulate_time_options", desc, gq.simulate, call)


# --- simulate: commands (sampled at each segment start by the boundary)


def _xd_sqrt(t, q):  # finite at t0, its derivative is not
    return jnp.sqrt(t - q) * jnp.ones(3)


BAD_CMD_SHAPES = {
    "xd": ((2,), (4,), (3, 1), (), (3, 3)),
    "vd": ((2,), (1, 3), ()),
    "b1d": ((2,), (4,), (3, 1)),
    "Rd": ((3,), (2, 2), (4, 4), (1, 3, 3), (), (9,)),
    "x3d": ((3,), (1,)),
}


@st.composite
def _bad_command_call(draw, kinds=("value", "value", "singular_derivative")):
    """A three-segment maneuver with one bad segment (random), the other two valid."""
    rng = np.random.default_rng(draw(_SEED))
    call = draw(_valid_call())
    call["dt"], call["t_final"], call["save_every"] = DT, TF, 1
    cp = _valid_np(rng)["cp"]
    cp = _tree_np(cp, np.float64)
    seg = draw(st.sampled_from(("vel", "att", "pos")))
    kind = draw(st.sampled_from(kinds))
    cmds = {
        "vel": gq.VelocityCommand(vd=_vd, b1d=_b1d, params=cp["vel"]),
        "att": gq.AttitudeCommand(Rd=_Rd, x3d=_x3d, params=cp["att"]),
        "pos": gq.PositionCommand(xd=_xd, b1d=_b1d, params=cp["pos"]),
    }
    t0 = {"vel": 0.0, "att": T_ATT, "pos": T_POS}[seg]
    if kind == "value":
        v = draw(st.sampled_from([c for c in COMMAND_VARIANTS + REFLECT_VARIANTS if c[0] == seg]))
        _corrupt_command(rng, cp, v)
        desc = f"command of segment {seg} {v}: params {cp[seg]}"
        cmds[seg] = {
            "vel": lambda: gq.VelocityCommand(vd=_vd, b1d=_b1d, params=cp["vel"]),
            "att": lambda: gq.AttitudeCommand(Rd=_Rd, x3d=_x3d, params=cp["att"]),
            "pos": lambda: gq.PositionCommand(xd=_xd, b1d=_b1d, params=cp["pos"]),
        }[seg]()
    elif kind == "shape":
        field = draw(st.sampled_from({"vel": ("vd", "b1d"), "att": ("Rd", "x3d"), "pos": ("xd", "b1d")}[seg]))
        shape = draw(st.sampled_from(BAD_CMD_SHAPES[field]))
        val = np.eye(shape[0], shape[1]) if len(shape) == 2 and field == "Rd" else _reshaped(rng, shape, np.float64)
        main = {"vel": "vd", "att": "Rd", "pos": "xd"}[seg]
        kw = {main: {"vd": (1.0, 0.0, 0.0), "Rd": np.eye(3), "xd": (0.0, 0.0, -1.0)}[main]}
        if seg == "att":
            kw["x3d"] = 0.0
        kw[field] = val
        cmds[seg] = {"vel": gq.VelocityCommand, "att": gq.AttitudeCommand, "pos": gq.PositionCommand}[seg](**kw)
        desc = f"command of segment {seg}: {field} of shape {shape}"
    else:
        seg = draw(st.sampled_from(("vel", "pos")))
        t0 = {"vel": 0.0, "pos": T_POS}[seg]
        cmds[seg] = (
            gq.VelocityCommand(vd=_xd_sqrt, params=np.float64(t0))
            if seg == "vel"
            else gq.PositionCommand(xd=_xd_sqrt, params=np.float64(t0))
        )
        desc = f"command of segment {seg}: sqrt(t - {t0}) (its derivative is infinite at the segment start)"
    call["maneuver"] = gq.Maneuver(
        [gq.Segment(0.0, cmds["vel"]), gq.Segment(T_ATT, cmds["att"]), gq.Segment(T_POS, cmds["pos"])]
    )
    return desc, call


@_cfg("boundary_simulate_command_values")
@given(case=_bad_command_call())
def test_boundary_simulate_rejects_bad_command_values(no_compile, case):
    """Non-finite command values or derivatives at a segment start, R_d not a rotation."""
    desc, call = case
    _expect_error("boundary_simulate_command_values", desc, gq.simulate, call)


@_cfg("boundary_simulate_command_shapes")
@given(case=_bad_command_call(kinds=("shape",)))
def test_boundary_simulate_rejects_bad_command_shapes(no_compile, case):
    """A command output of the wrong shape (x_d, v_d, b1d, R_d, x3d)."""
    desc, call = case
    _expect_error("boundary_simulate_command_shapes", desc, gq.simulate, call)


# --- simulate_batch: a bad value in a random vehicle


@st.composite
def _batch_s0_values_call(draw):
    B = draw(st.integers(1, 8))
    call = _batch_from_call(draw, draw(_valid_call()), B)
    rng = np.random.default_rng(draw(_SEED))
    i = draw(st.integers(0, B - 1))
    s = call["s0"]
    dtype = np.asarray(s.x).dtype
    if draw(st.booleans()):
        v = draw(st.sampled_from(R_VARIANTS))
        R = np.array(s.R)
        R[..., i] = _bad_R(rng, R[..., i], v)
        s = s.replace(R=R.astype(dtype))
        desc = f"s0.R of vehicle {i} of {B}: {v} {R[..., i].tolist()}"
    else:
        f = draw(st.sampled_from(STATE_FIELDS))
        a = np.array(getattr(s, f))
        col = a[..., i].reshape(-1)
        col[draw(st.integers(0, col.size - 1))] = draw(st.sampled_from((np.nan, np.inf, -np.inf)))
        a[..., i] = col.reshape(a.shape[:-1])
        s = s.replace(**{f: a})
        desc = f"s0.{f} of vehicle {i} of {B} non-finite: {a[..., i].tolist()}"
    call["s0"] = s
    return desc, call


@_cfg("boundary_batch_s0_values")
@given(case=_batch_s0_values_call())
def test_boundary_batch_rejects_bad_state_in_any_vehicle(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_s0_values", desc, gq.simulate_batch, call)


BATCH_STATE_SHAPES = {
    "x": ((4, "B"), (2, "B"), (1, "B"), (3,), (3, "B", 1), ("B", 3)),
    "v": ((4, "B"), (1, "B"), (3,)),
    "omega": ((2, "B"), (4, "B"), (3, "B+1")),
    "R": ((3, 4, "B"), (2, 2, "B"), (4, 4, "B"), (3, 3), (3, 3, "B", 1), ("B", 3, 3), (3, 3, "B+1")),
}


@st.composite
def _batch_s0_shapes_dtypes_call(draw, kinds):
    B = draw(st.integers(1, 6))
    call = _batch_from_call(draw, draw(_valid_call()), B)
    rng = np.random.default_rng(draw(_SEED))
    s = call["s0"]
    dtype = np.asarray(s.x).dtype
    kind = draw(st.sampled_from(kinds))
    if kind == "shape":
        f = draw(st.sampled_from(STATE_FIELDS))
        spec = draw(st.sampled_from(BATCH_STATE_SHAPES[f]))
        shape = tuple(B if d == "B" else B + 1 if d == "B+1" else d for d in spec)
        # a "wrong" shape that is the valid one for this B (("B", 3) at B = 3 is (3, B)) is no bad input
        assume(shape != np.shape(getattr(s, f)))
        if f == "R" and len(shape) >= 2 and shape[0] == shape[1] == 3 and shape[-1] != B:
            a = np.broadcast_to(np.eye(3).reshape(3, 3, *([1] * (len(shape) - 2))), shape).astype(dtype)
        else:
            a = _reshaped(rng, shape, dtype)
        s = s.replace(**{f: a})
        desc = f"s0.{f} of shape {shape} (B = {B})"
    elif kind == "dtype":
        f = draw(st.sampled_from(STATE_FIELDS))
        dn = draw(st.sampled_from(BAD_DTYPES))
        s = s.replace(**{f: _as_dtype(getattr(s, f), dn)})
        desc = f"s0.{f} dtype {dn} (B = {B})"
    elif kind == "empty":
        s = jax.tree_util.tree_map(lambda a: np.asarray(a)[..., :0], s)
        call["params_batched"] = call["gains_batched"] = False
        call["params"], call["gains"] = gq.QuadParams.paper(), gq.Gains.paper()
        desc = "empty batch (B = 0)"
    else:
        s = draw(st.sampled_from(((s.x, s.v, s.R, s.omega), None, gq.State.hover())))
        desc = f"s0 of type {type(s).__name__} / single-vehicle State"
    call["s0"] = s
    return desc, call


@_cfg("boundary_batch_s0_shapes")
@given(case=_batch_s0_shapes_dtypes_call(kinds=("shape", "shape", "shape", "empty")))
def test_boundary_batch_rejects_bad_state_shapes(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_s0_shapes", desc, gq.simulate_batch, call)


@_cfg("boundary_batch_s0_dtypes")
@given(case=_batch_s0_shapes_dtypes_call(kinds=("dtype", "dtype", "type")))
def test_boundary_batch_rejects_bad_state_dtypes_and_types(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_s0_dtypes", desc, gq.simulate_batch, call)


@st.composite
def _batch_params_call(draw):
    B = draw(st.integers(1, 8))
    call = _batch_from_call(draw, draw(_valid_call()), B)
    rng = np.random.default_rng(draw(_SEED))
    if not call["params_batched"]:
        P = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * B, -1), call["params"])
        call["params"], call["params_batched"] = P, True
    P = call["params"]
    dtype = np.asarray(call["s0"].x).dtype
    pd = {f: np.array(getattr(P, f), np.float64) for f in PARAM_FIELDS}
    kind = draw(st.sampled_from(("value", "value", "value", "shape", "dtype")))
    if kind == "value":
        i = draw(st.integers(0, B - 1))
        one = {f: a[..., i] for f, a in pd.items()}
        v = draw(st.sampled_from(PARAM_VARIANTS))
        _corrupt_params(rng, one, v)
        for f in PARAM_FIELDS:
            pd[f][..., i] = one[f]
        desc = f"params of vehicle {i} of {B}: {v}: " + ", ".join(
            f"{f}={np.asarray(one[f]).tolist()}" for f in PARAM_FIELDS
        )
        pd = {f: a.astype(dtype) for f, a in pd.items()}
    elif kind == "shape":
        f = draw(st.sampled_from(PARAM_FIELDS))
        shape = draw(
            st.sampled_from(
                {
                    "m": ((), (1, B), (B + 1,)),
                    "J": ((3, B), (2, 2, B), (3, 3), (3, 3, 1, B)),
                    "d": ((), (B, 1)),
                    "c_tf": ((B + 1,),),
                    "g": ((),),
                }[f]
            )
        )
        pd[f] = np.abs(_reshaped(rng, shape, dtype)) + 0.1
        desc = f"batched params.{f} of shape {shape} (B = {B})"
    else:
        f = draw(st.sampled_from(PARAM_FIELDS))
        dn = draw(st.sampled_from(BAD_DTYPES))
        pd[f] = _as_dtype(pd[f], dn)
        desc = f"batched params.{f} dtype {dn}"
    call["params"] = gq.QuadParams(**pd)
    return desc, call


@_cfg("boundary_batch_params")
@given(case=_batch_params_call())
def test_boundary_batch_rejects_bad_params_in_any_vehicle(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_params", desc, gq.simulate_batch, call)


@st.composite
def _batch_gains_call(draw):
    B = draw(st.integers(1, 8))
    call = _batch_from_call(draw, draw(_valid_call()), B)
    rng = np.random.default_rng(draw(_SEED))
    if not call["gains_batched"]:
        K = jax.tree_util.tree_map(lambda a: np.stack([np.broadcast_to(np.asarray(a), (3,))] * B, -1), call["gains"])
        call["gains"], call["gains_batched"] = K, True
    kd = {f: np.array(getattr(call["gains"], f), np.float64) for f in GAIN_FIELDS}
    f = draw(st.sampled_from(GAIN_FIELDS))
    kind = draw(st.sampled_from(("value", "value", "value", "shape", "dtype")))
    if kind == "value":
        i = draw(st.integers(0, B - 1))
        what = draw(st.sampled_from(("zero", "negzero", "neg", "nan", "inf", "-inf")))
        val = {"zero": 0.0, "negzero": -0.0, "neg": -(10.0 ** rng.uniform(-3, 3))}.get(what, _NF.get(what))
        if kd[f].ndim == 2:
            kd[f][draw(st.integers(0, 2)), i] = val
        else:
            kd[f][i] = val
        desc = f"gains.{f} of vehicle {i} of {B} = {kd[f][..., i].tolist()}"
    elif kind == "shape":
        shape = draw(st.sampled_from(((), (2, B), (3, 3, B), (1, B), (B + 1,), (3, B, 1), (B, 3) if B != 3 else (2,))))
        kd[f] = np.abs(_reshaped(rng, shape, np.float64)) + 0.5
        desc = f"batched gains.{f} of shape {shape} (B = {B})"
    else:
        dn = draw(st.sampled_from(("complex64", "complex128", "bfloat16", "bool")))
        kd[f] = _as_dtype(kd[f], dn)
        desc = f"batched gains.{f} dtype {dn}"
    call["gains"] = gq.Gains(**kd)
    return desc, call


@_cfg("boundary_batch_gains")
@given(case=_batch_gains_call())
def test_boundary_batch_rejects_bad_gains_in_any_vehicle(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_gains", desc, gq.simulate_batch, call)


@st.composite
def _batch_shared_options_call(draw):
    """simulate_batch with an invalid shared (unbatched) params/gains, time grid, option or command."""
    kind = draw(st.sampled_from(("params", "gains", "time_options", "time_options", "batch_options", "command")))
    if kind == "params":
        desc, call = draw(_bad_params_call())
    elif kind == "gains":
        desc, call = draw(_bad_gains_call())
    elif kind == "time_options":
        desc, call = draw(_bad_time_options_call())
    elif kind == "command":
        desc, call = draw(_bad_command_call())
    else:
        desc, call = "batch options", draw(_valid_call())
    B = draw(st.integers(1, 5))
    bcall = _batch_from_call(draw, dict(call, s0=gq.State.hover()), B)
    bcall.update({key: call[key] for key in ("dt", "t_final", "integrator", "save_every", "motor_limit", "maneuver")})
    bcall["params"], bcall["params_batched"] = call["params"], False
    bcall["gains"], bcall["gains_batched"] = call["gains"], False
    s0 = bcall["s0"]
    if kind == "batch_options":
        key = draw(st.sampled_from(("outputs", "layout", "chunk_size", "min_fanout")))
        bad = {
            "outputs": ("all", None, "Final", "traj"),
            "layout": ("aos", "SOA", None, ["soa"], "jit"),
            "chunk_size": (0, -64, 1.5, True, "64"),
            "min_fanout": (-1, 1.5, True, "2"),
        }[key]
        bcall[key] = draw(st.sampled_from(bad))
        desc = f"simulate_batch {key} = {bcall[key]!r}"
    if kind == "params" or kind == "gains":  # the shared objects' dtypes follow s0: keep s0 as the call's
        dtype = np.asarray(call["s0"].x).dtype
        bcall["s0"] = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), s0)
    return f"shared: {desc}", bcall


@_cfg("boundary_batch_shared_options")
@given(case=_batch_shared_options_call())
def test_boundary_batch_rejects_bad_shared_inputs_and_options(no_compile, case):
    desc, call = case
    _expect_error("boundary_batch_shared_options", desc, gq.simulate_batch, call)


# --- values valid in float64 but not in the dtype the rollout runs in (s0's)

F32_BAD = (
    ("m", 1e-60, "0 in float32"),
    ("m", 1e300, "inf in float32"),
    ("d", 1e-60, "0 in float32"),
    ("c_tf", 1e-50, "0 in float32"),
    ("g", 1e300, "inf in float32"),
    ("kx", 1e300, "inf in float32"),
    ("kOmega", 1e-60, "0 in float32"),
    ("kR", 1e39, "inf in float32"),
)


@st.composite
def _cast_call(draw):
    call = draw(_valid_call())
    call["s0"] = call["s0"].astype(jnp.float32)
    call["s0"] = gq.State(**{f: np.asarray(getattr(call["s0"], f)) for f in STATE_FIELDS})
    f, val, why = draw(st.sampled_from(F32_BAD))
    val = val * draw(st.sampled_from((1.0, 3.0)))
    if f in GAIN_FIELDS:
        call["gains"] = call["gains"].replace(**{f: draw(st.sampled_from((val, np.float64(val))))})
    else:
        call["params"] = call["params"].replace(**{f: draw(st.sampled_from((val, np.float64(val))))})
    if draw(st.booleans()):
        return f"simulate, float32 s0, {f} = {val!r} (float64; {why})", gq.simulate, call
    bcall = _batch_from_call(draw, call, draw(st.integers(1, 4)))
    bcall["params"], bcall["gains"], bcall["params_batched"], bcall["gains_batched"] = (
        call["params"],
        call["gains"],
        False,
        False,
    )
    return f"simulate_batch, float32 s0, shared {f} = {val!r} (float64; {why})", gq.simulate_batch, bcall


@_cfg("boundary_cast_to_state_dtype")
@given(case=_cast_call())
def test_boundary_rejects_values_invalid_in_the_state_dtype(no_compile, case):
    """params/gains are cast to s0's dtype before the rollout: a float64 value that becomes 0
    or inf in float32 (m, d, c_tf, a gain) is invalid where it is used, and must raise."""
    desc, fn, call = case
    _expect_error("boundary_cast_to_state_dtype", desc, fn, call)


# --- J symmetry: a relative property (the inertia of a 100 mg robot is ~1e-9 kg m^2)


@st.composite
def _asym_J_call(draw):
    call = draw(_valid_call())
    rng = np.random.default_rng(draw(_SEED))
    scale = 10.0 ** (draw(st.sampled_from(range(-10, 3))) + draw(st.floats(0, 1)))  # uniform decades
    J = _spd(rng, 0.0, 0.0, 1.0) * scale
    rel = 10.0 ** (draw(st.sampled_from(range(-3, 0))) + draw(st.floats(0, 1)))
    i, j = rng.choice(3, 2, replace=False)
    J[i, j] += rel * np.abs(J).max()
    dtype = np.asarray(call["s0"].x).dtype
    desc = (
        f"J of scale {scale:.3g} with relative asymmetry {rel:.3g}: J = {J.tolist()}, "
        f"|J - J^T|max / |J|max = {np.abs(J - J.T).max() / np.abs(J).max():.3g}"
    )
    if draw(st.booleans()):
        call["params"] = call["params"].replace(J=J.astype(dtype))
        return "simulate: " + desc, gq.simulate, call
    bcall = _batch_from_call(draw, call, draw(st.integers(1, 4)))
    B = bcall["s0"].x.shape[-1]
    P = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a, dtype)] * B, -1), call["params"])
    Jb = np.array(P.J)
    Jb[..., draw(st.integers(0, B - 1))] = J
    bcall["params"], bcall["params_batched"] = P.replace(J=Jb.astype(dtype)), True
    return "simulate_batch: " + desc, gq.simulate_batch, bcall


@_cfg("boundary_J_asymmetry_scale")
@given(case=_asym_J_call())
def test_boundary_rejects_asymmetric_J_at_any_scale(no_compile, case):
    """A J whose asymmetry is >= 1e-3 of its largest entry is not symmetric, whatever its
    scale (10^-10 to 10^3 kg m^2): simulate and simulate_batch must both refuse it."""
    desc, fn, call = case
    _expect_error("boundary_J_asymmetry_scale", desc, fn, call)


#: tests that fail on the library as it stands (the violations they found): a failing
#: hypothesis test stops at its first failure, so the large profile's >= 1e5 examples must
#: come from the others
KNOWN_FAILING = (
    "boundary_simulate_command_shapes",
    "boundary_batch_s0_shapes",
    "boundary_cast_to_state_dtype",
    "boundary_J_asymmetry_scale",
    "traced_nonfinite_state",
    "traced_reflected_Rd",
    "traced_saturation_nonfinite",
    "traced_motor_limit_bounds",
)


def test_example_budget_of_the_large_profile():
    """The large profile runs >= 1e5 examples (the issue's requirement) even without the
    tests that currently fail (hypothesis stops a test at its first failure)."""
    per = {name: n for name, (_, n) in EXAMPLES.items()}
    per["traced_extreme"] *= 3  # three integrators
    total = sum(n for name, n in per.items() if name not in KNOWN_FAILING)
    assert total >= 100_000, total
