"""``geoquad basin``: run a basin-of-attraction study, write chunks, figures and a summary.

    geoquad basin --mode attitude|position|velocity --samples N --t-final T --dt DT --out DIR
                  [--resume [--accept-command-change] | --overwrite] [--omega-max W] [--x64] [--seed S]
                  [--vehicle NAME|FILE.json] [--kx K --kv K --kR K --kOmega K] [--motor-limit FMAX|none]
                  [--mass M] [--inertia J1,J2,J3] [--inertia-scale S]
                  [--chunk-size C] [--sampling haar|stratified] [--host-devices K] [--format png,pdf,svg]

Defaults (attitude mode, 2048 samples, 4 s at dt = 2e-3) finish in about a minute on 2 CPU
cores.  Several machines: start one process per machine with
``--coordinator HOST:PORT --num-processes P --process-id R`` (jax.distributed.initialize);
each takes the chunks i with i % P == R and writes into the shared --out folder.
A process R != 0 first waits up to --coordinator-timeout seconds for a TCP connection to
HOST:PORT (process 0 serves it) and stops with a one-line error if none comes; the same
timeout is given to jax.distributed.initialize (initialization_timeout).  Once connected,
a registration that times out inside JAX still aborts the process (JAX's own fatal error).

--resume continues the study in --out and refuses a folder that holds another study: another
config, chunk size, or command (compared by its fingerprint, a hash of what the command
computes, not by its label), or a chunk computed with another config than the manifest's (a
manifest edited by hand).  --accept-command-change lets a resume keep chunks of a folder whose
command fingerprint differs (nothing else may differ); the manifest then records the earlier
command and, per chunk, the fingerprint it ran.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import re
import socket
import sys
import time

__all__ = ["add_parser", "run"]

_HOST_COUNT_FLAG = "xla_force_host_platform_device_count"
_MANIFEST_RE = re.compile(r"^manifest(?:\.p\d+of\d+)?\.json$")  # manifest.json, manifest.pRofP.json


def _seed(s) -> int:
    from ..cli import nonneg_int

    v = nonneg_int(s)
    if v >= 2**32:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**32), got {s!r}")
    return v


def _coordinator(s) -> str:
    """HOST:PORT (IPv6 hosts in brackets: [::1]:1234)."""
    host, port = _split_address(s)
    if host is None:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with a port in 1..65535, got {s!r}")
    return s


def _split_address(s):
    host, sep, port = str(s).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        return None, None
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, int(port)


def add_study_options(p, what: str = "study"):
    """The options of a basin study that ``geoquad basin`` and ``geoquad sweep`` share (mode,
    samples, horizon, sampling, tolerance level psi1, integrator, host devices, figures, the
    vehicle / gains / rotor-limit group, the plant group, the convergence tolerances);
    :func:`study_config` reads them."""
    from .._cli_options import add_plant_options, add_vehicle_options
    from .._integrators import INTEGRATORS
    from .._parallel import DEFAULT_CHUNK
    from ..cli import add_format, nonneg_float, nonneg_int, open_unit, positive_float, positive_int
    from ._runner import EARLY_CHUNK

    p.add_argument("--mode", choices=("attitude", "position", "velocity"), default="attitude")
    p.add_argument("--samples", type=positive_int, default=2048, help="number of initial conditions (default 2048)")
    p.add_argument(
        "--t-final", type=positive_float, default=4.0, help="horizon [s], a whole number of steps --dt (default 4)"
    )
    p.add_argument("--dt", type=positive_float, default=2e-3, help="step [s] (default 2e-3)")
    p.add_argument("--seed", type=_seed, default=0, help="in [0, 2**32) (default 0)")
    p.add_argument(
        "--chunk-size",
        type=positive_int,
        default=None,
        help=f"samples per compiled call (default: with --resume the folder's; else {EARLY_CHUNK} with early "
        f"decisions, {DEFAULT_CHUNK} with --full-horizon and in sweeps; benchmarks/chunk_size.py, docs/basins.md)",
    )
    ex = p.add_mutually_exclusive_group()
    ex.add_argument("--resume", action="store_true", help=f"continue the {what} in --out (skips finished chunks)")
    ex.add_argument("--overwrite", action="store_true", help=f"replace a {what} already in --out")
    p.add_argument(
        "--omega-max", type=nonneg_float, default=20.0, help="||Omega(0)|| uniform on [0, W] rad/s (default 20)"
    )
    p.add_argument("--sampling", choices=("haar", "stratified"), default="haar")
    p.add_argument("--n-strata", type=positive_int, default=36)
    p.add_argument("--psi1", type=open_unit, default=0.9, help="psi1 in (0, 1) of Props. 3 and 6 (default 0.9)")
    p.add_argument("--x-radius", type=nonneg_float, default=0.0, help="x(0) uniform in a ball of this radius [m]")
    p.add_argument("--v-radius", type=nonneg_float, default=0.0, help="v(0) uniform in a ball of this radius [m/s]")
    p.add_argument("--integrator", default="rk4", choices=sorted(INTEGRATORS))
    p.add_argument(
        "--host-devices",
        type=nonneg_int,
        default=0,
        help="split the CPU into this many JAX host devices, at most one per usable core (default 0: one per "
        "core; 1 disables)",
    )
    p.add_argument(
        "--full-horizon",
        action="store_true",
        help="run every sample to t_final (default: decide a sample converged early where the rule of "
        "docs/basins.md, 'Early decisions', proves it, and give its lane the next sample)",
    )
    p.add_argument("--no-plots", action="store_true")
    add_format(p)
    add_vehicle_options(p)
    add_plant_options(p)
    tg = p.add_argument_group(
        "convergence tolerances (widen them with a disturbance, mismatch or noise: docs/basins.md)"
    )
    for name, default, unit in (("psi", 1e-4, ""), ("omega", 1e-2, " rad/s"), ("x", 1e-2, " m"), ("v", 1e-2, " m/s")):
        what = {"psi": "Psi", "omega": "||e_Omega||", "x": "||e_x||", "v": "||e_v||"}[name]
        tg.add_argument(
            f"--{name}-tol", type=positive_float, default=default, help=f"{what} tolerance{unit} (default {default:g})"
        )
    p.add_argument("--no-progress", action="store_true")


def study_config(args, params, gains, motor_limit, n_samples=None, plant=None):
    """The BasinConfig of :func:`add_study_options`' options (``n_samples``: default --samples;
    ``plant``: the plant options' PlantSpec, :func:`geoquad_jax._cli_options.plant_from_args`)."""
    from . import BasinConfig

    return BasinConfig(
        mode=args.mode,
        n_samples=args.samples if n_samples is None else n_samples,
        seed=args.seed,
        t_final=args.t_final,
        dt=args.dt,
        integrator=args.integrator,
        sampling=args.sampling,
        n_strata=args.n_strata,
        omega_max=args.omega_max,
        x_radius=args.x_radius,
        v_radius=args.v_radius,
        motor_limit=motor_limit,
        psi1=args.psi1,
        psi_tol=args.psi_tol,
        omega_tol=args.omega_tol,
        x_tol=args.x_tol,
        v_tol=args.v_tol,
        params=params,
        gains=gains,
        dtype="float64" if args.x64 else "float32",
        plant=plant,
        early_decisions=not args.full_horizon,
    )


def add_parser(subparsers):
    from ..cli import add_common, nonneg_int, positive_float, positive_int

    p = subparsers.add_parser(
        "basin",
        help="basin-of-attraction study (issue 3): sampled initial attitudes, classification, certified regions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_study_options(p)
    p.add_argument(
        "--accept-command-change",
        action="store_true",
        help="with --resume: accept a folder whose command fingerprint differs (what the command computes, e.g. "
        "after a JAX or geoquad_jax upgrade changed its jaxpr) while everything else matches; its chunks are "
        "kept, the rest computed with this command, and the manifest records which chunk ran which command",
    )
    d = p.add_argument_group("several processes (jax.distributed)")
    d.add_argument(
        "--coordinator",
        type=_coordinator,
        default=None,
        help="HOST:PORT of process 0 for jax.distributed.initialize (needs --num-processes, --process-id)",
    )
    d.add_argument("--num-processes", type=positive_int, default=None, help="P (with --coordinator)")
    d.add_argument("--process-id", type=nonneg_int, default=None, help="R in [0, P) (with --coordinator)")
    d.add_argument(
        "--coordinator-timeout",
        type=positive_float,
        default=60.0,
        help="seconds to wait for the coordinator (process R != 0: a TCP pre-check, then "
        "jax.distributed.initialize's initialization_timeout) (default 60)",
    )
    add_common(p, out_default="basin_out")
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------------
# checks before any computation


def _check_distributed(args):
    from ..cli import CLIError, check_steps

    check_steps(args.dt, args.t_final)
    if args.coordinator is None:
        given = [
            o for o, v in (("--num-processes", args.num_processes), ("--process-id", args.process_id)) if v is not None
        ]
        if given:
            raise CLIError(
                f"{' and '.join(given)} {'need' if len(given) > 1 else 'needs'} --coordinator HOST:PORT "
                "(without it the run is a single process)"
            )
        return
    missing = [o for o, v in (("--num-processes", args.num_processes), ("--process-id", args.process_id)) if v is None]
    if missing:
        raise CLIError(f"--coordinator needs {' and '.join(missing)}")
    if not args.process_id < args.num_processes:
        raise CLIError(f"--process-id must lie in [0, --num-processes = {args.num_processes}), got {args.process_id}")


def _bad_manifest(path, what):
    from ..cli import CLIError

    return CLIError(f"{path}: not a valid basin study manifest ({what}); delete it or use --overwrite / another --out")


def _check_manifests(out: str, pi: int, pc: int, overwrite: bool):
    """Read every manifest run_study will read and check the fields it uses, so that a
    truncated or hand-edited manifest gives an error naming the file (not a KeyError),
    before JAX starts.  (The library validates them fully when run_study reads them.)"""
    own = "manifest.json" if pc == 1 else f"manifest.p{pi}of{pc}.json"
    names = sorted(n for n in os.listdir(out) if _MANIFEST_RE.match(n))
    for path in (os.path.join(out, n) for n in names):
        if overwrite and (pc == 1 or os.path.basename(path) == own):
            continue  # run_study deletes these before reading
        try:
            with open(path, encoding="utf-8") as f:
                m = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise _bad_manifest(path, f"JSON error: {err}") from err
        if not isinstance(m, dict):
            raise _bad_manifest(path, f"expected a JSON object, got {type(m).__name__}")
        for key in ("config", "versions", "chunks"):
            if key in m and not isinstance(m[key], dict):
                raise _bad_manifest(path, f"'{key}' must be an object, got {type(m[key]).__name__}")
        for key in ("process_index", "process_count", "chunk_size"):
            if key in m and (isinstance(m[key], bool) or not isinstance(m[key], int)):
                raise _bad_manifest(path, f"'{key}' must be an integer, got {m[key]!r}")
        for c, meta in m.get("chunks", {}).items():
            if not c.isdigit():
                raise _bad_manifest(path, f"chunk key {c!r} is not a chunk number")
            if not isinstance(meta, dict):
                raise _bad_manifest(path, f"chunk {c}: expected an object, got {type(meta).__name__}")
            for key in ("file", "sha256"):
                if not isinstance(meta.get(key), str) or not meta[key]:
                    raise _bad_manifest(path, f"chunk {c}: missing or invalid '{key}'")
            if os.path.basename(meta["file"]) != meta["file"]:
                raise _bad_manifest(path, f"chunk {c}: 'file' must be a file name in the folder, got {meta['file']!r}")


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one, else
    ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity masks on this OS
        return max(1, os.cpu_count() or 1)


def _check_host_devices(args) -> int:
    """The number of host devices to ask for: ``--host-devices`` (at most one per usable core:
    more devices than cores only adds one compiled program per device, and queues them on the
    same cores) or, for 0, one per usable core."""
    from ..cli import CLIError

    cores = usable_cores()
    if args.host_devices > cores:
        raise CLIError(
            f"--host-devices {args.host_devices} is more than the {cores} CPU core(s) this process may use; "
            f"give at most {cores} (0: one per core)"
        )
    return args.host_devices or cores


def _set_host_devices(n: int, explicit: bool):
    """Ask JAX for n host (CPU) devices; effective only before JAX creates its backends.

    Public routes only: the ``jax_num_cpu_devices`` option (whose update raises RuntimeError
    once the backends exist), else (older JAX without it) XLA_FLAGS, read when the CPU
    backend is created.  An XLA_FLAGS device count set by the user wins."""
    if _HOST_COUNT_FLAG in os.environ.get("XLA_FLAGS", ""):
        if explicit:
            print(f"note: XLA_FLAGS sets --{_HOST_COUNT_FLAG}; --host-devices {n} is ignored", file=sys.stderr)
        return
    if n <= 1:
        return
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except AttributeError:  # no such option in this JAX
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_HOST_COUNT_FLAG}={n}").strip()
    except RuntimeError:  # the backends exist already
        print(
            f"note: JAX backend already initialized; --host-devices {n} has no effect in this process", file=sys.stderr
        )


def _connect_distributed(args):
    """jax.distributed.initialize, with a TCP pre-check of the coordinator for processes != 0
    (JAX itself aborts the whole process, with a C++ stack trace, when it cannot register)."""
    import jax

    from ..cli import CLIError

    host, port = _split_address(args.coordinator)
    timeout = float(args.coordinator_timeout)
    me = f"process {args.process_id} of {args.num_processes}"
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as err:
        raise CLIError(f"--coordinator {args.coordinator}: cannot resolve host {host!r} ({err})", code=1) from err
    if args.process_id != 0:
        print(
            f"geoquad basin: {me}: waiting up to {timeout:g} s for the coordinator at {args.coordinator} ...",
            file=sys.stderr,
            flush=True,
        )
        deadline = time.monotonic() + timeout
        last = None
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CLIError(
                    f"cannot reach the coordinator at {args.coordinator} within {timeout:g} s ({last}); start "
                    "process 0 first, check HOST:PORT and the firewall, or raise --coordinator-timeout",
                    code=1,
                )
            try:
                with socket.create_connection((host, port), timeout=min(left, 2.0)):
                    break
            except OSError as err:
                last = err.strerror or str(err) or type(err).__name__
                time.sleep(min(0.25, max(0.0, deadline - time.monotonic())))
    else:
        print(
            f"geoquad basin: {me}: serving the coordinator at {args.coordinator}; waiting up to {timeout:g} s "
            f"for the other {args.num_processes - 1} process(es) ...",
            file=sys.stderr,
            flush=True,
        )
    kw = dict(coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    if "initialization_timeout" in inspect.signature(jax.distributed.initialize).parameters:
        kw["initialization_timeout"] = max(1, int(math.ceil(timeout)))
    try:
        jax.distributed.initialize(**kw)
    except (RuntimeError, ValueError) as err:
        raise CLIError(f"jax.distributed.initialize failed for {me} at {args.coordinator}: {err}", code=1) from err


def run(args) -> int:
    from ..cli import prepare_out

    # every check before JAX starts or anything computes
    _check_distributed(args)
    n_host = _check_host_devices(args)
    if args.accept_command_change and not args.resume:
        from ..cli import CLIError

        raise CLIError("--accept-command-change applies to --resume only")
    prepare_out(args.out)
    pc = args.num_processes if args.coordinator else 1
    pi = args.process_id if args.coordinator else 0
    _check_manifests(args.out, pi, pc, args.overwrite)
    from .._cli_options import plant_from_args, vehicle_from_args, vehicle_lines

    params, gains, motor_limit, vrec = vehicle_from_args(args)
    plant = plant_from_args(args)

    _set_host_devices(n_host, explicit=bool(args.host_devices))
    import jax

    if args.coordinator:
        _connect_distributed(args)
    from . import plot_study, run_study

    cfg = study_config(args, params, gains, motor_limit, plant=plant)
    print(
        f"geoquad basin: {cfg.mode} mode, {cfg.n_samples} samples, {cfg.n_steps} steps of {cfg.dt:g} s, "
        f"{cfg.dtype}, {jax.local_device_count()} local device(s), process "
        f"{jax.process_index()}/{jax.process_count()} -> {args.out}",
        file=sys.stderr,
    )
    for line in vehicle_lines(vrec):
        print(f"  {line}", file=sys.stderr)
    if cfg.plant is not None:
        print(f"  plant: {cfg.plant.describe()}", file=sys.stderr)
    res = run_study(
        cfg,
        args.out,
        resume=args.resume,
        overwrite=args.overwrite,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
        accept_command_change=args.accept_command_change,
        vehicle=vrec,
    )
    if jax.process_count() > 1:
        print(f"process {jax.process_index()}: {res.n} samples written; gather with geoquad_jax.basin.load_study")
        return 0
    print(res.summary_table())
    t = res.timing
    if t.get("samples"):
        print(f"  compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s for {t['samples']} new samples")
    print(f"  wrote {os.path.join(args.out, 'summary.txt')}")
    if not args.no_plots:
        for p in plot_study(res, args.out, formats=args.format):
            print(f"  wrote {p}")
    return 0
