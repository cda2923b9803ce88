"""100,000 variants at once: how far off does the robot end up when the payload position and
the mass are uncertain?

    python examples/monte_carlo.py [OUT_DIR] [--n 100000] [--seed 1]

The study of the README's ``payload.toml``, from Python: the paper's ``forward-right`` ramp
(2 s) for the NEXUS robot whose centre of mass sits at rho1 ~ normal(0.2, 0.03) m (the axles
held: rho1 + rho2 = 0.4 m) and whose chassis mass is m0 ~ normal(20, 2) kg, every draw
truncated to physical values.  Variant ``i`` draws from ``fold_in(PRNGKey(seed), i)``, so the
numbers are the same, bit for bit, whatever the chunk size or number of devices.  Prints the
percentiles of every per-variant summary and writes ``OUT_DIR/summary.json`` and
``OUT_DIR/variants.npz`` (the summaries of every variant, the per-time envelope of the
paths, the first 200 paths).

One process on the local devices; with several CPU cores, start Python with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` to split each chunk over N devices.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import mecanum_jax as mj
from identification import MonteCarloSpec, run_monte_carlo
from identification.studies.montecarlo import METRICS

mj.enable_x64()  # float64, as the command line computes

STUDY = {  # the same keys as a --spec TOML file
    "scenario": "forward-right",
    "dt": 0.01,
    "params": {
        "rho1": {"dist": "normal", "mean": 0.2, "std": 0.03},
        "m0": {"dist": "normal", "mean": 20.0, "std": 2.0},
    },
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", help="output folder (default: a new temporary folder)")
    parser.add_argument("--n", type=int, default=100_000, help="number of variants")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="montecarlo-"))
    out.mkdir(parents=True, exist_ok=True)

    spec = MonteCarloSpec.from_dict(STUDY)
    result = run_monte_carlo(spec, n=args.n, seed=args.seed, chunk_size=4096)
    summary = result.summary()
    # The per-variant summaries, in the column order of result.metrics (the summary also
    # holds the drawn quantities and what drives the spread).
    metrics = METRICS

    print(
        f"{result.n} variants of {spec.name} ({spec.torques.shape[0] * spec.dt:g} s each) in {result.wall_time_s:.1f} s"
    )
    print(f"{'metric':<14} {'mean':>10} {'std':>10} {'p5':>10} {'p50':>10} {'p95':>10}")
    for name in metrics:
        s = summary[name]
        print(f"{name:<14} {s['mean']:>10.4g} {s['std']:>10.4g} {s['p5']:>10.4g} {s['p50']:>10.4g} {s['p95']:>10.4g}")
    offset = summary["final_offset"]
    print(
        f"the robot ends {offset['p50']:.2f} m (median) and up to {offset['p95']:.2f} m (95th percentile) "
        "from where the nominal one does"
    )

    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    # Each variant's draws beside its outcomes, the nominal path and the band of the paths.
    np.savez(out / "variants.npz", **result.arrays())
    print(f"wrote {out / 'summary.json'} and {out / 'variants.npz'}")


if __name__ == "__main__":
    main()
