"""Studies as cooperating processes (identification.studies.distributed), and what a Monte Carlo
keeps so that its outcomes can be traced back to their causes."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.studies import distributed
from identification.studies.montecarlo import (
    METRICS,
    MonteCarloSpec,
    _normals,
    rank_correlation,
    run_monte_carlo,
    variance_share,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEC = (
    'scenario = "forward-right"\ndt = 0.05\n[params.rho1]\ndist = "normal"\nmean = 0.2\nstd = 0.03\n'
    '[params.m0]\ndist = "normal"\nmean = 20.0\nstd = 2.0\n[initial]\npose_std = [0.01, 0.0, 0.02]\n'
    "[torques]\nnoise_std = 0.02\ngain_std = 0.03\n"
)
#: Seconds a process waits for the others (and a silent one counts as dead) in these tests:
#: short, so that the failure cases end quickly, long enough for start-up on a busy machine.
TIMEOUT = "20"


@pytest.fixture(autouse=True)
def _one_process(monkeypatch):
    """In-process runs are single-process whatever the environment (a test job under srun)."""
    monkeypatch.delenv("SLURM_NTASKS", raising=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(argv, count=2, env_extra=None, timeout=TIMEOUT):
    """``count`` processes of ``mecanum-jax argv`` on 127.0.0.1 (one CPU device each)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", MECANUM_JAX_CACHE="off", PYTHONPATH=ROOT, **(env_extra or {}))
    env.pop("XLA_FLAGS", None)
    for k in ("SLURM_JOB_ID", "SLURM_NTASKS"):
        env.pop(k, None)
    return [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "identification.cli",
                *argv(i),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                str(count),
                "--process-id",
                str(i),
                "--process-timeout",
                timeout,
            ],
            env=env,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(count)
    ]


def _finish(procs, timeout=240):
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        outs.append((p.returncode, out, err))
    return outs


def _error_lines(err: str) -> list[str]:
    """The error lines, without the ``mecanum-jax COMMAND: error:`` that starts them."""
    return [
        line.split(": error: ", 1)[1]
        for line in err.splitlines()
        if line.startswith("mecanum-jax") and ": error: " in line
    ]


def _same_npz(a, b):
    a, b = np.load(a), np.load(b)
    assert a.files == b.files
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# Three compilations of the Monte Carlo program (one process here, two there): 78 s on the
# project's 2-core machine, shared (51 s of CPU); the sweep below keeps the same gathering
# in the default suite.
# Full size as in CI (the compiles are its cost, not the 300 variants): pytest -m ci_study -k two_processes_write_the_monte.
@pytest.mark.slow
@pytest.mark.ci_study
def test_two_processes_write_the_monte_carlo_that_one_writes(tmp_path, capsys):
    """Bit for bit (summary.json but for its wall time), written by process 0 only; 300
    variants: process 0 takes 0..191 (three blocks of 64), process 1 192..299."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    mc = ["montecarlo", "--spec", str(spec), "--n", "300", "--seed", "4", "--chunk-size", "128"]
    procs = _start(lambda i: mc + ["--out", str(tmp_path / "two")])
    assert main(mc + ["--out", str(tmp_path / "one"), "--quiet"]) == 0  # meanwhile, one process
    capsys.readouterr()
    (rc0, out0, err0), (rc1, out1, err1) = _finish(procs)
    assert rc0 == rc1 == 0, err0[-3000:] + err1[-3000:]
    assert "final_offset" in out0 and "what drives the spread" in out0 and out1 == ""  # 0 prints, 1 does not
    assert "[Gloo]" not in out0  # the collectives' greeting stays off the table
    assert "process 0 of 2, its share: 192/192 variants" in err0 and "variants" not in err1  # progress: 0's
    one, two = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "two"))
    assert one.pop("wall_time_s") > 0 and two.pop("wall_time_s") > 0
    assert one == two
    _same_npz(tmp_path / "one" / "variants.npz", tmp_path / "two" / "variants.npz")
    assert (tmp_path / "one" / "variants.csv").read_bytes() == (tmp_path / "two" / "variants.csv").read_bytes()
    assert (tmp_path / "two" / "montecarlo.png").stat().st_size > 20_000
    assert sorted(os.listdir(tmp_path / "two")) == ["montecarlo.png", "summary.json", "variants.csv", "variants.npz"]


def test_two_processes_write_the_sweep_that_one_writes(tmp_path, capsys):
    """A 10 x 10 grid: process 0 takes points 0..63, process 1 64..99; bit for bit."""
    sweep = [
        "sweep",
        "--scenario",
        "forward-right",
        "--dt",
        "0.05",
        "--param",
        "rho1=0.15:0.25:10",
        "--param",
        "m0=15:25:10",
        "--quiet",
    ]
    procs = _start(lambda i: sweep + ["--out", str(tmp_path / "two.npz"), "--csv", str(tmp_path / "two.csv")])
    assert main(sweep + ["--out", str(tmp_path / "one.npz"), "--csv", str(tmp_path / "one.csv")]) == 0
    capsys.readouterr()
    (rc0, out0, err0), (rc1, out1, err1) = _finish(procs)
    assert rc0 == rc1 == 0, err0[-3000:] + err1[-3000:]
    assert "sweep of rho1 x m0: 100 runs" in out0 and out1 == ""
    assert (tmp_path / "one.csv").read_bytes() == (tmp_path / "two.csv").read_bytes()
    _same_npz(tmp_path / "one.npz", tmp_path / "two.npz")


def test_a_killed_process_ends_the_others_with_its_name(tmp_path):
    """SIGKILL one process once both have joined: the other ends within the timeout
    (its heartbeats stop: 10 s here), with one line naming the dead one; either way round."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    for victim, words in ((1, "process 1 of 2 stopped"), (0, "lost process 0, the coordinator")):
        procs = _start(
            lambda i: ["montecarlo", "--spec", str(spec), "--n", "2000000", "--out", str(tmp_path / "k"), "--quiet"],
            timeout="10",
        )
        deadline = time.monotonic() + 120
        for line in procs[victim].stderr:  # wait until it has joined
            if "joined" in line or time.monotonic() > deadline:
                break
        procs[victim].send_signal(signal.SIGKILL)
        killed = time.monotonic()
        ((rc, _, err),) = _finish([procs[1 - victim]], timeout=70)
        procs[victim].wait()
        assert rc == 1, err[-3000:]
        lines = _error_lines(err)
        assert len(lines) == 1 and words in lines[0], err[-3000:]
        assert "Check failure" not in err and "Terminating process" not in err  # the runtime's report
        assert time.monotonic() - killed < 10 + 30
    assert not (tmp_path / "k" / "summary.json").exists()


def test_processes_given_different_studies_stop_with_one_line(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    procs = _start(
        lambda i: ["montecarlo", "--spec", str(spec), "--n", "300", "--seed", str(i), "--out", str(tmp_path / "m")]
    )
    for rc, _out, err in _finish(procs, timeout=120):
        assert rc == 2 and _error_lines(err) == [
            "process 1 of 2 was given another study than process 0 (spec, run, options, --n or --seed differ): "
            "start every process with the same command and files"
        ], err[-2000:]
    # A process that fails on its own input after joining: the other names it at once.
    procs = _start(lambda i: ["sweep", "--scenario", "forward" if i == 0 else "sideways", "--param", "m0=15:25:4"])
    (rc0, _, err0), (rc1, _, err1) = _finish(procs, timeout=120)
    assert rc0 == rc1 == 2
    assert _error_lines(err0) == ["process 1 of 2 stopped before the study began (see its output)"]
    assert len(_error_lines(err1)) == 1 and "sideways" in err1


def test_bad_process_flags_are_one_line_and_exit_code_2(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    port = _free_port()
    base = ["montecarlo", "--spec", str(spec), "--n", "10", "--out", str(tmp_path / "o")]
    for flags, words in [
        (
            ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "2"],
            "--process-id 2 is outside 0..1 for --num-processes 2",
        ),
        (["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "-1"], "outside 0..1"),
        (["--num-processes", "2"], "without --coordinator, --process-id"),
        (["--coordinator", "node01", "--num-processes", "2", "--process-id", "0"], "expected HOST:PORT"),
        (["--coordinator", f"127.0.0.1:{port}", "--num-processes", "0", "--process-id", "0"], "at least 1"),
        (
            [
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                "1",
                "--process-timeout",
                "1",
            ],
            f"--coordinator 127.0.0.1:{port}: nothing answered there within 1 s",
        ),
        (
            ["--coordinator", "no-such-host.invalid:1234", "--num-processes", "2", "--process-id", "1"],
            "cannot resolve host",
        ),
    ]:
        t0 = time.monotonic()
        assert main(base + flags) == 2, flags
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, (flags, err)
        assert time.monotonic() - t0 < 10
    with socket.socket() as busy:  # process 0 cannot serve on a port in use
        busy.bind(("", 0))
        busy.listen()
        assert (
            main(
                base
                + ["--coordinator", f"127.0.0.1:{busy.getsockname()[1]}", "--num-processes", "2", "--process-id", "0"]
            )
            == 2
        )
        assert "cannot serve on port" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_shares_and_slurm_detection():
    p = distributed.Processes(3, 0)
    assert p.shares(300) == [(0, 128), (128, 128), (256, 44)]
    assert distributed.Processes(4, 0).shares(100) == [(0, 64), (64, 36), (100, 0), (100, 0)]
    assert distributed.Processes(2, 1).share(7, block=1) == (4, 3)
    env = {
        "SLURM_JOB_ID": "77",
        "SLURM_STEP_NODELIST": "node[03-04]",
        "SLURM_NTASKS": "8",
        "SLURM_PROCID": "5",
        "SLURM_LOCALID": "1",
    }
    assert distributed.from_environment(30.0, env) == distributed.Processes(8, 5, None, 30.0, "slurm")
    assert not distributed.from_environment(environ={**env, "SLURM_NTASKS": "1"}).multi
    assert not distributed.from_environment(environ={}).multi
    assert distributed.fingerprint(1.0, np.arange(3)) != distributed.fingerprint(1.0 + 1e-16 * 2, np.arange(3))


def _spec():
    return MonteCarloSpec.from_dict(
        {
            "scenario": "forward-right",
            "dt": 0.05,
            "params": {
                "m0": {"dist": "normal", "mean": 20.0, "std": 2.0},
                "rho1": {"dist": "normal", "mean": 0.2, "std": 0.03},
            },
            "initial": {"pose_std": [0.01, 0.0, 0.02], "velocity_std": [0.0, 0.0, 0.05]},
            "torques": {"noise_std": 0.02, "gain_std": 0.03},
        }
    )


def test_variants_keep_what_they_drew_and_the_summary_ranks_the_causes():
    spec = _spec()
    calls = []
    # (keep_paths = n: every path is kept, to check the streaming band against)
    res = run_monte_carlo(spec, 700, seed=3, progress=calls.append, keep_paths=700)
    assert res.drawn_names == (
        "m0",
        "rho1",
        "x0",
        "psi0",
        "psidot0",
        "gain1",
        "gain2",
        "gain3",
        "gain4",
        "noise_mean1",
        "noise_mean2",
        "noise_mean3",
        "noise_mean4",
    )
    # Each row is what that variant was simulated with.
    for i in (0, 77, 699):
        params, state, torques = spec.variant(i, 3)
        row = dict(zip(res.drawn_names, res.drawn[i]))
        # (to rounding: here drawn one by one, there in a compiled block)
        assert row["m0"] == pytest.approx(float(params.m0), rel=1e-14)
        assert row["rho1"] == pytest.approx(float(params.rho1), rel=1e-14)
        np.testing.assert_allclose(
            [row["x0"], row["psi0"], row["psidot0"]], [state.pose[0], state.pose[2], state.velocity[2]], rtol=1e-14
        )
        nominal = np.asarray(spec.torques)
        gains = [row[f"gain{w}"] for w in range(1, 5)]
        np.testing.assert_allclose(
            np.mean(np.asarray(torques) - nominal * gains, axis=0),
            [row[f"noise_mean{w}"] for w in range(1, 5)],
            atol=1e-15,
        )
    header, rows = res.table()
    assert header == ["variant", *res.drawn_names, *METRICS] and rows.shape == (700, len(header))
    # Spearman as scipy computes it; the heading is driven by the centre of mass.
    from scipy.stats import spearmanr

    s = res.summary()["sensitivity"]
    for m in ("final_x", "final_psi"):
        for q in ("m0", "rho1", "gain3"):
            expected = spearmanr(res.metrics[:, METRICS.index(m)], res.drawn[:, res.drawn_names.index(q)])[0]
            assert s["spearman"][m][q] == pytest.approx(expected, abs=1e-12)
    assert abs(s["spearman"]["final_psi"]["rho1"]) > 0.8
    # ... and the end point's distance, symmetric in rho1 - 0.2: no rank correlation, yet
    # the largest share of its variance.
    assert abs(s["spearman"]["final_offset"]["rho1"]) < 0.15
    assert s["variance_share"]["final_offset"]["rho1"] == max(s["variance_share"]["final_offset"].values())
    # Progress: a study in one chunk reports as its blocks finish, with a rate at the end.
    assert len(calls) >= 2 and calls[-1].done == calls[-1].total == 700 and calls[-1].rate > 0
    assert "700/700 variants" in calls[-1].line()
    # The band: the streaming histogram's percentiles of the sideways offsets from the
    # nominal path lie between the exact neighbouring percentiles over all the paths.
    nominal = mj.simulate(spec.base, mj.rest_state(), spec.torques, spec.dt)
    offsets = np.sum(
        (res.sample_paths - np.asarray(nominal.pose)[res.band_index, :2][None])
        * _normals(nominal, res.band_index)[None],
        axis=-1,
    )
    for j, q in enumerate((5, 50, 95)):
        lo, hi = np.percentile(offsets, [q - 1, q + 1], axis=0)
        assert np.all((lo - 1e-12 <= res.band_offsets[:, j]) & (res.band_offsets[:, j] <= hi + 1e-12)), q
    median = res.band_paths()[1]
    np.testing.assert_allclose(
        median,
        np.asarray(nominal.pose)[res.band_index, :2] + res.band_offsets[:, 1:2] * res.band_normal,
        rtol=1e-15,
        atol=1e-15,
    )


def test_variance_share_sees_what_rank_correlation_misses():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(20000, 2))
    y = np.stack([x[:, 0] ** 2, x[:, 0] + 0.1 * x[:, 1]], axis=1)
    rho = rank_correlation(y, x)
    share = variance_share(y, x)
    assert abs(rho[0, 0]) < 0.03 and share[0, 0] > 0.95  # symmetric: no rank correlation
    assert rho[1, 0] > 0.98 and share[1, 0] > 0.95 and share[1, 1] < 0.02
    assert np.isnan(variance_share(y[:50], x[:50])).all()
