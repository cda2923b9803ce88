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

import ctypes
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

PARAM_ORDER = ("m0", "m1", "J0", "J1", "J2", "l", "R", "rho1", "rho2", "b", "tau_c", "omega_s")


def _has_scipy() -> bool:
    try:
        import scipy  # noqa: F401
    except ImportError:
        return False
    return True


def _median_time(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _variants(n: int, seed: int = 0) -> np.ndarray:
    """(n, 12) parameter rows: the NEXUS vehicle with payload, friction and spread."""
    import mecanum_jax as mj

    base = mj.nexus_params(b=0.002, tau_c=0.01, omega_s=1.0)
    rows = np.tile([float(getattr(base, k)) for k in PARAM_ORDER], (n, 1))
    rng = np.random.default_rng(seed)
    rows[:, 0] *= rng.uniform(0.9, 1.1, n)
    rows[:, 7] = rng.uniform(0.15, 0.25, n)
    rows[:, 8] = 0.4 - rows[:, 7]
    return rows


def _torques(T: int, dt: float) -> np.ndarray:
    """(T, 4): the whole ``complex`` sequence (every motion, turns included) compressed into
    T steps, so that even a short rollout translates, strafes and rotates."""
    import mecanum_jax as mj

    sc = mj.paper_scenario("complex", dt=0.01)
    idx = np.linspace(0, len(sc.torques) - 1, T).round().astype(int)
    return np.asarray(sc.torques[idx])


# -- numpy: what a user would write --------------------------------------------------------


def numpy_rhs(P, y, M):
    """(2.43)-(2.45) with friction, vectorised over variants: P (n, 12), y (n, 10), M (4,)."""
    m0, m1, J0, J1, J2, l, R, rho1, rho2, b, tau_c, omega_s = P.T
    m = m0 + 4 * m1
    k = J1 / R**2
    d = rho1 - rho2
    L1, L2 = l + rho1, l + rho2
    Jz = J0 + 4 * J2 + 2 * m1 * (rho1**2 + rho2**2 + 2 * l**2) + 2 * k * (L1**2 + L2**2)
    psi, xd, yd, pd = y[:, 2], y[:, 3], y[:, 4], y[:, 5]
    c, s = np.cos(psi), np.sin(psi)
    u1, u2 = c * xd + s * yd, -s * xd + c * yd
    ph = np.stack([(u1 - u2 - L2 * pd), (u1 + u2 + L2 * pd), (u1 + u2 - L1 * pd), (u1 - u2 + L1 * pd)], 1) / R[:, None]
    Me = M[None, :] - b[:, None] * ph - tau_c[:, None] * np.tanh(ph / omega_s[:, None])
    A = m + 4 * k
    e = 2 * (m1 + k) * d
    r1 = (
        -4 * k * yd * pd
        - 2 * m1 * pd**2 * c * d
        + ((c + s) * (Me[:, 0] + Me[:, 3]) + (c - s) * (Me[:, 1] + Me[:, 2])) / R
    )
    r2 = (
        4 * k * xd * pd
        - 2 * m1 * pd**2 * s * d
        + (-(c - s) * (Me[:, 0] + Me[:, 3]) + (c + s) * (Me[:, 1] + Me[:, 2])) / R
    )
    r3 = -2 * k * d * pd * (xd * c + yd * s) + (L2 * (Me[:, 1] - Me[:, 0]) + L1 * (Me[:, 3] - Me[:, 2])) / R
    pdd = (r3 - e * (s * r1 - c * r2) / A) / (Jz - e**2 / A)
    return np.concatenate([y[:, 3:6], np.stack([(r1 - e * s * pdd) / A, (r2 + e * c * pdd) / A, pdd], 1), ph], 1)


def numpy_rollout(P, torques, h, y0=None):
    y = np.zeros((len(P), 10)) if y0 is None else y0.copy()
    for M in torques:
        k1 = numpy_rhs(P, y, M)
        k2 = numpy_rhs(P, y + 0.5 * h * k1, M)
        k3 = numpy_rhs(P, y + 0.5 * h * k2, M)
        k4 = numpy_rhs(P, y + h * k3, M)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


# -- C yardstick ----------------------------------------------------------------------------


def build_c() -> tuple[object | None, str]:
    """Compile bench_rk4.c (OpenMP if the compiler has it); (function, description)."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        return None, "no C compiler found: the C row is skipped"
    src = Path(__file__).with_name("bench_rk4.c")
    build_dir = Path(tempfile.mkdtemp(prefix="mecanum-bench-"))
    out = build_dir / "librk4.so"
    # -fno-builtin-sin/cos: otherwise gcc fuses sin and cos of one angle into a scalar
    # sincos call, and the variant loop is not vectorised (no libmvec calls).
    fast = ["-O3", "-march=native", "-ffast-math", "-fno-builtin-sin", "-fno-builtin-cos"]
    wide = ["-mprefer-vector-width=512"]  # AVX-512 where the CPU has it (8 doubles a vector)
    for flags in (fast + wide + ["-fopenmp"], fast + ["-fopenmp"], fast, ["-O2"]):
        r = subprocess.run([cc, *flags, "-shared", "-fPIC", str(src), "-o", str(out), "-lm"], capture_output=True)
        if r.returncode == 0:
            lib = ctypes.CDLL(str(out))
            # The loaded library stays mapped after its file is gone: leave no folder behind.
            shutil.rmtree(build_dir, ignore_errors=True)
            fn = lib.rollout
            dp = ctypes.POINTER(ctypes.c_double)
            fn.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_double, dp, dp, dp]
            return fn, f"{Path(cc).name} {' '.join(flags)}"
    shutil.rmtree(build_dir, ignore_errors=True)
    return None, "the C compiler failed: the C row is skipped"


def c_rollout(fn, P, torques, h):
    P = np.ascontiguousarray(P, dtype=np.float64)
    tq = np.ascontiguousarray(torques, dtype=np.float64)
    y = np.zeros((len(P), 10))
    dp = ctypes.POINTER(ctypes.c_double)
    fn(len(P), len(tq), h, P.ctypes.data_as(dp), tq.ctypes.data_as(dp), y.ctypes.data_as(dp))
    return y


# -- this library ---------------------------------------------------------------------------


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
    devices = jax.local_devices()

    def run(P, torques, h):
        n_dev = len(devices) if len(P) % len(devices) == 0 else 1
        shares = np.split(np.asarray(P, dtype), n_dev)
        tq = np.asarray(torques, dtype)
        outs = [batched(jax.device_put(s, d), jax.device_put(tq, d), dtype(h)) for s, d in zip(shares, devices[:n_dev])]
        return np.concatenate([np.asarray(o) for o in outs])

    return run, batched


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
    sizes=(1, 64, 4096, 65536), reps: int = 5, quick: bool = False, fit: bool = False, progress: bool = True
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
    }
    # compile time of the main rollout (body form, float64, 4096 variants)
    P = _variants(4096)
    tq = _torques(200, h)
    t = time.perf_counter()
    runners[("body", "float64")][1].lower(jnp.asarray(P), jnp.asarray(tq), jnp.float64(h)).compile()
    results["compile_s"] = time.perf_counter() - t
    for n in sizes:
        T = steps_for.get(n, max(20, int(2e5 / n)))
        P, tq = _variants(n), _torques(T, h)
        work = n * T
        row = {"variants": n, "steps": T}
        say(f"bench: {n} variants x {T} steps")
        ref = numpy_rollout(P, tq, h)
        row["numpy_f64"] = work / _median_time(
            lambda: numpy_rollout(P, tq, h), max(1, reps // 2 if n >= 4096 else reps)
        )
        for (form, dt_name), (fn, _) in runners.items():
            out = fn(P, tq, h)
            row[f"jax_{form}_{dt_name}"] = work / _median_time(lambda: fn(P, tq, h), reps)
            if (form, dt_name) == ("inertial", "float64"):
                row["jax_inertial_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
            if (form, dt_name) == ("body", "float64"):
                row["jax_body_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
        if c_fn is not None:
            out = c_rollout(c_fn, P, tq, h)
            row["c_f64"] = work / _median_time(lambda: c_rollout(c_fn, P, tq, h), reps)
            row["c_vs_numpy_max_abs"] = float(np.max(np.abs(out - ref)))
        if n <= 64 and not quick and _has_scipy():
            from scipy.integrate import solve_ivp

            def scipy_all():
                for prow in P[: min(n, 4)]:

                    def f(t, y, prow=prow):
                        i = min(int(t / h), T - 1)
                        return numpy_rhs(prow[None], y[None], tq[i])[0]

                    solve_ivp(f, (0, T * h), np.zeros(10), method="DOP853", rtol=1e-10, atol=1e-12)

            row["scipy_dop853_per_variant"] = min(n, 4) * T / _median_time(scipy_all, 1)
        results["rows"].append(row)
        say("  " + ", ".join(f"{k} {v:.3g}" for k, v in row.items() if isinstance(v, float)))
    results["gradient"] = _gradient_costs(reps)
    if not _has_scipy():
        results["notes"].append("scipy is not installed (pip install -e '.[bench]'): no scipy rows")
    if fit and _has_scipy():
        results["fit"] = _fit_comparison(say)
    return results


def _gradient_costs(reps: int) -> dict:
    import jax
    import jax.numpy as jnp

    import mecanum_jax as mj

    p0 = mj.nexus_params(b=0.002, tau_c=0.01, omega_s=1.0)
    names = ("m0", "J0", "J1", "rho1", "b", "tau_c")
    h = 1e-3

    def loss_of(T, checkpoint=False):
        tq = jnp.asarray(_torques(T, h))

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
    t_f = _median_time(lambda: fwd(v0).block_until_ready(), reps)
    t_g = _median_time(lambda: jax.block_until_ready(vg(v0)), reps)
    t_j = _median_time(lambda: jf(v0).block_until_ready(), reps)
    vg_ck = jax.jit(jax.value_and_grad(loss_of(10000, checkpoint=True)))
    t_gc = _median_time(lambda: jax.block_until_ready(vg_ck(v0)), reps)
    out: dict[str, float | None] = {
        "steps": 10000,
        "forward_s": t_f,
        "value_and_grad_over_forward": t_g / t_f,
        "value_and_grad_checkpointed_over_forward": t_gc / t_f,
        "jacfwd_6_over_forward": t_j / t_f,
    }
    for ck in (False, True):
        g = jax.jit(jax.grad(loss_of(60000, ck)))
        mem = g.lower(v0).compile().memory_analysis()
        out[f"grad_60s_temp_MiB_checkpoint_{ck}"] = (mem.temp_size_in_bytes / 2**20) if mem is not None else None
    return out


#: Wall-time budget of the scipy route in ``bench --fit`` [s]: past it the fit is stopped
#: and reported at its best point so far, as not finished.
SCIPY_BUDGET_S = 1200.0


class _OutOfTime(Exception):
    pass


def _fit_comparison(say, budget_s: float = SCIPY_BUDGET_S) -> dict:
    """This library's fit of nexus_run against scipy least_squares (2-point differences on
    the numpy model, single shooting over the run from the nominal vehicle).  Both fit the
    same streams (pose and wheel angles; the IMU is left out of ours, since the scipy
    route has no model of it) from the same start, with the same log-scaled parameters."""
    from scipy.optimize import least_squares

    import mecanum_jax as mj
    from identification.fit import fit_run
    from identification.problem import DEFAULT_FREE, Transform, prepare_single

    path = Path(__file__).resolve().parents[1] / "datasets" / "nexus_run.mcap"
    run = mj.load_run(path, warn=False)
    truth = run.truth
    say("bench: fit of nexus_run with mecanum-jax (pose and wheel angles)")
    t = time.perf_counter()
    ours = fit_run(run, imu=())
    t_ours = time.perf_counter() - t
    err_ours = {n: abs(ours.estimates[n] / truth[n] - 1) for n in DEFAULT_FREE}
    say(f"  {t_ours:.1f} s, worst relative error {max(err_ours.values()):.2e}")
    base = mj.Params.from_dict(run.vehicle, base=mj.nexus_params())
    transform = Transform(base, DEFAULT_FREE)  # for the scale of a friction term that starts at 0
    d = prepare_single(run, imu=())
    tq = d.torques[0]
    pose, enc = d.meas.pose, d.meas.enc
    pidx, pfrac, pval, pw = pose.idx[0], pose.frac[0], pose.val[0], pose.w[0] > 0
    eidx, efrac, evals, ew = enc.idx[0], enc.frac[0], enc.val[0], enc.w[0] > 0
    row0 = np.array([float(getattr(base, k)) for k in PARAM_ORDER])
    scale0 = np.array([transform.scale(k) if k in DEFAULT_FREE else 1.0 for k in PARAM_ORDER])
    free_cols = [PARAM_ORDER.index(n) for n in DEFAULT_FREE]
    total = row0[7] + row0[8]

    def rows_of(U):  # U (n, 6 + 10): log-scaled parameters and the initial state
        P = np.tile(row0, (len(U), 1))
        for j, c in enumerate(free_cols):
            P[:, c] = scale0[c] * np.exp(U[:, j]) if PARAM_ORDER[c] != "rho1" else total / (1 + np.exp(-U[:, j]))
        P[:, 8] = total - P[:, 7]
        return P

    t_scipy0 = time.perf_counter()
    calls: dict[str, Any] = {"n": 0, "best": (np.inf, None)}

    def residuals_many(U):
        if time.perf_counter() - t_scipy0 > budget_s:
            raise _OutOfTime
        P = rows_of(U)
        y = U[:, 6:].copy()
        ys = [y]
        for M in tq:
            k1 = numpy_rhs(P, y, M)
            k2 = numpy_rhs(P, y + 0.5e-3 * k1, M)
            k3 = numpy_rhs(P, y + 0.5e-3 * k2, M)
            k4 = numpy_rhs(P, y + 1e-3 * k3, M)
            y = y + 1e-3 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            ys.append(y)
        Y = np.stack(ys, 1)  # (n, T + 1, 10)
        pose = Y[:, pidx, :3] + pfrac[None, :, None] * (Y[:, pidx + 1, :3] - Y[:, pidx, :3])
        phi = Y[:, eidx, 6:] + efrac[None, :, None] * (Y[:, eidx + 1, 6:] - Y[:, eidx, 6:])
        dxy = (pose[:, pw, :2] - pval[None, pw, :2]) / 5e-4
        dpsi = np.angle(np.exp(1j * (pose[:, pw, 2] - pval[None, pw, 2]))) / 3e-3
        dphi = (phi[:, ew] - evals[None, ew]) / 4.4e-4
        return np.concatenate([dxy.reshape(len(U), -1), dpsi, dphi.reshape(len(U), -1)], 1)

    def fun(u):
        r = residuals_many(u[None])[0]
        calls["n"] += 1
        cost = float(r @ r)
        if cost < calls["best"][0]:
            calls["best"] = (cost, u.copy())
        elapsed = time.perf_counter() - t_scipy0
        say(f"  scipy: evaluation {calls['n']}, cost {cost:.6e}, {elapsed:.0f} s")
        return r

    u0 = np.zeros(16)
    u0[6:9] = run.pose.values[0]
    u0[6 + 6 :] = run.joints.values[0]
    if row0[7] > 0:
        u0[3] = np.log(row0[7] / (total - row0[7]))

    def jac(u):  # two-point differences, all columns in one vectorised numpy rollout
        steps = 1e-7 * np.maximum(1.0, np.abs(u))
        U = np.vstack([u, u + np.diag(steps)])
        R = residuals_many(U)
        return ((R[1:] - R[0]) / steps[:, None]).T

    say(f"bench: the scipy route (least_squares, 2-point Jacobian, numpy model; slow, at most {budget_s:.0f} s)")
    try:
        sol = least_squares(fun, u0, jac=jac, method="lm", max_nfev=200)
        u_best, message, finished = sol.x, str(sol.message), bool(sol.success)
    except _OutOfTime:
        u_best, finished = calls["best"][1], False
        message = f"stopped after the {budget_s:.0f} s budget, at its best point so far"
    t_scipy = time.perf_counter() - t_scipy0
    P = rows_of(u_best[None])[0]
    est = {n: float(P[PARAM_ORDER.index(n)]) for n in DEFAULT_FREE}
    err_scipy = {n: abs(est[n] / truth[n] - 1) for n in DEFAULT_FREE}
    say(f"  {t_scipy:.1f} s, worst relative error {max(err_scipy.values()):.2e} ({message})")
    return {
        "mecanum_jax_s": t_ours,
        "mecanum_jax_worst_rel_error": max(err_ours.values()),
        "mecanum_jax_rel_errors": err_ours,
        "scipy_s": t_scipy,
        "scipy_worst_rel_error": max(err_scipy.values()),
        "scipy_rel_errors": err_scipy,
        "scipy_estimates": est,
        "scipy_message": message,
        "scipy_finished": finished,
        "scipy_evaluations": calls["n"],
        "speedup": t_scipy / t_ours,
    }


def format_table(res: dict) -> str:
    lines = [
        f"machine: {res['machine']}",
        f"C yardstick: {res['c_compiler']}",
        f"compile time of the main rollout (body form, float64, 4096 variants x 200 steps): {res['compile_s']:.2f} s",
        "",
        "forward RK4 throughput, variant-steps per second (median of repetitions after warm-up):",
        f"{'variants':>9} {'steps':>6} {'numpy f64':>11} {'jax f64':>11} {'jax f32':>11} {'jax inert.':>11} "
        f"{'C f64':>11} {'scipy':>9} {'jax/numpy':>10} {'jax/C':>7}",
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
            num(c),
            num(r.get("scipy_dop853_per_variant")),
            num(jax64 / r["numpy_f64"], ".1f"),
            num(jax64 / c if c else None, ".2f"),
        ]
        widths = (11, 11, 11, 11, 11, 9, 10, 7)
        lines.append(f"{r['variants']:>9} {r['steps']:>6} " + " ".join(f"{x:>{w}}" for x, w in zip(cells, widths)))
    worst = max(max(r["jax_inertial_vs_numpy_max_abs"], r.get("c_vs_numpy_max_abs", 0.0)) for r in res["rows"])
    worst_body = max(r["jax_body_vs_numpy_max_abs"] for r in res["rows"])
    lines.append(
        f"(final states agree: jax inertial and C vs numpy to {worst:.1e}; the body form, a different "
        f"RK4 discretisation of the same equations, to {worst_body:.1e})"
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
