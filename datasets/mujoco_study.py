"""Do the fit's intervals hold the truth on physics the model did not make?
``python datasets/mujoco_study.py [--n 30] [--out DIR]`` (needs the ``mujoco`` extra).

One recording cannot say: a segment bootstrap of it scatters about that recording's own
estimate.  This study records ``n`` independent runs of the MuJoCo vehicle of
``generate_mujoco.py`` (each its own random manoeuvres, dither phases, sensor noise and
stamp jitter; 40 s each, as the bundled one), fits each exactly as a user would
(``mecanum-jax fit RUN.mcap`` with the defaults, or another ``--roller-loss``) and counts how
often the reported 95% interval holds the truth.

The truth of the mass, the inertias and rho1 is computed from the compiled model.  The
wheel friction has two: MuJoCo's axle damping and friction loss (``b``, ``tau_c`` of
:func:`generate_mujoco.true_params`), and the *energy-equivalent* wheel loss.  The vehicle
also loses energy in its roller hinges, its contacts and its suspension, which the reduced
model can only put into ``b`` and ``tau_c``; so each run is audited: the power lost,
``sum_i M_i phidot_i - dE/dt`` with ``E`` MuJoCo's kinetic plus potential energy, is
regressed over 1 s windows on the reduced model's two loss terms
``b sum_i phidot_i^2 + tau_c sum_i phidot_i tanh(phidot_i / omega_s)``.  That pair, from
MuJoCo's own energy books and not from any fit of the reduced model, is what the fit's
``b`` and ``tau_c`` can be expected to find.  The same regression of the axle's own
dissipation (computed from its damping and friction-loss forces) checks the method: it
must give back the axle's ``b`` and ``tau_c``.

Prints a table (coverage of the truth per parameter, mean error in reported standard
errors, spread of the estimates against the mean reported standard error) and writes
``mujoco_study.json`` with every fit's numbers into ``--out`` (default: the current folder).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import mecanum_jax as mj

sys.path.insert(0, str(Path(__file__).resolve().parent))
import generate_mujoco as gm  # noqa: E402

PARAMETERS = ("m0", "J0", "J1", "rho1", "b", "tau_c")
#: Window of the energy audit [s]: long enough that the integrator's per-step energy error
#: averages out, short enough to give 40 equations per run.
AUDIT_WINDOW = 1.0


def random_waypoints(rng: np.random.Generator, duration: float = 40.0, legs: int = 10) -> list[tuple]:
    """``legs`` manoeuvres inside +-1.5 m with random headings, ``duration`` s in all (each
    leg a multiple of 0.5 s, at least 2.5 s), in the form of :data:`generate_mujoco.WAYPOINTS`."""
    halves = np.full(legs, 5)  # 2.5 s each ...
    extra = round(duration / 0.5) - halves.sum()
    halves += rng.multinomial(extra, np.full(legs, 1 / legs))  # ... and the rest at random
    out, heading = [], 0.0
    for h in halves:
        x, y = rng.uniform(-1.5, 1.5, 2)
        heading = float(np.clip(heading + rng.uniform(-2.0, 2.0), -np.pi, np.pi))
        out.append((float(x), float(y), heading, 0.5 * float(h)))
    return out


class EnergyAudit:
    """A :func:`generate_mujoco.closed_loop_run` monitor: after every physics step, MuJoCo's
    total energy (kinetic + potential: gravity and suspension springs) of the new state, the
    wheel rates, the held torques and the axle's own damping and friction-loss torques."""

    def __init__(self, model):
        import mujoco

        self.mujoco = mujoco
        model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        ix = gm._Index(model)
        self.wheel_v = ix.wheel_v
        self.hubs = [int(model.body(name).id) for name, *_ in gm.WHEELS]
        self._velocity = np.zeros(6)
        self.rows: list[np.ndarray] = []

    def __call__(self, model, data) -> None:
        # mj_step computes the energy of the state it starts from; forward again for the
        # state it reached (read-only: it recomputes the derived quantities of qpos, qvel).
        self.mujoco.mj_forward(model, data)
        v = data.qvel[self.wheel_v]
        damping = model.dof_damping[self.wheel_v] * v
        friction = self._frictionloss(model, data)
        self.rows.append(
            np.concatenate([[data.energy.sum()], v, data.ctrl[:4], damping, friction, self._sideways(model, data)])
        )

    def _sideways(self, model, data) -> np.ndarray:
        """Each wheel centre's speed along its axle: what spins its rollers (the rolling
        loss ``b_roller`` of :func:`mecanum_jax.roller_forces` acts on it)."""
        out = np.empty(len(self.hubs))
        for i, body in enumerate(self.hubs):
            self.mujoco.mj_objectVelocity(model, data, self.mujoco.mjtObj.mjOBJ_BODY, body, self._velocity, 0)
            out[i] = self._velocity[3:] @ data.xmat[body].reshape(3, 3)[:, 1]
        return out

    def _frictionloss(self, model, data) -> np.ndarray:
        """The axle hinges' friction-loss constraint torques, signed so that torque * rate is
        the power they take (the constraint force opposes the motion)."""
        rows = data.efc_type[: data.nefc] == self.mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF
        dof, force = data.efc_id[: data.nefc][rows], data.efc_force[: data.nefc][rows]
        return np.array([-force[dof == v].sum() for v in self.wheel_v])

    def regress(self, dt: float, omega_s: float, window: float = AUDIT_WINDOW) -> dict[str, float]:
        """Least squares of the power lost per window on the reduced model's wheel loss terms
        (``b``, ``tau_c``), and again with the rollers' rolling loss as a third
        (``b_roller sum_i w_i^2``, w_i the wheel centres' sideways speeds: ``*_with_rollers``)."""
        a = np.asarray(self.rows)
        energy, rate, torque = a[:, 0], a[:, 1:5], a[:, 5:9]
        axle = a[:, 9:13] * rate + a[:, 13:17] * rate  # power the axle's damping and friction take
        mid = 0.5 * (rate[1:] + rate[:-1])
        # The torque held over the step into state k+1 is the one read after it.
        w_in = dt * np.sum(torque[1:] * mid, axis=1)
        w_lost = w_in - np.diff(energy)
        w_axle = dt * 0.5 * (axle[1:] + axle[:-1]).sum(axis=1)
        x_b = dt * np.sum(mid**2, axis=1)
        x_c = dt * np.sum(mid * np.tanh(mid / omega_s), axis=1)
        per = round(window / dt)
        n = (len(w_lost) // per) * per

        def sums(v):
            return v[:n].reshape(-1, per).sum(axis=1)

        sideways = 0.5 * (a[1:, 17:21] + a[:-1, 17:21])
        x_r = dt * np.sum(sideways**2, axis=1)
        design = np.stack([sums(x_b), sums(x_c)], axis=1)
        (b, c), *_ = np.linalg.lstsq(design, sums(w_lost), rcond=None)
        (b_axle, c_axle), *_ = np.linalg.lstsq(design, sums(w_axle), rcond=None)
        (b3, c3, r3), *_ = np.linalg.lstsq(np.column_stack([design, sums(x_r)]), sums(w_lost), rcond=None)
        return {
            "b": float(b),
            "tau_c": float(c),
            "b_with_rollers": float(b3),
            "tau_c_with_rollers": float(c3),
            "b_roller": float(r3),
            "x_b": float(x_b.sum()),
            "x_c": float(x_c.sum()),
            "x_r": float(x_r.sum()),
            "axle_b": float(b_axle),
            "axle_tau_c": float(c_axle),
            "lost_J": float(w_lost.sum()),
            "axle_share": float(w_axle.sum() / w_lost.sum()),
        }


def one_recording(model, truth: mj.Params, seed: int) -> tuple[mj.RunLog, dict]:
    """Record run ``seed`` (as ``generate_mujoco.make_run`` records the bundled one) and audit it."""
    rng = np.random.default_rng(seed)
    audit = EnergyAudit(model)
    run = gm.closed_loop_run(model, random_waypoints(rng), seed=seed, monitor=audit)
    rec = gm.bundled_recording(
        run, truth, seed, description=f"mujoco_study.py run {seed}", generator="datasets/mujoco_study.py"
    )
    speed = np.hypot(run["states"][:, 3], run["states"][:, 4])
    return rec, {
        **audit.regress(model.opt.timestep, float(truth.omega_s)),
        "max_speed": float(speed.max()),
        "reach": float(np.abs(run["states"][:, :2]).max()),
    }


def fit_as_a_user(path: Path, out: Path, roller_loss: str = "check", free: str | None = None) -> tuple[int, dict]:
    """``mecanum-jax fit PATH --roller-loss ROLLER_LOSS [--free FREE] --out OUT --quiet`` in
    this process (compiled once for all runs)."""
    from identification.cli import main

    extra = ["--free", free] if free else []
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(["fit", str(path), "--roller-loss", roller_loss, *extra, "--out", str(out), "--quiet"])
    return code, json.loads(out.read_text()) if out.exists() else {}


def friction_loss(fit: dict, audit: dict) -> dict | None:
    """The energy the fitted ``b`` and ``tau_c`` (and ``b_roller``, where the fit freed it)
    would dissipate over the run, ``b int sum phidot^2 + tau_c int sum phidot
    tanh(phidot / omega_s) + b_roller int sum w^2``, with its standard error from their
    statistical covariance and, where the fit has a model-form share, the share of the
    energy itself (how far the total moved when b_roller was freed) in quadrature; a 95%
    interval; None where one of them has no interval."""
    est = fit.get("estimates", {})
    terms = [n for n in ("b", "tau_c", "b_roller") if n in est]
    if any(est[n].get("ci95") is None for n in terms) or not {"b", "tau_c"} <= set(terms):
        return None
    names = fit["correlation"]["names"]
    index = [names.index(n) for n in terms]
    corr = np.asarray(fit["correlation"]["matrix"])[np.ix_(index, index)]
    form = fit.get("model_form") or {}
    statistical = form.get("statistical_std", {})
    std = np.array([statistical.get(n, est[n]["std"]) for n in terms])
    x = np.array([audit[{"b": "x_b", "tau_c": "x_c", "b_roller": "x_r"}[n]] for n in terms])
    value = float(x @ np.array([est[n]["value"] for n in terms]))
    # The share of the energy itself: how far the total the model dissipates moved when
    # b_roller was freed (b and tau_c give some of it to b_roller's term, so their shares
    # largely cancel in the total; they are no independent errors).
    shift = float(x @ np.array([form.get("shift", {}).get(n, 0.0) for n in terms]))
    if form:
        shift += audit["x_r"] * form.get("b_roller", est.get("b_roller", {}).get("value", 0.0))
    se = float(np.hypot(np.sqrt(x @ (corr * np.outer(std, std)) @ x), shift))
    return {"value": value, "std": se, "ci95": [value - 1.96 * se, value + 1.96 * se]}


def covers(est: dict, truth: float) -> bool | None:
    ci = est.get("ci95")
    return None if ci is None else bool(ci[0] <= truth <= ci[1])


def statistical_share(row: dict, name: str) -> dict:
    """``row``'s estimate of ``name`` with its interval from the statistical standard error
    alone (the fit's ``model_form``), at the same quantile; the reported one where the fit
    added no model-form share to it."""
    est = row["estimates"][name]
    form = row["fit"].get("model_form") or {}
    if name not in form.get("statistical_std", {}):
        return est
    std = form["statistical_std"][name]
    # The fit's own quantile (normal or t), from an interval not widened to hold another
    # (--roller-loss auto widens each to hold the b_roller-held one: free_ci95 is before that).
    own = form.get("free_ci95", {}).get(name) or est["ci95"]
    quantile = (own[1] - est["value"]) / est["std"]
    return {"value": est["value"], "std": std, "ci95": [est["value"] - quantile * std, est["value"] + quantile * std]}


def _information_std(row: dict, name: str, est: dict) -> float:
    """``name``'s standard error in ``row``'s fit from the information alone: without the
    robust jackknife (``information_std``) and the model-form share, or the reported one."""
    fit = row["fit"]
    for value in (
        (fit.get("information_std") or {}).get(name),
        (fit.get("model_form") or {}).get("statistical_std", {}).get(name),
    ):
        if value is not None:
            return float(value)
    return float(est["std"])


def summarise(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per parameter and per truth: coverage of the 95% intervals, mean and spread of the
    errors in reported standard errors, spread of the estimates over the mean reported std."""
    out: dict[str, dict[str, float]] = {}
    ok = [r for r in rows if r["code"] == 0 and r["fit"].get("converged")]
    truths = [(n, n) for n in PARAMETERS] + [
        ("b", "b_energy"),
        ("tau_c", "tau_c_energy"),
        ("b", "b_energy_with_rollers"),
        ("tau_c", "tau_c_energy_with_rollers"),
        ("b_roller", "b_roller_energy"),
        ("friction_loss_J", "friction_loss_J"),
    ]
    # Where the fit added a model-form share (--roller-loss check or auto), the same truths again
    # with the statistical share alone, to show what that share does.
    statistical = [
        (n, k, True) for n, k in truths if any(n in (r["fit"].get("model_form") or {}).get("shift", {}) for r in ok)
    ]
    for name, key, alone in [(n, k, False) for n, k in truths] + statistical:
        have = [r for r in ok if name in r["estimates"] and r["estimates"][name]["ci95"] is not None]
        if not have:
            continue
        intervals = [statistical_share(r, name) if alone else r["estimates"][name] for r in have]
        est = np.array([e["value"] for e in intervals])
        std = np.array([e["std"] for e in intervals])
        tru = np.array([r["truth"][key] for r in have])
        hits = [covers(e, t) for e, t in zip(intervals, tru)]
        err = (est - tru) / std
        out[f"{key}, statistical share alone" if alone else key] = {
            "fits": len(have),
            "coverage_95": float(np.mean(hits)),
            "mean_error_in_std": float(err.mean()),
            "mean_relative_error": float(np.mean(est / tru - 1)),
            "spread_over_std": float(np.std(est - tru, ddof=1) / std.mean()) if len(have) > 1 else math.nan,
            # How much wider than the information's the reported interval is (the robust
            # jackknife and the model-form share), median over the fits.
            "median_std_over_information": float(
                np.median([e["std"] / _information_std(r, name, e) for r, e in zip(have, intervals)])
            ),
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=30, help="independent recordings (default 30)")
    parser.add_argument(
        "--seed", type=int, default=1, help="seed of the first recording; the others follow (default 1)"
    )
    parser.add_argument("--out", default=".", help="folder for mujoco_study.json (default: the current folder)")
    parser.add_argument(
        "--vehicle",
        choices=sorted(gm.VEHICLES),
        default="bundled",
        help="the generator's vehicle (default bundled: the bundled recording's; heavy: 32 kg, its mass "
        "ahead of the centre, friction 0.7)",
    )
    parser.add_argument(
        "--keep",
        metavar="DIR",
        help="keep each recording and its energy audit in DIR, and reuse those already there "
        "(a second study of the same seeds then only fits)",
    )
    parser.add_argument(
        "--roller-loss",
        choices=["check", "auto", "held"],
        default="check",
        help="the fit's --roller-loss (default check, the fit's default)",
    )
    parser.add_argument(
        "--free",
        metavar="NAMES",
        help="the fit's --free (default: the fit's own); e.g. m0,J0,J1,rho1,b,tau_c,k_y,k_psi to free the "
        "rollers' kinematic factors",
    )
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error(f"--n {args.n}: give at least one recording")
    for flag, folder in (("--out", args.out), ("--keep", args.keep)):
        if folder is not None and not Path(folder).is_dir():
            parser.error(f"{flag} {folder}: no such folder")
    gm.require_mujoco(parser)
    mj.enable_x64()
    mj.enable_compilation_cache()
    model = gm.build_model(vehicle=gm.VEHICLES[args.vehicle])
    truth = gm.true_params(model)
    rows: list[dict] = []
    out = Path(args.out) / "mujoco_study.json"
    wall = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.n):
            seed = args.seed + k
            t0 = time.perf_counter()
            kept = Path(args.keep or tmp)
            path, audit_path = kept / f"run{seed}.mcap", kept / f"run{seed}.audit.json"
            if path.exists() and audit_path.exists():
                audit = json.loads(audit_path.read_text())
            else:
                rec, audit = one_recording(model, truth, seed)
                mj.save_run(path, rec)  # atomic; the audit after it, so a run without one is made again
                audit_path.write_text(json.dumps(audit))
            t1 = time.perf_counter()
            code, fit = fit_as_a_user(path, Path(tmp) / f"fit{seed}.json", args.roller_loss, args.free)
            values = {n: float(v) for n, v in truth.to_dict().items()}
            values.update(
                b_energy=audit["b"],
                tau_c_energy=audit["tau_c"],
                b_energy_with_rollers=audit["b_with_rollers"],
                tau_c_energy_with_rollers=audit["tau_c_with_rollers"],
                b_roller_energy=audit["b_roller"],
                friction_loss_J=audit["lost_J"],
            )
            # The fit's estimates and, derived from b and tau_c, the energy they dissipate.
            est = dict(fit.get("estimates", {}))
            if (loss := friction_loss(fit, audit)) is not None:
                est["friction_loss_J"] = loss
            rows.append({"seed": seed, "code": code, "audit": audit, "truth": values, "estimates": est, "fit": fit})
            print(
                f"run {k + 1}/{args.n} (seed {seed}): simulated {t1 - t0:.0f} s, fitted {time.perf_counter() - t1:.0f} s, "
                f"exit {code}, converged {fit.get('converged')}, {fit.get('iterations')} iterations; energy-equivalent b {audit['b']:.5f} "
                f"tau_c {audit['tau_c']:.4f}, with the rollers' loss {audit['b_with_rollers']:.5f} "
                f"{audit['tau_c_with_rollers']:.4f} b_roller {audit['b_roller']:.4f} (axle check {audit['axle_b']:.5f} {audit['axle_tau_c']:.4f}, "
                f"axle share of the loss {audit['axle_share']:.2f}); "
                + ", ".join(
                    (
                        f"{n} {e['value']:.5g}+-{e['std']:.2g}"
                        if e.get("std") is not None
                        else f"{n} {e['value']:.5g} (no interval)"
                    )
                    + (
                        ""
                        if (c := covers(e, values["b_roller_energy" if n == "b_roller" else n])) is None
                        else (" ok" if c else " MISS")
                    )
                    for n, e in est.items()
                ),
                file=sys.stderr,
                flush=True,
            )
            summary = summarise(rows)
            tmp_out = out.with_suffix(".json.tmp")
            tmp_out.write_text(
                json.dumps({"summary": summary, "runs": rows, "wall_s": time.perf_counter() - wall}, indent=1)
            )
            os.replace(tmp_out, out)
    print(f"{len(rows)} recordings, {sum(r['code'] == 0 for r in rows)} exit 0, {time.perf_counter() - wall:.0f} s")
    print(
        "| truth | fits | coverage of the 95% intervals | mean error / reported std | spread / mean reported std "
        "| mean relative error | median std / information std |"
    )
    print("|---|---|---|---|---|---|---|")
    for key, s in summarise(rows).items():
        print(
            f"| {key} | {s['fits']} | {s['coverage_95']:.2f} | {s['mean_error_in_std']:+.2f} | "
            f"{s['spread_over_std']:.2f} | {s['mean_relative_error']:+.1%} | {s['median_std_over_information']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
