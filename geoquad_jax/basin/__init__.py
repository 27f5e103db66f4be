"""Basin-of-attraction studies: sampling, the per-sample summary of the rollout,
classification, certified regions (Props. 1, 3, 4, 6, 7), a chunked resumable sharded
runner, figures and the ``geoquad basin`` command.

Quick start::

    from geoquad_jax import basin
    cfg = basin.BasinConfig(mode="attitude", n_samples=2048, t_final=4.0, dt=2e-3)
    res = basin.run_study(cfg, out="basin_out")         # chunks + manifest in basin_out/
    print(res.summary_table())
    basin.plot_study(res, "basin_out")                   # PNG figures
    atlas = basin.sweep(cfg, ["kR=1:30:20", "kOmega=0.5:8:20"], log=True, out="atlas_out")  # sweep.json, atlas.png
"""

from ..certificates import REGIONS, certified_regions, prop1_omega_bound
from ._analysis import (  # noqa: F401
    binned_fraction,
    summarize,
    summary_table,
    vehicle_of,
    weighted_fraction,
    wilson_interval,
    write_summary,
)
from ._runner import (
    DEFAULT_CHUNK,
    DEFAULT_MICRO,
    EARLY_CHUNK,
    StudyResult,
    compile_chunk,
    default_chunk_size,
    load_study,
    run_study,
    sample_trajectories,
)
from ._sampling import InitialConditions, haar_angle_cdf, sample_initial_conditions, sample_one, uniform_direction
from ._study import (
    BAD_SET_TOL,
    CLASS_NAMES,
    CONVERGED,
    DIVERGED,
    FELL,
    MODES,
    NONFINITE,
    NOT_CONVERGED,
    BasinConfig,
    SampleSummary,
    StepErrors,
    basin_summary,
    classify,
    default_command,
    make_sample_fn,
    summarize_errors,
    summary_init,
    summary_update,
)
from ._sweep import AXES, SweepConfig, SweepResult, cell_summaries, grid_values, load_sweep, parse_grid, sweep


def plot_study(result, out_dir, **kw):
    """Write the study's PNG figures into ``out_dir``; returns their paths (see _plots)."""
    from ._plots import plot_study as _plot

    return _plot(result, out_dir, **kw)


__all__ = [  # what users need; the pieces below stay importable for tests and extensions
    "BasinConfig",
    "StudyResult",
    "run_study",
    "load_study",
    "plot_study",
    "sample_trajectories",
    "sample_initial_conditions",
    "InitialConditions",
    "classify",
    "make_sample_fn",
    "basin_summary",
    "certified_regions",
    "prop1_omega_bound",
    "REGIONS",
    "summarize",
    "summary_table",
    "write_summary",
    "wilson_interval",
    "DEFAULT_CHUNK",
    "EARLY_CHUNK",
    "default_chunk_size",
    "MODES",
    "CLASS_NAMES",
    "CONVERGED",
    "NOT_CONVERGED",
    "DIVERGED",
    "NONFINITE",
    "FELL",
    "BAD_SET_TOL",
    "sweep",
    "load_sweep",
    "SweepConfig",
    "SweepResult",
    "parse_grid",
    "grid_values",
    "cell_summaries",
    "AXES",
]
