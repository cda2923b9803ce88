"""``mecanum-jax bench``: throughput and cost against numpy, scipy and C, side by side."""

from __future__ import annotations

import os
import sys

from ._common import UserError, add_quiet, check_output, enable_float64, examples, write_json

HELP = "throughput and cost against numpy, scipy and C, measured side by side"
DESCRIPTION = """\
Time the same RK4 rollout of the same equations in numpy, C (where a compiler is found),
scipy (solve_ivp, where installed) and the library (float64 and float32, batches of 1 to
65536 variants; vmap and structure of arrays), check that they agree, and measure the cost
of gradients and compilation.  --fit adds the slow rows: fit wall time cold and warm, reverse
mode at 4096 variants, gradient memory at two horizons, the fit against scipy.
On CPU the batched rows use one XLA host device per core (--devices)."""
EPILOG = examples(
    "mecanum-jax bench --quick",
    "mecanum-jax bench --reps 9 --json bench.json",
    "mecanum-jax bench --fit --devices 8    # also the fits, cold and warm, and scipy least_squares (> 10 min)",
    "mecanum-jax bench --fit --skip-scipy-fit --json bench.json",
)

#: The bench measures compile times itself: no persistent compilation cache.
USES_COMPILATION_CACHE = False


def add_parser(subparsers):
    p = subparsers.add_parser("bench", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument(
        "--quick",
        action="store_true",
        help="batches up to 4096 only, 3 repetitions (not --reps), no scipy row",
    )
    p.add_argument(
        "--reps",
        type=int,
        default=5,
        metavar="N",
        help="timed repetitions per row (the median is reported)",
    )
    p.add_argument(
        "--fit",
        action="store_true",
        help="also the slow rows: mecanum-jax fit cold and warm (fresh processes, two recordings, "
        "--starts 4), reverse mode at 4096 variants, gradient memory at 60 s and 240 s, and the "
        "nexus_run fit against scipy least_squares (in all more than 10 minutes)",
    )
    p.add_argument(
        "--skip-scipy-fit",
        action="store_true",
        help="with --fit: leave out the scipy least_squares fit (the slowest row)",
    )
    p.add_argument(
        "--devices",
        type=int,
        metavar="N",
        help="CPU devices to split batches over (default: one per core); only before JAX starts",
    )
    p.add_argument("--json", metavar="PATH", help="write the numbers as JSON (default: not written)")
    add_quiet(p)
    p.set_defaults(handler=run, compilation_cache=USES_COMPILATION_CACHE)
    return p


def run(args) -> int:
    # On CPU, one XLA host device per core, set before JAX starts, so that the batched
    # rows use every core.
    if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        n = args.devices or os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
        ).strip()
    check_output(args.json, [], "--json")
    enable_float64()  # after the device count: the float64 rows must be float64
    try:
        from benchmarks import bench
    except ModuleNotFoundError as e:
        if e.name != "benchmarks":
            raise
        raise UserError(
            "the benchmarks live in the source checkout (benchmarks/); run it from a "
            "clone installed with `pip install -e .`"
        ) from None

    sizes = (1, 64, 4096) if args.quick else (1, 64, 4096, 65536)
    res = bench.run_bench(
        sizes=sizes,
        reps=3 if args.quick else args.reps,
        quick=args.quick,
        fit=args.fit,
        progress=not args.quiet,
        scipy_fit=not args.skip_scipy_fit,
    )
    print(bench.format_table(res))
    if args.json:
        write_json(args.json, res)
    return 0
