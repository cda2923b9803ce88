"""``mecanum-jax bench``: throughput and cost measured side by side, in one run.

Everything here is measured in the same process on the same machine: medians of several
repetitions after a warm-up, compile time reported apart.  The rows:

- forward rollout throughput in variant-steps per second (variants x RK4 steps / s) of
  this library (body form; float64 and float32; the batch split over every local device),
  of plain vectorised numpy (the same RK4 of the inertial equations (2.43)-(2.45), what a
  user without this project would write), of ``scipy.integrate.solve_ivp`` per variant,
  and of a compiled C loop (``bench_rk4.c``, built with the system compiler if present);
- gradient cost: ``value_and_grad`` and ``jacfwd`` (6 parameters) of a rollout loss over
  the forward cost, and the temporary memory XLA plans for the gradient of a 60 s, 1 kHz
  rollout, with and without checkpointing;
- compile time of the main rollout;
- (``--fit``) the NEXUS fit against ``scipy.optimize.least_squares`` with finite-difference
  Jacobians on the numpy model: wall time and parameter error for both.

All rollouts integrate the same torques from the same states; the final states of numpy,
C and this library's inertial form are compared, so a faster row cannot be a wrong one.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .baselines import (  # noqa: F401  (re-exported: importable from here as before)
    PARAM_ORDER,
    build_c,
    c_rollout,
    complex_torques,
    has_scipy,
    median_time,
    numpy_rhs,
    numpy_rollout,
    vehicle_variants,
)
from .scipy_fit import SCIPY_BUDGET_S, fit_comparison  # noqa: F401  (re-exported)

# -- this library ---------------------------------------------------------------------------


def _over_devices(batched, dtype):
    """``batched(P, torques, h)`` with the variants ``P`` split evenly over the local
    devices (all on one where they do not divide), the results joined."""
    import jax

    devices = jax.local_devices()

    def run(P, torques, h):
        n_dev = len(devices) if len(P) % len(devices) == 0 else 1
        shares = np.split(np.asarray(P, dtype), n_dev)
        tq = np.asarray(torques, dtype)
        outs = [batched(jax.device_put(s, d), jax.device_put(tq, d), dtype(h)) for s, d in zip(shares, devices[:n_dev])]
        return np.concatenate([np.asarray(o) for o in outs])

    return run


def _jax_rollout(form: str, dtype):
    """A compiled-per-shape function (P (n, 12), torques (T, 4)) -> final states (n, 10),
    the batch split evenly over the local devices (each share on its own device)."""
    import jax
    import jax.numpy as jnp

    import mecanum_jax as mj

    def one(row, torques, h):
        p = mj.Params(**{k: row[i] for i, k in enumerate(PARAM_ORDER)})
        z = jnp.zeros(3, dtype)
        s = mj.final_state(p, mj.State(z, z, jnp.zeros(4, dtype)), torques, h, form=form)
        return jnp.concatenate([s.pose, s.velocity, s.wheel_angles])

    batched = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
    return _over_devices(batched, dtype), batched


def _jax_soa_rollout(dtype):
    """As :func:`_jax_rollout` (body form), through :func:`mecanum_jax.final_states`: the
    batch as structure of arrays, each state component an (n,) array."""
    import jax
    import jax.numpy as jnp

    import mecanum_jax as mj

    def batch(P, torques, h):
        p = mj.Params(**{k: P[:, i] for i, k in enumerate(PARAM_ORDER)})
        n = P.shape[0]
        z = jnp.zeros((n, 3), dtype)
        s = mj.final_states(p, mj.State(z, z, jnp.zeros((n, 4), dtype)), torques, h)
        return jnp.concatenate([s.pose, s.velocity, s.wheel_angles], axis=1)

    batched = jax.jit(batch)
    return _over_devices(batched, dtype), batched


def _machine() -> str:
    import jax

    dev = jax.local_devices()
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} CPU threads; JAX {jax.__version__} on {len(dev)} {dev[0].platform} "
        f"device(s) ({dev[0].device_kind})"
    )


def run_bench(
    sizes=(1, 64, 4096, 65536),
    reps: int = 5,
    quick: bool = False,
    fit: bool = False,
    progress: bool = True,
    scipy_fit: bool = True,
) -> dict:
    import jax.numpy as jnp

    import mecanum_jax as mj

    mj.enable_x64()  # the float64 rows are float64; the float32 rows pass float32 inputs

    def say(text):
        if progress:
            print(text, file=sys.stderr, flush=True)

    h = 1e-3
    steps_for = {1: 2000, 64: 1000, 4096: 200, 65536: 50}
    results: dict = {"machine": _machine(), "rows": [], "notes": []}
    c_fn, c_desc = build_c()
    results["c_compiler"] = c_desc
    runners = {
        ("body", "float64"): _jax_rollout("body", np.float64),
        ("body", "float32"): _jax_rollout("body", np.float32),
        ("inertial", "float64"): _jax_rollout("inertial", np.float64),
        ("soa", "float64"): _jax_soa_rollout(np.float64),
        ("soa", "float32"): _jax_soa_rollout(np.float32),
    }
    # compile time of the main rollout (body form, float64, 4096 variants)
    P = vehicle_variants(4096)
    tq = complex_torques(200, h)
    t = time.perf_counter()
    runners[("body", "float64")][1].lower(jnp.asarray(P), jnp.asarray(tq), jnp.float64(h)).compile()
    results["compile_s"] = time.perf_counter() - t
    for n in sizes:
        T = steps_for.get(n, max(20, int(2e5 / n)))
        P, tq = vehicle_variants(n), complex_torques(T, h)
        work = n * T
        row = {"variants": n, "steps": T}
        say(f"bench: {n} variants x {T} steps")
        ref = numpy_rollout(P, tq, h)
        body64 = None
        row["numpy_f64"] = work / median_time(lambda: numpy_rollout(P, tq, h), max(1, reps // 2 if n >= 4096 else reps))
        for (form, dt_name), (fn, _) in runners.items():
            out = fn(P, tq, h)
            row[f"jax_{form}_{dt_name}"] = work / median_time(lambda: fn(P, tq, h), reps)
            if (form, dt_name) == ("inertial", "float64"):
                row["jax_inertial_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
            if (form, dt_name) == ("body", "float64"):
                row["jax_body_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
                body64 = out
            if (form, dt_name) == ("soa", "float64") and body64 is not None:
                # the same computation as the body form, laid out differently: rounding only
                row["jax_soa_vs_body_max_rel"] = float(np.max(np.abs(out - body64)) / np.max(np.abs(body64)))
        if c_fn is not None:
            out = c_rollout(c_fn, P, tq, h)
            row["c_f64"] = work / median_time(lambda: c_rollout(c_fn, P, tq, h), reps)
            row["c_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
        if n <= 64 and not quick and has_scipy():
            from scipy.integrate import solve_ivp

            def scipy_all():
                for prow in P[: min(n, 4)]:

                    def f(t, y, prow=prow):
                        i = min(int(t / h), T - 1)
                        return numpy_rhs(prow[None], y[None], tq[i])[0]

                    solve_ivp(f, (0, T * h), np.zeros(10), method="DOP853", rtol=1e-10, atol=1e-12)

            row["scipy_dop853_per_variant"] = min(n, 4) * T / median_time(scipy_all, 1)
        results["rows"].append(row)
        say("  " + ", ".join(f"{k} {v:.3g}" for k, v in row.items() if isinstance(v, float)))
    say("bench: gradient of one trajectory")
    results["gradient"] = _gradient_costs(reps)
    if not has_scipy():
        results["notes"].append("scipy is not installed (pip install -e '.[bench]'): no scipy rows")
    if fit:
        results["fit_timings"] = fit_timings(say)
        say("bench: reverse mode at 4096 variants")
        results["reverse"] = reverse_mode_cost(4096, 200, max(3, reps // 2))
        say("bench: gradient memory at 60 s and 240 s")
        results["gradient_memory"] = gradient_memory((60.0, 240.0))
    if fit and scipy_fit and has_scipy():
        results["fit"] = fit_comparison(say)
    return results


def _gradient_costs(reps: int) -> dict:
    import jax
    import jax.numpy as jnp

    import mecanum_jax as mj

    p0 = mj.nexus_params(b=0.002, tau_c=0.01, omega_s=1.0)
    names = ("m0", "J0", "J1", "rho1", "b", "tau_c")
    h = 1e-3

    def loss_of(T, checkpoint=False):
        tq = jnp.asarray(complex_torques(T, h))

        def loss(v):
            p = p0.replace(**dict(zip(names, v)))
            s = mj.final_state(p, mj.rest_state(), tq, h, checkpoint=checkpoint)
            return jnp.sum(s.pose**2) + jnp.sum(s.wheel_angles**2)

        return loss

    v0 = jnp.asarray([float(getattr(p0, n)) for n in names])
    loss = loss_of(10000)
    fwd = jax.jit(loss)
    vg = jax.jit(jax.value_and_grad(loss))
    jf = jax.jit(jax.jacfwd(loss))
    t_f = median_time(lambda: fwd(v0).block_until_ready(), reps)
    t_g = median_time(lambda: jax.block_until_ready(vg(v0)), reps)
    t_j = median_time(lambda: jf(v0).block_until_ready(), reps)
    vg_ck = jax.jit(jax.value_and_grad(loss_of(10000, checkpoint=True)))
    t_gc = median_time(lambda: jax.block_until_ready(vg_ck(v0)), reps)
    out: dict[str, float | None] = {
        "steps": 10000,
        "forward_s": t_f,
        "value_and_grad_over_forward": t_g / t_f,
        "value_and_grad_checkpointed_over_forward": t_gc / t_f,
        "jacfwd_6_over_forward": t_j / t_f,
    }
    for ck in (False, True):
        out[f"grad_60s_temp_MiB_checkpoint_{ck}"] = _grad_temp_mib(60000, ck)
    return out


_LOSS_NAMES = ("m0", "J0", "J1", "rho1", "b", "tau_c")


def _loss_fn(T: int, h: float = 1e-3, checkpoint: bool = False):
    """The gradient rows' loss of 6 parameters: squared final pose and wheel angles of a
    T-step rollout (body form) from rest, and its starting point."""
    import jax.numpy as jnp

    import mecanum_jax as mj

    p0 = mj.nexus_params(b=0.002, tau_c=0.01, omega_s=1.0)
    tq = jnp.asarray(complex_torques(T, h))

    def loss(v):
        p = p0.replace(**dict(zip(_LOSS_NAMES, v)))
        s = mj.final_state(p, mj.rest_state(), tq, h, checkpoint=checkpoint)
        return jnp.sum(s.pose**2) + jnp.sum(s.wheel_angles**2)

    return loss, jnp.asarray([float(getattr(p0, n)) for n in _LOSS_NAMES])


def _grad_temp_mib(T: int, checkpoint: bool) -> float | None:
    """Temporary memory XLA plans for ``jax.grad`` of the T-step loss [MiB] (compiled,
    not run: ``memory_analysis()`` of the compiled program)."""
    import jax

    loss, v0 = _loss_fn(T, checkpoint=checkpoint)
    mem = jax.jit(jax.grad(loss)).lower(v0).compile().memory_analysis()
    return (mem.temp_size_in_bytes / 2**20) if mem is not None else None


def gradient_memory(horizons_s=(60.0, 240.0), h: float = 1e-3) -> dict:
    """``bench --fit``: the temporary memory of the gradient of one trajectory's loss at
    each horizon (steps of ``h``), plain scan and checkpointed (one rematerialised
    interval per step), and the ratio of the longest to the shortest horizon."""
    out: dict = {"step_s": h, "horizons_s": list(horizons_s)}
    for ck in (False, True):
        key = "checkpointed" if ck else "plain"
        out[key] = [_grad_temp_mib(int(round(H / h)), ck) for H in horizons_s]
        first, last = out[key][0], out[key][-1]
        out[f"{key}_ratio"] = last / first if first and last else None
    return out


def reverse_mode_cost(n: int = 4096, T: int = 200, reps: int = 3) -> dict:
    """``bench --fit``: ``value_and_grad`` of the summed loss of ``n`` variants (each its
    own 6 parameters, ``jax.vmap`` of the one-trajectory loss, T steps, one device) over
    the forward pass of the same batch; plain and checkpointed."""
    import jax
    import jax.numpy as jnp

    loss1, v0 = _loss_fn(T)
    loss1_ck, _ = _loss_fn(T, checkpoint=True)
    rng = np.random.default_rng(0)
    V = jnp.asarray(np.asarray(v0)[None, :] * rng.uniform(0.95, 1.05, (n, len(v0))))

    def batch(loss):
        return lambda V: jnp.sum(jax.vmap(loss)(V))

    fwd = jax.jit(batch(loss1))
    vg = jax.jit(jax.value_and_grad(batch(loss1)))
    vg_ck = jax.jit(jax.value_and_grad(batch(loss1_ck)))
    t_f = median_time(lambda: fwd(V).block_until_ready(), reps)
    t_g = median_time(lambda: jax.block_until_ready(vg(V)), reps)
    t_gc = median_time(lambda: jax.block_until_ready(vg_ck(V)), reps)
    return {
        "variants": n,
        "steps": T,
        "forward_s": t_f,
        "value_and_grad_over_forward": t_g / t_f,
        "value_and_grad_checkpointed_over_forward": t_gc / t_f,
    }


# -- fit wall time, cold and warm -------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
BACKEND_EVENT = "/jax/core/compile/backend_compile_duration"


def _child_env(cache_dir) -> dict:
    """The environment of a timed command: its persistent compilation cache at
    ``cache_dir`` (or off), without the bench's own CPU device count, the source tree on
    the path."""
    from mecanum_jax.timing import CACHE_ENV

    env = dict(os.environ)
    env[CACHE_ENV] = str(cache_dir) if cache_dir is not None else "off"
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    else:
        env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [x for x in [env.get("PYTHONPATH")] if x])
    return env


def timed_command(argv: list[str], cache_dir, timeout: float = 3600.0) -> dict:
    """Run ``mecanum-jax ARGV`` in a fresh Python process (``benchmarks.fit_child``) with
    JAX's persistent compilation cache in ``cache_dir`` (None: off) and return its times:
    ``wall_s`` (the whole process, imports included, as the parent saw it),
    ``command_s`` (the command after the imports), ``compile_s`` (XLA compiling, or
    fetching from the cache, summed over ``backend_compile`` events), ``trace_lower_s``
    (tracing and lowering to MLIR, summed over events: nested traces count in each),
    ``run_s = command_s - compile_s`` (everything but XLA: tracing, Python, the numerics),
    the persistent cache's hits and misses, the exit code and the command's stdout."""
    with tempfile.TemporaryDirectory(prefix="mecanum-bench-child-") as tmp:
        out = Path(tmp) / "child.json"
        t = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "benchmarks.fit_child", str(out), *argv],
            env=_child_env(cache_dir),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        wall = time.perf_counter() - t
        if not out.exists():
            raise RuntimeError(f"mecanum-jax {' '.join(argv)} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
        child = json.loads(out.read_text())
    d = child["durations"]

    def total(event):
        return d.get(event, {}).get("sum_s", 0.0)

    counts = child["counts"]
    return {
        "wall_s": wall,
        "command_s": child["command_s"],
        "import_s": child["import_s"],
        "compile_s": total(BACKEND_EVENT),
        "compiles": d.get(BACKEND_EVENT, {}).get("count", 0),
        "trace_lower_s": total(TRACE_EVENT) + total(LOWER_EVENT),
        "run_s": child["command_s"] - total(BACKEND_EVENT),
        "cache_hits": counts.get("/jax/compilation_cache/cache_hits", 0),
        "cache_misses": counts.get("/jax/compilation_cache/cache_misses", 0),
        "exit_code": child["exit_code"],
        "stdout": proc.stdout,
    }


def _write_vehicle(path: Path, values: dict[str, float]) -> Path:
    path.write_text("[vehicle]\n" + "".join(f"{k} = {float(v)!r}\n" for k, v in values.items()))
    return path


#: The ``--fit`` fits, in order: (label, recording, cache folder, condition, extra options).
#: A condition is "cold" (empty cache folder), "warm" (the same command again), "after"
#: (another recording's fit filled the folder) or "same process" (after a fit of the 60 s
#: recording in the same process, the cache folder empty: what it compiled is all there is).
FIT_JOBS = (
    ("60 s", "long", "a", "cold", ()),
    ("60 s", "long", "a", "warm", ()),
    ("16 s", "short", "a", "after", ()),
    ("16 s", "short", "d", "same process", ()),
    ("16 s", "short", "b", "cold", ()),
    ("16 s", "short", "b", "warm", ()),
    ("60 s; --starts 4 from 1.5x truth", "long", "c", "cold", ("--starts", "4", "--vehicle", "{off}")),
)


def fit_timings(say, jobs=FIT_JOBS, short_scenario: str = "complex", fit_options: tuple[str, ...] = ()) -> dict:
    """``bench --fit``: wall time of ``mecanum-jax fit`` (default options) cold and warm.

    Two recordings: the bundled 60 s ``nexus_run`` and a shorter one that ``mecanum-jax
    simulate`` makes (``short_scenario``, realistic sensors, ``nexus_run``'s true
    parameters); both fits start from the nominal NEXUS vehicle (``nexus_run``'s vehicle
    metadata).  Each fit is a fresh process (:func:`timed_command`); "cold" has an empty
    cache folder, "warm" repeats the command with the folder the cold one filled, "after"
    fits the other recording with the folder a 60 s fit filled.  The ``--starts 4`` fit
    starts from every free parameter 1.5x its true value (rho1 moved by as much, rho1 +
    rho2 held)."""
    import mecanum_jax as mj

    long_run = ROOT / "datasets" / "nexus_run.mcap"
    meta = mj.load_run(long_run, warn=False)
    truth, nominal = meta.truth, meta.vehicle
    rows = []
    with tempfile.TemporaryDirectory(prefix="mecanum-bench-fit-") as tmp:
        tmpd = Path(tmp)
        truth_toml = _write_vehicle(tmpd / "truth.toml", truth)
        nominal_toml = _write_vehicle(tmpd / "nominal.toml", nominal)
        off = dict(truth)
        for k in ("m0", "J0", "J1", "rho1", "b", "tau_c"):
            off[k] = 1.5 * truth[k]
        off["rho2"] = truth["rho1"] + truth["rho2"] - off["rho1"]
        off_toml = _write_vehicle(tmpd / "off.toml", off)
        short = tmpd / f"{short_scenario}.mcap"
        if any(rec == "short" for _, rec, *_ in jobs):
            say(f"bench: recording {short_scenario} with mecanum-jax simulate (realistic sensors)")
            r = timed_command(
                [
                    "simulate",
                    "--scenario",
                    short_scenario,
                    "--noise",
                    "realistic",
                    "--params",
                    str(truth_toml),
                    "--out",
                    str(short),
                ],
                None,
            )
            if r["exit_code"] != 0:
                raise RuntimeError(f"mecanum-jax simulate failed: {r['stdout']}")
        lengths = {"long": mj.load_run(long_run, warn=False), "short": None}
        for label, rec, cache, condition, extra in jobs:
            path = long_run if rec == "long" else short
            run = lengths[rec] or mj.load_run(path, warn=False)
            lengths[rec] = run
            extra = tuple(x.format(off=off_toml) for x in extra)
            vehicle = () if "--vehicle" in extra else ("--vehicle", str(nominal_toml))
            fit_out = tmpd / "fit.json"
            argv = ["fit", str(path), *vehicle, *extra, *fit_options, "--quiet", "--out", str(fit_out)]
            if condition == "same process":
                first = ["fit", str(long_run), *vehicle, *fit_options, "--quiet", "--out", str(tmpd / "first.json")]
                argv = first + ["--then"] + argv
            where = "after a 60 s fit in the same process" if condition == "same process" else "in a fresh process"
            say(f"bench: fit ({label} recording), {condition}, {where}")
            r = timed_command(argv, tmpd / f"cache-{cache}")
            est = json.loads(fit_out.read_text())["estimates"] if fit_out.exists() else {}
            errors = {n: abs(e["value"] / truth[n] - 1) for n, e in est.items() if truth.get(n)}
            fit_out.unlink(missing_ok=True)
            row = {
                "recording": label,
                "duration_s": float(run.torques.t[-1] - run.torques.t[0]) if run.torques is not None else None,
                "condition": condition,
                "options": " ".join([*extra, *fit_options]).replace(str(off_toml), "off.toml"),
                "worst_rel_error": max(errors.values()) if errors else None,
                **{k: v for k, v in r.items() if k != "stdout"},
            }
            rows.append(row)
            say(
                f"  {row['wall_s']:.1f} s wall ({row['compile_s']:.1f} s compiling, {row['compiles']} programs, "
                f"{row['cache_hits']} cache hits), worst relative error "
                + ("-" if row["worst_rel_error"] is None else f"{row['worst_rel_error']:.1e}")
                + ("" if row["exit_code"] == 0 else f", exit code {row['exit_code']}")
            )
    return {"rows": rows}


def format_table(res: dict) -> str:
    lines = [
        f"machine: {res['machine']}",
        f"C yardstick: {res['c_compiler']}",
        f"compile time of the main rollout (body form, float64, 4096 variants x 200 steps): {res['compile_s']:.2f} s",
        "",
        "forward RK4 throughput, variant-steps per second (median of repetitions after warm-up):",
        "(jax f64, f32: vmap of final_state, body form; SoA f64, f32: final_states, the same equations with "
        "the batch as structure of arrays)",
        f"{'variants':>9} {'steps':>6} {'numpy f64':>11} {'jax f64':>11} {'jax f32':>11} {'jax inert.':>11} "
        f"{'SoA f64':>11} {'SoA f32':>11} {'C f64':>11} {'scipy':>9} {'jax/numpy':>10} {'jax/C':>7} "
        f"{'SoA/C':>7} {'SoA32/C':>8}",
    ]

    def num(v, fmt=".3g"):
        return "-" if v is None else format(v, fmt)

    for r in res["rows"]:
        c = r.get("c_f64")
        jax64 = r["jax_body_float64"]
        cells = [
            num(r["numpy_f64"]),
            num(jax64),
            num(r["jax_body_float32"]),
            num(r["jax_inertial_float64"]),
            num(r.get("jax_soa_float64")),
            num(r.get("jax_soa_float32")),
            num(c),
            num(r.get("scipy_dop853_per_variant")),
            num(jax64 / r["numpy_f64"], ".1f"),
            num(jax64 / c if c else None, ".2f"),
            num(r["jax_soa_float64"] / c if c and "jax_soa_float64" in r else None, ".2f"),
            num(r["jax_soa_float32"] / c if c and "jax_soa_float32" in r else None, ".2f"),
        ]
        widths = (11, 11, 11, 11, 11, 11, 11, 9, 10, 7, 7, 8)
        lines.append(f"{r['variants']:>9} {r['steps']:>6} " + " ".join(f"{x:>{w}}" for x, w in zip(cells, widths)))
    worst = max(max(r["jax_inertial_vs_numpy_max_abs"], r.get("c_vs_numpy_max_abs", 0.0)) for r in res["rows"])
    worst_body = max(r["jax_body_vs_numpy_max_abs"] for r in res["rows"])
    lines.append(
        f"(final states agree: jax inertial and C vs numpy to {worst:.1e}; the body form, a different "
        f"RK4 discretisation of the same equations, to {worst_body:.1e}"
        + (
            f"; SoA f64 vs jax f64 to {max(soa):.1e} of the largest state component)"
            if (soa := [r["jax_soa_vs_body_max_rel"] for r in res["rows"] if "jax_soa_vs_body_max_rel" in r])
            else ")"
        )
    )
    g = res["gradient"]
    lines += [
        "",
        f"gradient of a {g['steps']}-step rollout loss (one trajectory, forward {g['forward_s'] * 1e3:.1f} ms): "
        f"value_and_grad {g['value_and_grad_over_forward']:.1f}x the forward cost "
        f"({g['value_and_grad_checkpointed_over_forward']:.1f}x checkpointed), "
        f"jacfwd over 6 parameters {g['jacfwd_6_over_forward']:.1f}x",
        f"temporary memory for the gradient of a 60 s, 1 kHz rollout: "
        f"{g['grad_60s_temp_MiB_checkpoint_False']:.1f} MiB plain, {g['grad_60s_temp_MiB_checkpoint_True']:.1f} MiB checkpointed",
    ]
    if "reverse" in res:
        rv = res["reverse"]
        lines += [
            "",
            "reverse mode, value_and_grad of the rollout loss over the forward pass of the same batch (6 parameters "
            "per variant):",
            f"{'variants':>9} {'steps':>6} {'forward':>10} {'plain':>7} {'checkpointed':>13}",
            f"{1:>9} {g['steps']:>6} {g['forward_s'] * 1e3:>8.1f}ms {g['value_and_grad_over_forward']:>6.1f}x "
            f"{g['value_and_grad_checkpointed_over_forward']:>12.1f}x",
            f"{rv['variants']:>9} {rv['steps']:>6} {rv['forward_s'] * 1e3:>8.1f}ms "
            f"{rv['value_and_grad_over_forward']:>6.1f}x {rv['value_and_grad_checkpointed_over_forward']:>12.1f}x",
        ]
    if "gradient_memory" in res:
        gm = res["gradient_memory"]
        hs = gm["horizons_s"]
        lines += [
            "",
            f"temporary memory of the gradient of one trajectory (steps of {gm['step_s'] * 1e3:g} ms), "
            "memory_analysis() of the compiled program:",
            f"{'':>13} " + " ".join(f"{f'{H:g} s':>10}" for H in hs) + f" {f'{hs[-1]:g}/{hs[0]:g}':>9}",
        ]
        for key in ("plain", "checkpointed"):
            lines.append(
                f"{key:>13} "
                + " ".join(f"{num(v, '.1f'):>6} MiB" for v in gm[key])
                + f" {num(gm[key + '_ratio'], '.2f'):>8}x"
            )
    if "fit_timings" in res:
        lines += [
            "",
            "mecanum-jax fit, each a fresh process (cold: empty compilation cache folder; warm: the same "
            "command again; after: the cache a 60 s fit left; same process: after a 60 s fit in that process, "
            "its wall the second fit's alone); compile = XLA compiling or fetching from the cache, "
            "summed over jax.monitoring's backend_compile events; rest = the command's time less that; "
            "wall = imports + compile + rest; trace = of the rest, tracing and lowering to MLIR (summed over events, "
            "nested traces in each); programs = XLA compilations, hits = persistent cache hits among them:",
            f"{'recording':<34} {'cond.':<6} {'wall':>7} {'imports':>8} {'compile':>8} {'rest':>7} {'trace':>7} "
            f"{'programs':>8} {'hits':>5} {'worst rel. error':>16}",
        ]
        for r in res["fit_timings"]["rows"]:
            same = r["condition"] == "same process"
            wall = r["command_s"] if same else r["wall_s"]
            lines.append(
                f"{r['recording']:<34} {r['condition'][:6]:<6} {wall:>6.1f}s "
                f"{0.0 if same else r['wall_s'] - r['command_s']:>7.1f}s {r['compile_s']:>7.1f}s "
                f"{r['run_s']:>6.1f}s {r['trace_lower_s']:>6.1f}s {r['compiles']:>8} {r['cache_hits']:>5} "
                f"{num(r['worst_rel_error'], '.1e'):>16}" + ("" if r["exit_code"] == 0 else f" (exit {r['exit_code']})")
            )
    if "fit" in res:
        f = res["fit"]
        lines += [
            "",
            f"fit of nexus_run: mecanum-jax {f['mecanum_jax_s']:.1f} s (worst relative error "
            f"{f['mecanum_jax_worst_rel_error']:.1e}); scipy least_squares on numpy {f['scipy_s']:.1f} s "
            f"(worst relative error {f['scipy_worst_rel_error']:.1e}, {f['scipy_evaluations']} evaluations: "
            f"{f['scipy_message']}); speed-up {f['speedup']:.1f}x"
            + ("" if f["scipy_finished"] else " (a lower bound: the scipy route did not finish)"),
        ]
    lines += [f"note: {n}" for n in res.get("notes", [])]
    return "\n".join(lines)
