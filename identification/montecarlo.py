"""Vectorised Monte Carlo studies: parameter, initial-state and torque uncertainty.

A :class:`MonteCarloSpec` declares distributions over parameters (normal, uniform,
log-normal, each bounded to physical values), over the initial pose and velocity, and
over the torques (white noise on every held sample, and a constant gain error per wheel).
Variant ``i`` draws everything from ``jax.random.fold_in(PRNGKey(seed), i)``, so a variant
is the same whatever the chunk size, the device count or the number of variants run with
it; :func:`mecanum_jax.map_batched` then computes it with the same compiled block program
(bit-identical results across chunk sizes and 1 vs 2 devices).

Only per-variant summaries (final pose, deviation from the nominal path, peak speed) and a
streaming envelope (per-time min and max of x and y) are kept, plus the first few full
paths for plots, so that a million variants need memory for a million summaries only.

Several devices: ``map_batched`` uses every local device (GPUs, or CPU devices under
``XLA_FLAGS=--xla_force_host_platform_device_count=N``).  Across hosts, start JAX with
``jax.distributed.initialize()`` on every host and give each host its own index range
(``first``, ``n``); the per-index keys make the union equal to one big run (bit for bit
where every ``first`` is a multiple of the block size, 64; to rounding otherwise).
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .sensitivity import path_metrics, params_with

__all__ = ["Distribution", "MonteCarloSpec", "MonteCarloResult", "run_monte_carlo", "SpecError",
           "METRICS", "METRIC_UNITS"]

#: Per-variant summaries, in the column order of ``MonteCarloResult.metrics``.
METRICS = ("final_x", "final_y", "final_psi", "final_offset", "max_deviation", "rms_deviation", "peak_speed")
#: Unit of each metric (and of a sweep's ``fit_cost``: a sum of squared residuals, each
#: divided by its stream's noise level, so without unit).
METRIC_UNITS = {"final_x": "m", "final_y": "m", "final_psi": "rad", "final_offset": "m", "max_deviation": "m",
                "rms_deviation": "m", "peak_speed": "m/s", "fit_cost": "-"}

_DISTS = {"normal": ("mean", "std"), "uniform": ("low", "high"), "lognormal": ("median", "sigma")}


class SpecError(ValueError):
    """A Monte Carlo spec that cannot be run; the message names the field."""


@dataclasses.dataclass(frozen=True)
class Distribution:
    """``normal(mean, std)``, ``uniform(low, high)`` or ``lognormal(median, sigma)`` (of
    the log), truncated to ``[low, high]`` (default: the physical range of the parameter;
    normal draws are truncated, not clipped, so no mass piles up at a bound)."""

    kind: str
    a: float
    b: float
    low: float = -math.inf
    high: float = math.inf

    def sample(self, key):
        if self.kind == "normal":
            lo, hi = (self.low - self.a) / self.b, (self.high - self.a) / self.b
            return self.a + self.b * jax.random.truncated_normal(key, lo, hi, dtype=jnp.float64)
        if self.kind == "uniform":
            return jax.random.uniform(key, dtype=jnp.float64, minval=self.a, maxval=self.b)
        # log-normal: truncate the underlying normal so the value stays in [low, high]
        lo = (math.log(self.low) - math.log(self.a)) / self.b if self.low > 0 else -math.inf
        hi = (math.log(self.high) - math.log(self.a)) / self.b if math.isfinite(self.high) else math.inf
        return self.a * jnp.exp(self.b * jax.random.truncated_normal(key, lo, hi, dtype=jnp.float64))

    @property
    def mean_hint(self) -> float:
        return {"normal": self.a, "uniform": 0.5 * (self.a + self.b), "lognormal": self.a}[self.kind]


@dataclasses.dataclass(frozen=True)
class MonteCarloSpec:
    """What varies, and the torque programme it varies under.

    ``torques`` (T, 4) are held for ``dt`` each; ``substeps`` RK4 steps per interval.
    ``pose_std`` (3,) and ``velocity_std`` (3,) perturb the initial state (world frame);
    ``torque_noise`` [N m] is white noise on each held sample, ``torque_gain`` the standard
    deviation of a constant per-wheel gain error.  ``keep_wheelbase``: a varied rho1 (or
    rho2) keeps rho1 + rho2 at the base value, so that only the centre of mass moves."""

    base: mj.Params
    torques: np.ndarray
    dt: float
    distributions: dict[str, Distribution] = dataclasses.field(default_factory=dict)
    pose_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_noise: float = 0.0
    torque_gain: float = 0.0
    substeps: int = 1
    keep_wheelbase: bool = True
    name: str = ""

    @classmethod
    def from_toml(cls, path) -> "MonteCarloSpec":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SpecError(f"{path}: not valid TOML ({exc})") from None
        return cls.from_dict(data, where=str(path), root=path.parent)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "spec", root: Path | None = None) -> "MonteCarloSpec":
        known = {"scenario", "run", "duration", "dt", "substeps", "vehicle", "params", "initial", "torques",
                 "keep_wheelbase", "M_max"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SpecError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        try:
            base = mj.Params.from_dict({k: float(v) for k, v in data.get("vehicle", {}).items()}, base=mj.nexus_params())
        except (mj.ParameterError, TypeError, ValueError) as exc:
            raise SpecError(f"{where} [vehicle]: {exc}") from None
        dt = float(data.get("dt", 0.01))
        if not dt > 0:
            raise SpecError(f"{where}: dt must be positive, got {dt}")
        if ("scenario" in data) == ("run" in data):
            raise SpecError(f"{where}: give exactly one of scenario = \"NAME\" or run = \"FILE.mcap\"")
        if "scenario" in data:
            try:
                sc = mj.paper_scenario(str(data["scenario"]), dt=dt, M_max=float(data.get("M_max", 0.9)))
            except ValueError as exc:
                raise SpecError(f"{where}: {exc}") from None
            torques, name = sc.torques, sc.name
        else:
            run_path = Path(data["run"])
            if root is not None and not run_path.is_absolute():
                run_path = root / run_path
            run = mj.load_run(run_path, warn=False)
            if run.torques is None:
                raise SpecError(f"{where}: run {run_path} has no torques to drive the variants with")
            duration = float(data.get("duration", run.torques.t[-1] - run.torques.t[0]))
            grid = run.torques.t[0] + dt * np.arange(int(round(duration / dt)))
            torques, name = mj.zoh_resample(run.torques.t, run.torques.values, grid + 1e-9), run_path.name
        dists = {}
        for pname, d in data.get("params", {}).items():
            dists[pname] = _distribution(pname, d, base, f"{where} [params.{pname}]")
        init = data.get("initial", {})
        tq = data.get("torques", {})
        for table, label, expected in ((init, "initial", ("pose_std", "velocity_std")),
                                       (tq, "torques", ("noise_std", "gain_std"))):
            if not isinstance(table, dict):
                raise SpecError(f"{where}: {label} must be a table ([{label}])")
            _check_keys(table, expected, f"{where} [{label}]")
        try:
            spec = cls(
                base=base, torques=np.asarray(torques, float), dt=dt, distributions=dists,
                pose_std=tuple(float(v) for v in init.get("pose_std", (0.0, 0.0, 0.0))),
                velocity_std=tuple(float(v) for v in init.get("velocity_std", (0.0, 0.0, 0.0))),
                torque_noise=float(tq.get("noise_std", 0.0)), torque_gain=float(tq.get("gain_std", 0.0)),
                substeps=int(data.get("substeps", 1)), keep_wheelbase=bool(data.get("keep_wheelbase", True)),
                name=name,
            )
        except (TypeError, ValueError) as exc:
            raise SpecError(f"{where}: {exc}") from None
        if len(spec.pose_std) != 3 or len(spec.velocity_std) != 3:
            raise SpecError(f"{where} [initial]: pose_std and velocity_std need 3 values (x, y, psi)")
        if "rho1" in dists and "rho2" in dists and spec.keep_wheelbase:
            raise SpecError(f"{where}: vary rho1 or rho2, not both, while keep_wheelbase = true")
        return spec

    def variant(self, index, seed: int = 0):
        """The parameters, initial state and torques of variant ``index`` of the study
        with ``seed`` (pure in ``index``: jit and vmap it)."""
        key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
        k_par, k_pose, k_vel, k_noise, k_gain = jax.random.split(key, 5)
        values = {}
        for i, (name, dist) in enumerate(sorted(self.distributions.items())):
            values[name] = dist.sample(jax.random.fold_in(k_par, i))
        params = params_with(self.base, values, self.keep_wheelbase)
        pose = jnp.asarray(self.pose_std) * jax.random.normal(k_pose, (3,), jnp.float64)
        vel = jnp.asarray(self.velocity_std) * jax.random.normal(k_vel, (3,), jnp.float64)
        state = mj.State(pose, vel, jnp.zeros(4))
        torques = jnp.asarray(self.torques)
        gain = 1.0 + self.torque_gain * jax.random.normal(k_gain, (4,), jnp.float64)
        noise = self.torque_noise * jax.random.normal(k_noise, torques.shape, jnp.float64)
        return params, state, torques * gain[None, :] + noise


def _check_keys(table: dict, expected: tuple[str, ...], where: str) -> None:
    """Raise SpecError naming the first key of ``table`` that is not in ``expected``."""
    unknown = [k for k in table if k not in expected]
    if unknown:
        raise SpecError(f"{where}: unknown key {unknown[0]!r} (expected one of {', '.join(expected)})")


def _distribution(name: str, d: Any, base: mj.Params, where: str) -> Distribution:
    if name not in mj.PARAM_NAMES:
        raise SpecError(f"{where}: unknown parameter {name!r}; choose from {', '.join(mj.PARAM_NAMES)}")
    if not isinstance(d, dict) or d.get("dist") not in _DISTS:
        raise SpecError(f"{where}: needs dist = \"normal\", \"uniform\" or \"lognormal\"")
    kind = d["dist"]
    a_name, b_name = _DISTS[kind]
    # A misspelt key (stdev for std) is named, not just reported as the key it left out.
    _check_keys(d, tuple(dict.fromkeys(("dist", a_name, b_name, "low", "high"))), where)
    try:
        a, b = float(d[a_name]), float(d[b_name])
    except KeyError as exc:
        raise SpecError(f"{where}: a {kind} distribution needs {a_name} and {b_name} (missing {exc})") from None
    if kind in ("normal", "lognormal") and not b > 0:
        raise SpecError(f"{where}: {b_name} must be positive, got {b}")
    # Physical range: non-negative for rho and friction, positive otherwise; rho below
    # the wheelbase so that the other rho stays non-negative.
    low = 0.0
    high = float(base.rho1 + base.rho2) if name in ("rho1", "rho2") else math.inf
    low, high = max(low, float(d.get("low", low))), min(high, float(d.get("high", high)))
    if kind == "uniform":
        a, b = float(d["low"]), float(d["high"])
        if not low <= a < b <= high:
            raise SpecError(f"{where}: uniform needs {low} <= low < high <= {high}, got [{a}, {b}]")
    elif not low < high:
        raise SpecError(f"{where}: empty range [{low}, {high}]")
    if kind == "lognormal" and not a > 0:
        raise SpecError(f"{where}: median must be positive, got {a}")
    return Distribution(kind, a, b, low, high)


@dataclasses.dataclass
class MonteCarloResult:
    n: int
    seed: int
    metrics: np.ndarray  # (n, len(METRICS))
    time: np.ndarray  # (T + 1,)
    nominal_path: np.ndarray  # (T + 1, 3)
    envelope_min: np.ndarray  # (T + 1, 2) per-time min of x, y over all variants
    envelope_max: np.ndarray
    sample_paths: np.ndarray  # (k, T + 1, 2) the first k variants' paths
    wall_time_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"n": self.n, "seed": self.seed, "wall_time_s": self.wall_time_s}
        for j, name in enumerate(METRICS):
            v = self.metrics[:, j]
            pct = np.percentile(v, [1, 5, 50, 95, 99])
            out[name] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if self.n > 1 else 0.0,
                         "p1": pct[0], "p5": pct[1], "p50": pct[2], "p95": pct[3], "p99": pct[4]}
            out[name] = {k: float(x) for k, x in out[name].items()}
        xy = self.metrics[:, :2]
        out["final_position_covariance"] = np.cov(xy.T).tolist() if self.n > 2 else None
        return out


def run_monte_carlo(spec: MonteCarloSpec, n: int, seed: int = 0, first: int = 0, chunk_size: int | None = 4096,
                    devices=None, keep_paths: int = 200, progress: bool = False) -> MonteCarloResult:
    """Run variants ``first .. first + n - 1`` of ``spec`` (keys from ``seed``)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    t0 = time.perf_counter()
    nominal = mj.simulate(spec.base, mj.rest_state(), jnp.asarray(spec.torques), spec.dt, substeps=spec.substeps)
    nom_xy = nominal.pose[:, :2]

    def one(index):
        params, state, torques = spec.variant(index, seed)
        traj = mj.simulate(params, state, torques, spec.dt, substeps=spec.substeps)
        return path_metrics(traj, nom_xy), traj.pose[:, :2]

    kept: list[np.ndarray] = []

    def reduce(acc, chunk):
        metrics, xy = chunk
        if len(kept) < keep_paths:
            kept.extend(list(xy[: keep_paths - len(kept)]))
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        if acc is None:
            return [metrics], lo, hi
        parts, alo, ahi = acc
        parts.append(metrics)
        return parts, np.minimum(alo, lo), np.maximum(ahi, hi)

    indices = np.arange(first, first + n, dtype=np.int64)
    parts, lo, hi = mj.map_batched(one, indices, chunk_size=chunk_size, devices=devices, reduce=reduce,
                                   progress=progress)
    return MonteCarloResult(
        n=n, seed=seed, metrics=np.concatenate(parts), time=np.asarray(nominal.time),
        nominal_path=np.asarray(nominal.pose), envelope_min=lo, envelope_max=hi,
        sample_paths=np.asarray(kept), wall_time_s=time.perf_counter() - t0,
    )
