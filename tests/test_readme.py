"""The README's code runs as written.

Every ```python block of README.md is executed, in order, in one namespace (later blocks use
names the earlier ones define), after the substitutions of SUBSTITUTIONS, which only shorten
horizons and batch sizes so that the whole README runs in well under a minute. Each
substitution must still match the README, so the table cannot silently fall out of date.
Then a few named results are checked for their types and shapes.

The README and docs/ also must stand on their own: no references to documents users do not
have, and every relative link must point at a file in the repository.
"""

import math
import os
import re

import jax.numpy as jnp
import numpy as np
import pytest

import geoquad_jax as gq

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
DOCS = os.path.join(ROOT, "docs")

# (text in README.md, replacement, why): only horizons and sizes, never the API calls
SUBSTITUTIONS = [
    ("t_final=10.0", "t_final=0.05", "simulate: 50 steps of dt = 1e-3 instead of 10 000"),
    ("t_final=5.0", "t_final=0.05", "simulate_batch: 50 steps instead of 5000"),
    ("t_final=2.0", "t_final=0.05", "the gradient example: 10 steps of dt = 5e-3 instead of 400"),
    ("B = 1024", "B = 8", "a batch of 8 random attitudes instead of 1024"),
]
T_SHORT, DT = 0.05, 1e-3
B_SHORT = 8

_BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def _readme():
    with open(README, encoding="utf-8") as fh:
        return fh.read()


def python_blocks(text):
    return _BLOCK.findall(text)


def substituted(blocks):
    joined = "\n".join(blocks)
    out = list(blocks)
    for old, new, why in SUBSTITUTIONS:
        assert old in joined, f"README no longer contains {old!r} (substitution for: {why}); update SUBSTITUTIONS"
        out = [b.replace(old, new) for b in out]
    return out


@pytest.fixture(scope="module")
def namespace():
    blocks = python_blocks(_readme())
    assert blocks, "README.md has no ```python blocks"
    ns = {"__name__": "readme"}
    for i, code in enumerate(substituted(blocks)):
        exec(compile(code, f"README.md python block {i + 1}", "exec"), ns)  # noqa: S102
    return ns


def test_setup_commands_at_the_top():
    head = "\n".join(_readme().splitlines()[:40])
    assert "pip install . && geoquad maneuver paper" in head
    assert "pip install '.[test]' && pytest" in head


@pytest.mark.slow
def test_readme_blocks_run(namespace):
    ns = namespace
    n = int(round(T_SHORT / DT)) + 1  # samples of a trajectory, t = 0 included

    traj = ns["traj"]  # the two-segment maneuver's trajectory (the last assigned)
    assert isinstance(traj, gq.Trajectory)
    assert traj.t.shape == (n,)
    assert traj.state.x.shape == (n, 3) and traj.state.R.shape == (n, 3, 3)
    assert traj.f.shape == (n,) and traj.M.shape == (n, 3) and traj.Psi.shape == (n,)
    assert np.all(np.isfinite(np.asarray(traj.state.x)))
    assert isinstance(gq.describe_flags(int(traj.flags[-1])), list)

    assert isinstance(ns["circle"], gq.PositionCommand)
    assert isinstance(ns["ctrl"], gq.PositionControl)
    assert isinstance(ns["man"], gq.Maneuver) and len(ns["man"].segments) == 2
    assert isinstance(ns["man7"], gq.Maneuver) and len(ns["man7"].segments) == 5

    fin, B = ns["fin"], ns["B"]
    assert B == B_SHORT
    assert isinstance(fin, gq.BatchFinal)
    assert fin.state.x.shape == (3, B) and fin.state.R.shape == (3, 3, B) and fin.state.omega.shape == (3, B)
    assert fin.flags.shape == (B,)
    assert np.all(np.isfinite(np.asarray(fin.state.x)))
    assert ns["S0"].R.shape == (3, 3, B)

    dloss = ns["dloss"]
    assert jnp.shape(dloss) == () and math.isfinite(float(dloss))

    cert = ns["cert"]
    assert cert.certified is False  # the paper's gains do not satisfy Proposition 3 (docs/certificates.md)
    assert float(cert.margin) < 0


# ---------------------------------------------------------------------------------------
# the documentation stands on its own

_OUTSIDE = ("DESIGN.md", "READING-NOTES", "../shared", "shared/paper", "the issue asked")
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _doc_files():
    files = [README]
    for base, _, names in os.walk(DOCS):
        files += [os.path.join(base, f) for f in sorted(names) if f.endswith(".md")]
    return files


@pytest.mark.parametrize("path", _doc_files(), ids=lambda p: os.path.relpath(p, ROOT))
def test_docs_cite_nothing_outside_the_repository(path):
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    for word in _OUTSIDE:
        assert word not in text, f"{os.path.relpath(path, ROOT)} refers to {word!r}"


@pytest.mark.parametrize("path", _doc_files(), ids=lambda p: os.path.relpath(p, ROOT))
def test_relative_links_resolve(path):
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    missing = []
    for target in _LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor
        rel = target.split("#", 1)[0]
        if not os.path.exists(os.path.normpath(os.path.join(os.path.dirname(path), rel))):
            missing.append(target)
    assert not missing, f"{os.path.relpath(path, ROOT)}: links to missing files {missing}"
