"""Tests of formulas run in float64.

One test run shares one persistent JAX compilation cache (a temporary folder, removed at the
end): the two pytest-xdist workers and the subprocesses that tests start (CLI children,
kill tests) then compile a program that another process of the same run has compiled once
only.  Only programs whose compile took >= 0.5 s are written.  ``GEOQUAD_TEST_JAX_CACHE=off``
turns it off; a path there keeps the cache in that folder (and does not remove it).
"""

import os
import shutil
import tempfile

# Compile-time settings for the tests' programs (compiles dominate, the horizons are short).
# XLA's own graph passes (fusion, layout) run as for users; only code generation is cheaper:
# LLVM at -O0, machine-code optimisation skipped (three heavy tests alone took 62 s instead of
# 97 s), and XLA:CPU's older loop emitters for fused computations instead of its MLIR fusion
# emitters (measured: a simulate compile 10.4 -> 5.1 CPU-s, a basin chunk 13.6 -> 6.9 CPU-s;
# results agree to rounding).  SUITE_XLA_FLAGS are the flags added; children that must see the
# bits as users get them drop them (tests/test_batch.py).  GEOQUAD_TEST_XLA_O0=off keeps
# XLA's defaults.
SUITE_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
if os.environ.get("GEOQUAD_TEST_XLA_O0", "").strip().lower() != "off":
    _flags = os.environ.get("XLA_FLAGS", "")
    for _f in SUITE_XLA_FLAGS:
        if _f.split("=")[0] not in _flags:
            _flags = (_flags + " " + _f).strip()
    os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402  (after XLA_FLAGS: the CPU backend reads them when it starts)
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

_ENV = "GEOQUAD_TEST_JAX_CACHE"


def _use_cache(path):
    # environment first, so that subprocesses started by tests inherit the same cache
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_configure(config):
    setting = os.environ.get(_ENV, "").strip()
    if setting.lower() == "off":
        return
    if not setting:
        # the controller (or a -n 0 run) makes the folder; xdist workers inherit the variable
        setting = tempfile.mkdtemp(prefix="geoquad-test-jax-cache-")
        os.environ[_ENV] = setting
        config._geoquad_cache_owner = True
    _use_cache(setting)


#: The default tier's files by their measured time, heaviest first (`pytest --durations=0`,
#: summed per file).  pytest-xdist's --dist loadfile hands out whole files in collection order,
#: so starting with the heaviest keeps one worker from running a long file alone at the end.
#: Files not named here follow in their usual order.
HEAVY_FIRST = (
    "test_simulate.py",
    "test_soa.py",
    "test_fuzz.py",
    "test_decide.py",
    "test_basin.py",
    "test_controllers.py",
    "test_sweep.py",
    "test_fingerprint.py",
    "test_plant.py",
    "test_wrong_answers.py",
    "test_batch.py",
    "test_rollout.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept


def pytest_unconfigure(config):
    if getattr(config, "_geoquad_cache_owner", False):
        shutil.rmtree(os.environ.get(_ENV, ""), ignore_errors=True)


@pytest.fixture(scope="module")
def users_fusion_emitters():
    """The module's programs compile with XLA:CPU's default fusion emitters, as users' do
    (``_parallel.COMPILER_OPTIONS``), not the suite's older ones (SUITE_XLA_FLAGS): for
    bit-for-bit claims between two different programs (a sweep cell and its study, a study
    with lanes and its full-horizon run), which hold for the code users get; the older
    emitters can round the same expression differently in two programs."""
    from geoquad_jax import _parallel

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_parallel, "COMPILER_OPTIONS", {**_parallel.COMPILER_OPTIONS, "xla_cpu_use_fusion_emitters": True})
        yield
