"""The baselines ``mecanum-jax bench`` measures this library against: the same RK4 of the
inertial equations (2.43)-(2.45) with friction in plain vectorised numpy (what a user
without this project would write), the C loop of ``bench_rk4.c`` built with the system
compiler, and the shared inputs (vehicle variants, a torque programme) and timer.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = [
    "PARAM_ORDER",
    "build_c",
    "c_rollout",
    "complex_torques",
    "has_scipy",
    "median_time",
    "numpy_rhs",
    "numpy_rollout",
    "vehicle_variants",
]

PARAM_ORDER = ("m0", "m1", "J0", "J1", "J2", "l", "R", "rho1", "rho2", "b", "tau_c", "omega_s")


def has_scipy() -> bool:
    try:
        import scipy  # noqa: F401
    except ImportError:
        return False
    return True


def median_time(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def vehicle_variants(n: int, seed: int = 0) -> np.ndarray:
    """(n, 12) parameter rows: the NEXUS vehicle with payload, friction and spread."""
    import mecanum_jax as mj

    base = mj.nexus_params(b=0.002, tau_c=0.01, omega_s=1.0)
    rows = np.tile([float(getattr(base, k)) for k in PARAM_ORDER], (n, 1))
    rng = np.random.default_rng(seed)
    rows[:, 0] *= rng.uniform(0.9, 1.1, n)
    rows[:, 7] = rng.uniform(0.15, 0.25, n)
    rows[:, 8] = 0.4 - rows[:, 7]
    return rows


def complex_torques(T: int, dt: float) -> np.ndarray:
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
