"""``mecanum-jax montecarlo``: a vectorised Monte Carlo study from a TOML spec, or fits
of many noisy copies of one run (bias, spread and coverage of the intervals)."""

from __future__ import annotations

from pathlib import Path

from ..studies import distributed
from ._common import (
    DEFAULT_FREE_TEXT,
    UserError,
    add_log_options,
    add_quiet,
    examples,
    free_names,
    join_processes,
    load_log,
    write_csv,
    write_json,
    write_npz,
)

HELP = "vectorised Monte Carlo study from a TOML spec, or fits of noisy copies of a run"
DESCRIPTION = """\
Two studies, both run as batched computations:

  --spec FILE.toml   variants of a drive (a paper scenario or a recording's torques) under
                     distributions over parameters, the initial state and the torques;
                     writes summary.json, variants.npz, variants.csv and montecarlo.png.
  --identify RUN     N realisations of the run's sensors (realistic noise) under its
                     torques and truth, all fitted at once: bias, spread, mean reported
                     standard error, Cramer-Rao bound and coverage of the 95% intervals;
                     writes identification.json and identification.npz.

Variant i draws from (seed, i) alone, so a variant is the same whatever --n, --chunk-size
or the number of devices.  Each variant's draws are written beside its outcomes, and
summary.json ranks what drives the spread (Spearman rank correlation, variance share).

Several processes (hosts) share a study with --coordinator, --num-processes and
--process-id on each (or, under srun, SLURM's environment): the same outputs, bit for bit,
written by process 0."""
EPILOG = examples(
    "mecanum-jax montecarlo --spec study.toml --n 100000 --out mc/",
    "mecanum-jax montecarlo --spec study.toml --n 1000 --seed 7 --chunk-size 512 --out mc-small/",
    "mecanum-jax montecarlo --identify run.mcap --n 50 --free m0,J0,rho1 --out coverage/",
    "srun -n 8 mecanum-jax montecarlo --spec study.toml --n 10000000 --out mc/   # 8 processes",
)


def add_parser(subparsers):
    p = subparsers.add_parser("montecarlo", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    # What is studied: one of the two.
    p.add_argument(
        "--spec",
        metavar="TOML",
        help="the study: drive and distributions ([params.NAME], [initial], [torques]; see docs/montecarlo.md)",
    )
    p.add_argument(
        "--identify",
        metavar="RUN",
        help="instead: fit N noisy copies of RUN (its torques and truth) at once; bias, spread, coverage",
    )
    p.add_argument(
        "--free",
        metavar="NAMES",
        help=f"with --identify: free parameters (default: {DEFAULT_FREE_TEXT})",
    )
    # How many, and where the results go.
    p.add_argument("--n", type=int, required=True, metavar="N", help="number of variants (or realisations)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the draws (variant i draws from seed and i)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FOLDER",
        help="folder for the outputs (made if missing): summary.json, variants.npz/.csv, "
        "montecarlo.png; with --identify identification.json/.npz",
    )
    # How it is computed.
    p.add_argument(
        "--chunk-size",
        type=int,
        default=4096,
        metavar="N",
        help="with --spec: variants per compiled call (bounds the memory; the results do not depend on it)",
    )
    add_quiet(p)
    add_log_options(p)
    distributed.add_arguments(p)
    p.set_defaults(handler=run)
    return p


def output_folder(args) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    return out


def run(args) -> int:
    if args.n < 1:
        raise UserError(f"--n must be at least 1, got {args.n}")
    procs, code = join_processes(args)  # distributed: join the other processes
    if code is not None:  # distributed: this process watched the one that ran the study
        return code
    if args.identify:
        return run_identify(args, procs)
    if args.spec is None:
        raise UserError("give --spec FILE.toml (a study) or --identify RUN (fits of noisy copies of a run)")
    return run_spec(args, procs)


def run_spec(args, procs) -> int:
    """``--spec``: the study of :func:`identification.studies.montecarlo.run_monte_carlo`."""
    import mecanum_jax as mj

    from ..studies.montecarlo import METRICS, MonteCarloSpec, SpecError, run_monte_carlo

    if args.chunk_size is not None and args.chunk_size < 1:
        raise UserError(f"--chunk-size must be positive, got {args.chunk_size}")
    out = output_folder(args)
    spec_path = Path(args.spec)
    if not spec_path.is_file():
        raise UserError(f"--spec: no such file: {spec_path}")
    try:
        spec = MonteCarloSpec.from_toml(spec_path)
    except SpecError as exc:
        raise UserError(str(exc)) from None
    except (mj.LogError, OSError) as exc:  # a run named in the spec that cannot be read
        raise UserError(f"--spec {spec_path}: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    try:
        res = run_monte_carlo(
            spec,
            args.n,
            seed=args.seed,
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            processes=procs,
        )
    except distributed.DistributedError as exc:  # the processes disagree
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    summary = res.summary()
    summary["spec"] = str(spec_path)
    summary["drive"] = spec.name
    print(
        f"{args.n} variants of {spec.name} ({spec.torques.shape[0] * spec.dt:.2f} s each), "
        f"seed {args.seed}, "
        f"{res.wall_time_s:.2f} s"
    )
    print(f"{'metric':<15} {'mean':>11} {'std':>11} {'p5':>11} {'p50':>11} {'p95':>11}")
    for name in METRICS:
        s = summary[name]
        print(f"{name:<15} {s['mean']:>11.5g} {s['std']:>11.4g} {s['p5']:>11.5g} {s['p50']:>11.5g} {s['p95']:>11.5g}")
    for line in res.drivers_lines():
        print(line)
    write_json(str(out / "summary.json"), summary)
    write_npz(str(out / "variants.npz"), **res.arrays())
    write_csv(str(out / "variants.csv"), *res.table())
    from ..report.plots import plot_monte_carlo

    plot_monte_carlo(
        res,
        out / "montecarlo.png",
        title=f"{args.n} variants, spec {spec_path.name}, seed {args.seed}",
    )
    print(f"wrote {out / 'montecarlo.png'}")
    return 0


def run_identify(args, procs) -> int:
    """``--identify RUN``: :func:`identification.studies.coverage.recording_monte_carlo`."""
    import mecanum_jax as mj

    from ..fit.problem import DEFAULT_FREE
    from ..studies.coverage import recording_monte_carlo

    out = output_folder(args)
    log = load_log(args.identify, args=args)
    free = free_names(args, DEFAULT_FREE)
    try:
        res = recording_monte_carlo(
            log,
            n=args.n,
            seed=args.seed,
            free=free,
            source=args.identify,
            progress=not args.quiet,
            processes=procs,
        )
    except (mj.LogError, mj.ParameterError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    summary = res.summary()
    duration = float(log.torques.t[-1] - log.torques.t[0])
    print(
        f"{args.n} noise realisations of {args.identify} ({duration:.1f} s), realistic sensors, "
        f"{res.wall_time_s:.0f} s; {int(res.converged.sum())} converged"
    )
    print(
        f"{'parameter':<10} {'truth':>11} {'bias/std':>9} {'spread':>10} {'mean std':>10} "
        f"{'CRB':>10} "
        f"{'coverage95':>11}"
    )
    for n, s in summary.items():
        print(
            f"{n:<10} {s['truth']:>11.5g} {s['bias_in_std']:>9.2f} {s['spread']:>10.3g} "
            f"{s['mean_reported_std']:>10.3g} {s['crb']:>10.3g} {s['coverage_95']:>11.2f}"
        )
    out.mkdir(parents=True, exist_ok=True)
    write_json(
        str(out / "identification.json"),
        {
            "run": str(args.identify),
            "n": args.n,
            "seed": args.seed,
            "parameters": summary,
            "wall_time_s": res.wall_time_s,
        },
    )
    write_npz(
        str(out / "identification.npz"),
        names=list(res.free),
        estimates=res.estimates,
        std=res.std,
        crb=res.crb,
        converged=res.converged,
    )
    return 0
