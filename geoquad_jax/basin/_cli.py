"""``geoquad basin``: run a basin-of-attraction study, write chunks, figures and a summary.

    geoquad basin --mode attitude|position|velocity --samples N --t-final T --dt DT --out DIR
                  [--resume] [--omega-max W] [--motor-limit FMAX] [--x64] [--seed S]
                  [--chunk-size C] [--sampling haar|stratified] [--host-devices K]

Defaults (attitude mode, 2048 samples, 4 s at dt = 2e-3) finish in about a minute on 2 CPU
cores.  Several machines: start one process per machine with
``--coordinator HOST:PORT --num-processes P --process-id R`` (jax.distributed.initialize);
each takes the chunks i with i % P == R and writes into the shared --out folder.
"""

from __future__ import annotations

import os
import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    from ..cli import add_common

    p = subparsers.add_parser(
        "basin",
        help="basin-of-attraction study (issue 3): sampled initial attitudes, classification, certified regions",
        description=__doc__,
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
    )
    p.add_argument("--mode", choices=("attitude", "position", "velocity"), default="attitude")
    p.add_argument("--samples", type=int, default=2048, help="number of initial conditions (default 2048)")
    p.add_argument("--t-final", type=float, default=4.0, help="horizon [s] (default 4)")
    p.add_argument("--dt", type=float, default=2e-3, help="step [s] (default 2e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk-size", type=int, default=1024, help="samples per compiled call (default 1024)")
    p.add_argument("--resume", action="store_true", help="continue the study in --out (skips finished chunks)")
    p.add_argument("--overwrite", action="store_true", help="replace a study already in --out")
    p.add_argument("--omega-max", type=float, default=20.0, help="||Omega(0)|| uniform on [0, W] rad/s (default 20)")
    p.add_argument("--motor-limit", type=float, default=None, help="clip each rotor thrust to [0, FMAX] N (eq. 1)")
    p.add_argument("--sampling", choices=("haar", "stratified"), default="haar")
    p.add_argument("--n-strata", type=int, default=36)
    p.add_argument("--psi1", type=float, default=0.9, help="psi1 of Props. 3 and 6 (default 0.9)")
    p.add_argument("--x-radius", type=float, default=0.0, help="x(0) uniform in a ball of this radius [m]")
    p.add_argument("--v-radius", type=float, default=0.0, help="v(0) uniform in a ball of this radius [m/s]")
    p.add_argument("--integrator", default="rk4")
    p.add_argument(
        "--host-devices",
        type=int,
        default=0,
        help="split the CPU into this many JAX host devices (default: one per core; 1 disables)",
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 for jax.distributed.initialize")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    add_common(p, out_default="basin_out")
    p.set_defaults(func=run)
    return p


def _set_host_devices(n: int):
    """Ask XLA for n host (CPU) devices; effective only before JAX creates its CPU backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or n <= 1:
        return
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    try:  # jax reads XLA_FLAGS when the backend is first created
        from jax._src import xla_bridge

        if getattr(xla_bridge, "_backends", None):
            print(
                f"note: JAX backend already initialized; --host-devices {n} has no effect in this process",
                file=sys.stderr,
            )
    except Exception:  # noqa: BLE001
        pass


def run(args) -> int:
    n_host = args.host_devices or (os.cpu_count() or 1)
    _set_host_devices(n_host)
    import jax

    if args.coordinator:
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
        )
    from . import BasinConfig, plot_study, run_study

    try:
        cfg = BasinConfig(
            mode=args.mode,
            n_samples=args.samples,
            seed=args.seed,
            t_final=args.t_final,
            dt=args.dt,
            integrator=args.integrator,
            sampling=args.sampling,
            n_strata=args.n_strata,
            omega_max=args.omega_max,
            x_radius=args.x_radius,
            v_radius=args.v_radius,
            motor_limit=args.motor_limit,
            psi1=args.psi1,
            dtype="float64" if args.x64 else "float32",
        )
        print(f"geoquad basin: {cfg.mode} mode, {cfg.n_samples} samples, {cfg.n_steps} steps of {cfg.dt:g} s, "
              f"{cfg.dtype}, {jax.local_device_count()} local device(s), process "
              f"{jax.process_index()}/{jax.process_count()} -> {args.out}", file=sys.stderr)
        res = run_study(
            cfg,
            args.out,
            resume=args.resume,
            overwrite=args.overwrite,
            chunk_size=args.chunk_size,
            progress=not args.no_progress,
        )
    except ValueError as err:
        print(f"geoquad basin: error: {err}", file=sys.stderr)
        return 2
    if jax.process_count() > 1:
        print(f"process {jax.process_index()}: {res.n} samples written; gather with geoquad_jax.basin.load_study")
        return 0
    print(res.summary_table())
    t = res.timing
    if t.get("samples"):
        print(f"  compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s for {t['samples']} new samples")
    if not args.no_plots:
        for p in plot_study(res, args.out):
            print(f"  wrote {p}")
    with open(os.path.join(args.out, "summary.txt"), "w") as f:
        f.write(res.summary_table() + "\n")
    return 0
