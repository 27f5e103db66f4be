"""Programs that several test files build alike, so that each compiles once per test run.

A compiled program is shared between test files only when they build the identical program (the
same command, dt, number of steps, integrator, dtype and options): within a process by JAX's
jit cache, between the pytest-xdist workers and subprocesses by the run's persistent compilation
cache (tests/conftest.py).  A test that needs a feature of its own keeps its own program.
"""

import geoquad_jax as gq

#: the one-vehicle closed loop: position mode holding a waypoint (b1d = e1), RK4, float64,
#: 1 s at 5 ms (200 steps).  tests/test_simulate.py, test_rollout.py, test_maneuver.py and
#: test_wrong_answers.py simulate it (with their own states, params and gains: arguments).
HOVER = gq.maneuvers.hover((0.5, -0.5, -1.0))
HOVER_DT = 5e-3
HOVER_STEPS = 200
HOVER_T = HOVER_STEPS * HOVER_DT
