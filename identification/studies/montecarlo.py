"""Vectorised Monte Carlo studies: parameter, initial-state and torque uncertainty.

A :class:`MonteCarloSpec` declares distributions over parameters (normal, uniform,
log-normal, each bounded to physical values), over the initial pose and velocity, and
over the torques (white noise on every held sample, and a constant gain error per wheel).
Variant ``i`` draws everything from ``jax.random.fold_in(PRNGKey(seed), i)``, so a variant
is the same whatever the chunk size, the device count or the number of variants run with
it; :func:`mecanum_jax.map_batched` then computes it with the same compiled block program
(bit-identical results across chunk sizes and 1 vs 2 devices).

Kept per variant: the outcome summaries (final pose, deviation from the nominal path,
peak speed) and what it drew (:meth:`MonteCarloSpec.drawn_names`: the varied parameters,
initial-state offsets, per-wheel torque gains and mean torque noise), so that every outcome
can be traced back to its causes; :meth:`MonteCarloResult.summary` ranks the causes by
Spearman rank correlation and by the share of the outcome's variance each explains alone.
Kept for the whole study: a streaming histogram, per instant, of every path's sideways
offset from the nominal path (the 5-50-95% band of the paths), plus the first few paths for
plots.  Memory grows with the number of variants by their summaries only (a million
variants of the README's payload study: 0.7 GB peak for the whole process).

Several devices: ``map_batched`` uses every local device (GPUs, or CPU devices under
``XLA_FLAGS=--xla_force_host_platform_device_count=N``).  Several processes (hosts):
``processes=`` an :class:`identification.studies.distributed.Processes` after
:func:`identification.studies.distributed.start`; each process computes its share of the indices
(whole blocks of 64) and the shares are gathered, bit for bit the single process's result.
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from pathlib import Path
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from . import distributed
from .metrics import METRIC_UNITS, METRICS, path_metrics
from .sensitivity import params_with

__all__ = [
    "Distribution",
    "MonteCarloSpec",
    "MonteCarloResult",
    "run_monte_carlo",
    "SpecError",
    "METRICS",
    "METRIC_UNITS",
    "BAND_PERCENTILES",
    "rank_correlation",
    "variance_share",
]

#: Percentiles [%] of the paths' sideways offset from the nominal path: the path band.
BAND_PERCENTILES = (5.0, 50.0, 95.0)
_BAND_TIMES = 401  # instants of the band (evenly spread over the run, both ends included)
_BAND_BINS = 400  # histogram bins per instant, over twice the range of the study's first block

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


def _triple(values) -> tuple[float, float, float]:
    """Three floats (x, y, psi), as the spec's type says; the length is checked with the
    spec's other checks, which name the table."""
    return cast(tuple[float, float, float], tuple(float(v) for v in values))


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
    def from_toml(cls, path) -> MonteCarloSpec:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SpecError(f"{path}: not valid TOML ({exc})") from None
        return cls.from_dict(data, where=str(path), root=path.parent)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "spec", root: Path | None = None) -> MonteCarloSpec:
        known = {
            "scenario",
            "run",
            "duration",
            "dt",
            "substeps",
            "vehicle",
            "params",
            "initial",
            "torques",
            "keep_wheelbase",
            "M_max",
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise SpecError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        try:
            base = mj.Params.from_dict(
                {k: float(v) for k, v in data.get("vehicle", {}).items()}, base=mj.nexus_params()
            )
        except (mj.ParameterError, TypeError, ValueError) as exc:
            raise SpecError(f"{where} [vehicle]: {exc}") from None
        dt = float(data.get("dt", 0.01))
        if not dt > 0:
            raise SpecError(f"{where}: dt must be positive, got {dt}")
        if ("scenario" in data) == ("run" in data):
            raise SpecError(f'{where}: give exactly one of scenario = "NAME" or run = "FILE.mcap"')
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
            steps = int(round(duration / dt))
            # Each step holds the command in force at its midpoint, as the fit lays them out.
            torques = mj.hold_on_grid(run.torques.t, run.torques.values, float(run.torques.t[0]), dt, steps)
            name = run_path.name
        dists = {}
        for pname, d in data.get("params", {}).items():
            dists[pname] = _distribution(pname, d, base, f"{where} [params.{pname}]")
        init = data.get("initial", {})
        tq = data.get("torques", {})
        for table, label, expected in (
            (init, "initial", ("pose_std", "velocity_std")),
            (tq, "torques", ("noise_std", "gain_std")),
        ):
            if not isinstance(table, dict):
                raise SpecError(f"{where}: {label} must be a table ([{label}])")
            _check_keys(table, expected, f"{where} [{label}]")
        try:
            spec = cls(
                base=base,
                torques=np.asarray(torques, float),
                dt=dt,
                distributions=dists,
                pose_std=_triple(init.get("pose_std", (0.0, 0.0, 0.0))),
                velocity_std=_triple(init.get("velocity_std", (0.0, 0.0, 0.0))),
                torque_noise=float(tq.get("noise_std", 0.0)),
                torque_gain=float(tq.get("gain_std", 0.0)),
                substeps=int(data.get("substeps", 1)),
                keep_wheelbase=bool(data.get("keep_wheelbase", True)),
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
        return self._assemble(self._draw(index, seed))

    def drawn_names(self) -> tuple[str, ...]:
        """What a variant draws, in the column order of :meth:`drawn`: the varied
        parameters (sorted), the initial pose and velocity offsets that vary (``x0``,
        ``y0``, ``psi0``, ``xdot0``, ``ydot0``, ``psidot0``, world frame), the per-wheel
        torque gains ``gain1..4`` and the mean over the run of each wheel's torque noise
        ``noise_mean1..4`` [N m] (what white noise does to a path is mostly its mean)."""
        names = sorted(self.distributions)
        names += [n for n, s in zip(("x0", "y0", "psi0"), self.pose_std) if s > 0]
        names += [n for n, s in zip(("xdot0", "ydot0", "psidot0"), self.velocity_std) if s > 0]
        if self.torque_gain > 0:
            names += [f"gain{w}" for w in range(1, 5)]
        if self.torque_noise > 0:
            names += [f"noise_mean{w}" for w in range(1, 5)]
        return tuple(names)

    def drawn(self, index, seed: int = 0):
        """The values of :meth:`drawn_names` for variant ``index`` (pure in ``index``)."""
        return self._drawn_vector(self._draw(index, seed))

    def _draw(self, index, seed):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
        k_par, k_pose, k_vel, k_noise, k_gain = jax.random.split(key, 5)
        values = {}
        for i, (name, dist) in enumerate(sorted(self.distributions.items())):
            values[name] = dist.sample(jax.random.fold_in(k_par, i))
        return {
            "values": values,
            "pose": jnp.asarray(self.pose_std) * jax.random.normal(k_pose, (3,), jnp.float64),
            "velocity": jnp.asarray(self.velocity_std) * jax.random.normal(k_vel, (3,), jnp.float64),
            "gain": 1.0 + self.torque_gain * jax.random.normal(k_gain, (4,), jnp.float64),
            "noise": self.torque_noise * jax.random.normal(k_noise, np.shape(self.torques), jnp.float64),
        }

    def _assemble(self, d):
        params = params_with(self.base, d["values"], self.keep_wheelbase)
        state = mj.State(d["pose"], d["velocity"], jnp.zeros(4))
        torques = jnp.asarray(self.torques)
        return params, state, torques * d["gain"][None, :] + d["noise"]

    def _drawn_vector(self, d):
        cols = [jnp.asarray(d["values"][n])[None] for n in sorted(self.distributions)]
        cols += [d["pose"][i][None] for i, s in enumerate(self.pose_std) if s > 0]
        cols += [d["velocity"][i][None] for i, s in enumerate(self.velocity_std) if s > 0]
        if self.torque_gain > 0:
            cols.append(d["gain"])
        if self.torque_noise > 0:
            cols.append(jnp.mean(d["noise"], axis=0))
        return jnp.concatenate(cols) if cols else jnp.zeros(0)


def _check_keys(table: dict, expected: tuple[str, ...], where: str) -> None:
    """Raise SpecError naming the first key of ``table`` that is not in ``expected``."""
    unknown = [k for k in table if k not in expected]
    if unknown:
        raise SpecError(f"{where}: unknown key {unknown[0]!r} (expected one of {', '.join(expected)})")


def _distribution(name: str, d: Any, base: mj.Params, where: str) -> Distribution:
    if name not in mj.PARAM_NAMES:
        raise SpecError(f"{where}: unknown parameter {name!r}; choose from {', '.join(mj.PARAM_NAMES)}")
    if not isinstance(d, dict) or d.get("dist") not in _DISTS:
        raise SpecError(f'{where}: needs dist = "normal", "uniform" or "lognormal"')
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
    drawn: np.ndarray  # (n, len(drawn_names)) what each variant drew
    drawn_names: tuple[str, ...]
    time: np.ndarray  # (T + 1,)
    nominal_path: np.ndarray  # (T + 1, 3)
    band_index: np.ndarray  # (K,) instants of the band, indices into time
    band_normal: np.ndarray  # (K, 2) unit normal (left) of the nominal path's direction of travel
    band_offsets: np.ndarray  # (K, len(BAND_PERCENTILES)) percentiles of the sideways offset [m]
    sample_paths: np.ndarray  # (k, K, 2) the first k variants' paths at the band's instants
    first: int = 0
    wall_time_s: float = 0.0

    def band_paths(self) -> np.ndarray:
        """(len(BAND_PERCENTILES), K, 2): the band's edges (and median) in the plane,
        nominal path + percentile offset along its normal."""
        nominal = self.nominal_path[self.band_index, :2]
        return nominal[None] + self.band_offsets.T[:, :, None] * self.band_normal[None]

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"n": self.n, "seed": self.seed, "wall_time_s": self.wall_time_s}
        for j, name in enumerate(METRICS):
            out[name] = _stats(self.metrics[:, j])
        xy = self.metrics[:, :2]
        out["final_position_covariance"] = np.cov(xy.T).tolist() if self.n > 2 else None
        out["drawn"] = {q: _stats(self.drawn[:, i]) for i, q in enumerate(self.drawn_names)}
        rho = rank_correlation(self.metrics, self.drawn)
        share = variance_share(self.metrics, self.drawn)
        out["sensitivity"] = {
            "method": (
                "what drives the spread: spearman = Spearman rank correlation of the outcome with each "
                "drawn quantity over all variants (+1: rises with it, -1: falls, 0: no monotone relation); "
                "variance_share = the share of the outcome's variance that the quantity explains alone "
                "(binned first-order index; it also sees effects that are not monotone)"
            ),
            "spearman": {
                m: {q: _num(rho[j, i]) for i, q in enumerate(self.drawn_names)} for j, m in enumerate(METRICS)
            },
            "variance_share": {
                m: {q: _num(share[j, i]) for i, q in enumerate(self.drawn_names)} for j, m in enumerate(METRICS)
            },
        }
        return out

    def drivers_lines(self, outcomes=("final_x", "final_y", "final_psi", "final_offset"), limit: int = 6) -> list[str]:
        """A table of what drives the spread: per outcome, each drawn quantity's Spearman
        rank correlation / variance share (the ``limit`` quantities that matter most)."""
        if not self.drawn_names or self.n < 3:
            return []
        rows = [METRICS.index(m) for m in outcomes]
        rho = rank_correlation(self.metrics[:, rows], self.drawn)
        share = variance_share(self.metrics[:, rows], self.drawn)
        weight = np.nan_to_num(np.maximum(np.abs(rho), np.sqrt(np.maximum(share, 0)))).max(axis=0)
        cols = np.argsort(-weight, kind="stable")[:limit]
        lines = [
            "what drives the spread (Spearman rank correlation / share of the variance explained alone):",
            f"{'outcome':<15}" + "".join(f"{self.drawn_names[c]:>15}" for c in cols),
        ]
        for j, m in enumerate(outcomes):
            cells = [f"{rho[j, c]:+.2f} / {share[j, c]:.2f}" if np.isfinite(rho[j, c]) else "-" for c in cols]
            lines.append(f"{m:<15}" + "".join(f"{c:>15}" for c in cells))
        return lines

    def arrays(self) -> dict[str, Any]:
        """What variants.npz holds."""
        return {
            "metrics": self.metrics,
            "metric_names": list(METRICS),
            "drawn": self.drawn,
            "drawn_names": list(self.drawn_names),
            "variant": self.first + np.arange(self.n),
            "time": self.time,
            "nominal_path": self.nominal_path,
            "band_time": self.time[self.band_index],
            "band_percentiles": np.asarray(BAND_PERCENTILES),
            "band_offsets": self.band_offsets,
            "band_paths": self.band_paths(),
            "sample_paths": self.sample_paths,
        }

    def table(self) -> tuple[list[str], np.ndarray]:
        """variants.csv: header and rows (variant, drawn quantities, outcomes)."""
        header = ["variant", *self.drawn_names, *METRICS]
        return header, np.column_stack([self.first + np.arange(self.n), self.drawn, self.metrics])


def _num(v) -> float | None:
    return float(v) if np.isfinite(v) else None


def _stats(v: np.ndarray) -> dict[str, float]:
    pct = np.percentile(v, [1, 5, 50, 95, 99])
    out = {
        "mean": v.mean(),
        "std": v.std(ddof=1) if len(v) > 1 else 0.0,
        "p1": pct[0],
        "p5": pct[1],
        "p50": pct[2],
        "p95": pct[3],
        "p99": pct[4],
    }
    return {k: float(x) for k, x in out.items()}


def _ranks(v: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of ``v``, ties sharing their mean rank."""
    order = np.argsort(v, kind="stable")
    sv = v[order]
    new = np.concatenate([[True], sv[1:] != sv[:-1]])
    starts = np.flatnonzero(new)
    mean_rank = starts + (np.diff(np.append(starts, len(v))) - 1) / 2.0
    ranks = np.empty(len(v))
    ranks[order] = mean_rank[np.cumsum(new) - 1]
    return ranks


def rank_correlation(outcomes: np.ndarray, causes: np.ndarray) -> np.ndarray:
    """(n_outcomes, n_causes) Spearman rank correlations over the rows (NaN where a
    column does not vary)."""

    def standardised_ranks(a):
        r = np.stack([_ranks(a[:, j]) for j in range(a.shape[1])], axis=1) if a.shape[1] else a
        r = r - r.mean(axis=0)
        norm = np.sqrt(np.sum(r**2, axis=0))
        with np.errstate(invalid="ignore", divide="ignore"):
            return r / np.where(norm > 0, norm, np.nan)

    return np.clip(standardised_ranks(outcomes).T @ standardised_ranks(causes), -1.0, 1.0)


def variance_share(outcomes: np.ndarray, causes: np.ndarray, bins: int = 20) -> np.ndarray:
    """(n_outcomes, n_causes) first-order sensitivity indices Var(E[y | x]) / Var(y),
    estimated by cutting each cause into ``bins`` equal-count bins (fewer for small
    studies: 50 variants a bin at least; NaN under 100 variants).  With b bins it reads
    about (b - 1) / n too high for a cause that does nothing."""
    n = len(outcomes)
    bins = min(bins, n // 50)
    out = np.full((outcomes.shape[1], causes.shape[1]), np.nan)
    if bins < 2:
        return out
    var = outcomes.var(axis=0)
    for i in range(causes.shape[1]):
        which = np.minimum((_ranks(causes[:, i]) * bins / n).astype(np.int64), bins - 1)
        count = np.bincount(which, minlength=bins)
        for j in range(outcomes.shape[1]):
            if not var[j] > 0:
                continue
            mean = np.bincount(which, weights=outcomes[:, j], minlength=bins) / np.maximum(count, 1)
            out[j, i] = np.sum(count * (mean - outcomes[:, j].mean()) ** 2) / n / var[j]
    return out


def _normals(nominal: mj.Trajectory, index: np.ndarray) -> np.ndarray:
    """(K, 2) unit normals (left of the direction of travel) of the nominal path at
    ``index``; where the nominal vehicle stands still, those of the nearest instant it
    moves; the y axis if it never moves."""
    v = np.asarray(nominal.velocity)[:, :2]
    speed = np.linalg.norm(v, axis=1)
    moving = np.flatnonzero(speed > 1e-9 * max(speed.max(), 1e-300))
    if moving.size == 0:
        return np.tile([0.0, 1.0], (len(index), 1))
    nearest = moving[np.clip(np.searchsorted(moving, index), 0, len(moving) - 1)]
    before = moving[np.clip(np.searchsorted(moving, index) - 1, 0, len(moving) - 1)]
    nearest = np.where(np.abs(before - index) < np.abs(nearest - index), before, nearest)
    t = v[nearest] / speed[nearest, None]
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


class _Band:
    """Streaming per-instant histograms of the sideways offsets (integer counts: they
    add up the same in any order, over chunks and processes).  The bins at each instant
    cover the range of the study's first block of variants (64), widened by half of it on
    either side (wide enough that the 5th and 95th percentiles fall inside, with room to
    spare), in 400 bins; an underflow and an overflow bin hold the rest."""

    def __init__(self, first_offsets: np.ndarray, bins: int = _BAND_BINS):
        lo, hi = first_offsets.min(axis=0), first_offsets.max(axis=0)
        span = np.maximum(hi - lo, 1e-12 * (1.0 + np.abs(lo)))
        self.lo = lo - 0.5 * span
        self.width = 2.0 * span / bins
        self.bins = bins
        self.counts = np.zeros((len(lo), bins + 2), np.int64)  # an underflow and an overflow bin

    def add(self, offsets: np.ndarray) -> None:
        k = len(self.lo)
        idx = np.floor((offsets - self.lo) / self.width)
        idx = np.clip(np.nan_to_num(idx, nan=self.bins, posinf=self.bins, neginf=-1), -1, self.bins) + 1
        flat = idx.astype(np.int64) + (self.bins + 2) * np.arange(k)
        self.counts += np.bincount(flat.ravel(), minlength=k * (self.bins + 2)).reshape(k, self.bins + 2)

    def percentiles(self, counts: np.ndarray, q) -> np.ndarray:
        """(K, len(q)): linear within a bin; a percentile beyond the histogram's range
        (more than half the first block's range outside it) reads as that range's edge."""
        total = counts.sum(axis=1, keepdims=True)
        cum = np.cumsum(counts, axis=1)
        out = np.empty((len(self.lo), len(q)))
        rows = np.arange(len(self.lo))
        for j, qq in enumerate(q):
            target = qq / 100.0 * total[:, 0]
            b = np.argmax(cum >= target[:, None] - 1e-9, axis=1)
            below = np.where(b > 0, cum[rows, np.maximum(b - 1, 0)], 0)
            inside = counts[rows, b]
            frac = np.where(inside > 0, (target - below) / np.maximum(inside, 1), 0.5)
            pos = np.clip(b - 1 + frac, 0, self.bins)
            out[:, j] = self.lo + pos * self.width
        return out


def run_monte_carlo(
    spec: MonteCarloSpec,
    n: int,
    seed: int = 0,
    first: int = 0,
    chunk_size: int | None = 4096,
    devices=None,
    keep_paths: int = 200,
    progress=False,
    processes: distributed.Processes | None = None,
) -> MonteCarloResult:
    """Run variants ``first .. first + n - 1`` of ``spec`` (keys from ``seed``).

    ``progress``: True prints variants done, rate and time left on stderr every few
    seconds (process 0 only, for its share); a callable gets a
    :class:`mecanum_jax.Progress` instead.  ``processes``: share the work with the other
    processes (see the module docstring); every process returns the whole result."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    processes = processes or distributed.Processes()
    t0 = time.perf_counter()
    names = spec.drawn_names()
    distributed.agree(
        processes, distributed.fingerprint("montecarlo", spec, n, seed, first, keep_paths, _BAND_TIMES, _BAND_BINS)
    )
    nominal = mj.simulate(spec.base, mj.rest_state(), jnp.asarray(spec.torques), spec.dt, substeps=spec.substeps)
    nom_xy = nominal.pose[:, :2]
    steps = int(nominal.time.shape[0])
    band_index = np.unique(np.round(np.linspace(0, steps - 1, min(steps, _BAND_TIMES))).astype(np.int64))
    normals = _normals(nominal, band_index)
    band_nominal, band_normal = nom_xy[band_index], jnp.asarray(normals)

    def one(index):
        draws = spec._draw(index, seed)
        params, state, torques = spec._assemble(draws)
        traj = mj.simulate(params, state, torques, spec.dt, substeps=spec.substeps)
        xy = traj.pose[band_index, :2]
        offset = jnp.sum((xy - band_nominal) * band_normal, axis=-1)
        return path_metrics(traj, nom_xy), spec._drawn_vector(draws), offset, xy

    block = 64
    mine, count = processes.share(n, block)
    reporter = distributed.progress_reporter(progress, processes, count)
    metrics, drawn = [], []
    kept = np.zeros((min(keep_paths, n), len(band_index), 2))  # this process's rows of them
    state = {"done": 0, "band": None}

    def bins(first_offsets):
        # The bins come from the study's first block, which opens process 0's first chunk;
        # every process takes process 0's (a collective, once, after its first chunk).
        return _Band(distributed.from_process0(processes, first_offsets))

    def reduce(acc, chunk):
        m, d, offset, xy = chunk
        at = mine + state["done"]
        metrics.append(m)
        drawn.append(d)
        if at < len(kept):
            kept[at : at + len(xy)] = xy[: len(kept) - at]
        state["done"] += len(m)
        if state["band"] is None:
            state["band"] = bins(np.resize(offset, (block, offset.shape[1])))  # (fewer: repeated)
        state["band"].add(offset)
        return None

    if count:
        mj.map_batched(
            one,
            first + np.arange(mine, mine + count, dtype=np.int64),
            chunk_size=chunk_size,
            devices=devices,
            reduce=reduce,
            progress=(lambda done, _n: reporter.update(done)) if reporter else False,
        )
    else:  # no variants here (more processes than blocks): still take part in the collectives
        state["band"] = bins(np.zeros((block, len(band_index))))
    band = state["band"]
    all_metrics = distributed.gather_rows(processes, np.concatenate(metrics or [np.zeros((0, len(METRICS)))]), n, block)
    all_drawn = distributed.gather_rows(processes, np.concatenate(drawn or [np.zeros((0, len(names)))]), n, block)
    counts = distributed.sum_over(processes, band.counts)
    kept = distributed.gather_owned(processes, kept, n, block)
    distributed.finished(processes)
    return MonteCarloResult(
        n=n,
        seed=seed,
        metrics=all_metrics,
        drawn=all_drawn,
        drawn_names=names,
        time=np.asarray(nominal.time),
        nominal_path=np.asarray(nominal.pose),
        band_index=band_index,
        band_normal=normals,
        band_offsets=band.percentiles(counts, BAND_PERCENTILES),
        sample_paths=kept,
        first=first,
        wall_time_s=time.perf_counter() - t0,
    )
