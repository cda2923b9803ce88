"""Child process of ``bench --fit``'s timed fits: run one ``mecanum-jax`` command and
write how long it took, split into compilation and the rest, as JSON.

    python -m benchmarks.fit_child OUT.json fit datasets/nexus_run.mcap --quiet
    python -m benchmarks.fit_child OUT.json fit A.mcap --quiet --then fit B.mcap --quiet

With ``--then`` the commands run one after another in the same process, and the times are
the last command's (what a second fit in a process costs, its programs compiled by the
first or not).

JAX reports, through :mod:`jax.monitoring`, how long each program took to trace
(``jaxpr_trace_duration``), to lower to MLIR (``jaxpr_to_mlir_module_duration``) and to
compile or fetch from the persistent cache (``backend_compile_duration``; a cache hit is a
short one), and counts the persistent cache's hits and misses.  They are summed per event
here; the parent (``benchmarks.bench``) starts a fresh process per fit, so that a cold fit
compiles everything and a warm one finds what the cold one left in the cache folder.
"""

from __future__ import annotations

import json
import sys
import time
from collections import defaultdict

START = time.perf_counter()


def main(argv: list[str]) -> int:
    out, command = argv[0], argv[1:]
    import jax.monitoring

    durations: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    counts: dict[str, int] = defaultdict(int)

    def on_duration(event: str, duration_secs: float, **kwargs: str | int) -> None:
        d = durations[event]
        d[0] += duration_secs
        d[1] += 1

    def on_event(event: str, **kwargs: str | int) -> None:
        counts[event] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    t_import = time.perf_counter()
    from identification.cli import main as cli_main

    commands: list[list[str]] = [[]]
    for word in command:
        if word == "--then":
            commands.append([])
        else:
            commands[-1].append(word)
    for earlier in commands[:-1]:
        code = cli_main(earlier)
        if code != 0:
            return code
    durations.clear()
    counts.clear()
    t0 = time.perf_counter()
    code = cli_main(commands[-1])
    t1 = time.perf_counter()
    payload = {
        "exit_code": code,
        "command_s": t1 - t0,  # the command itself, after the imports
        "import_s": t_import - START if len(commands) > 1 else t0 - START,
        "jax_import_s": t_import - START,
        "durations": {k: {"sum_s": v[0], "count": v[1]} for k, v in durations.items()},
        "counts": dict(counts),
    }
    with open(out, "w") as f:
        json.dump(payload, f)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
