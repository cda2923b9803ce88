"""The benchmark runs and its rows measure the same computation (issue 6)."""

import json

import numpy as np
import pytest

from benchmarks.baselines import complex_torques, vehicle_variants
from benchmarks.bench import format_table, run_bench
from identification.cli import main


def _c_compiler_or_skip():
    """The C baseline built, or a skip that says why (under CI=true a failure: CI has a
    compiler, so a missing C row there is a broken build, not a missing tool)."""
    import os

    from benchmarks.baselines import build_c

    fn, desc = build_c()
    if fn is None:
        if os.environ.get("CI", "").strip().lower() == "true":
            pytest.fail(f"CI=true but the C baseline did not build: {desc}", pytrace=False)
        pytest.skip(f"the C baseline needs a C compiler (cc, gcc or clang): {desc}")
    return fn


@pytest.fixture(scope="module")
def quick_bench():
    return run_bench(sizes=(1, 64), reps=1, quick=True, progress=False)


@pytest.mark.ci_study  # the quick benchmark's rollouts and gradients (about 35 s on 2 cores): CI runs it
def test_bench_rows_agree_and_print(quick_bench):
    res = quick_bench
    assert [r["variants"] for r in res["rows"]] == [1, 64]
    has_c = not res["c_compiler"].endswith("the C row is skipped")
    for r in res["rows"]:
        # The same RK4 of the same equations: numpy, C and the library's inertial form agree.
        assert r["jax_inertial_vs_numpy_max_abs"] < 1e-9
        assert r["jax_body_vs_numpy_max_abs"] < 1e-6
        # The C row is there exactly when the compiler built it, and then it agrees.
        assert ("c_vs_numpy_max_abs" in r) == ("c_f64" in r) == has_c, (r, res["c_compiler"])
        if has_c:
            assert r["c_vs_numpy_max_abs"] < 1e-9
        # Throughputs of one run against each other (no absolute speed is asserted): the
        # compiled rollout within a sane factor of numpy's per variant-step, and float32
        # not slower than float64 by more than the machine's noise could make it.
        for key in ("jax_body_float64", "jax_inertial_float64", "jax_body_float32"):
            assert 1e-3 < r[key] / r["numpy_f64"] < 1e5, (key, r)
    # At 64 variants the batch amortises the per-step overhead: more variant-steps per
    # second than one variant, for numpy and for the library.
    one, many = res["rows"]
    assert many["numpy_f64"] > one["numpy_f64"] and many["jax_body_float64"] > one["jax_body_float64"]
    g = res["gradient"]
    # Reverse mode includes a forward pass; checkpointing trades memory for recomputation.
    assert 0.5 < g["value_and_grad_over_forward"] < 200, g
    assert g["grad_60s_temp_MiB_checkpoint_True"] < g["grad_60s_temp_MiB_checkpoint_False"], g
    text = format_table(res)
    assert "variant-steps per second" in text and "jax/numpy" in text
    assert res["c_compiler"] in text


def test_c_baseline_agrees_with_the_numpy_rk4():
    """The C loop (bench_rk4.c) against the numpy RK4 on a few variants and a programme
    that translates, strafes and turns: the yardstick the bench's C row divides by."""
    from benchmarks.baselines import c_rollout, complex_torques, numpy_rollout, vehicle_variants

    fn = _c_compiler_or_skip()
    P, tq = vehicle_variants(5, seed=1), complex_torques(300, 1e-3)
    ref, out = numpy_rollout(P, tq, 1e-3), c_rollout(fn, P, tq, 1e-3)
    assert np.abs(ref).max() > 0.01  # it moved
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)


def test_the_batched_rollout_agrees_with_one_variant_at_a_time():
    """The bench's batched row (vmap over variants, split over devices) computes what the
    single-variant rollout does, variant by variant."""
    import benchmarks.bench as bench

    P, tq = vehicle_variants(6, seed=2), complex_torques(100, 1e-3)
    run, _ = bench._jax_rollout("body", np.float64)
    batched = run(P, tq, 1e-3)
    for k in range(len(P)):
        np.testing.assert_allclose(run(P[k : k + 1], tq, 1e-3)[0], batched[k], rtol=1e-12, atol=1e-12)


def test_bench_cli_json(tmp_path, capsys, monkeypatch):
    """The command prints format_table of what run_bench returned and writes that as JSON
    (run_bench replaced by a stub: the plumbing is under test, not the numbers)."""
    import benchmarks.bench as bench

    stub = {**_small(), "gradient": dict(_GRAD)}
    seen = {}

    def fake_run_bench(**kw):
        seen.update(kw)
        return stub

    monkeypatch.setattr(bench, "run_bench", fake_run_bench)
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out), "--quiet"]) == 0
    assert format_table(stub) in capsys.readouterr().out
    assert json.loads(out.read_text()) == stub
    assert seen["quick"] is True and seen["progress"] is False and seen["sizes"] == (1, 64, 4096)


def _small():
    return {
        "machine": "test",
        "c_compiler": "none",
        "compile_s": 0.5,
        "rows": [
            {
                "variants": 1,
                "steps": 10,
                "numpy_f64": 1.0,
                "jax_body_float64": 2.0,
                "jax_body_float32": 2.0,
                "jax_inertial_float64": 2.0,
                "jax_inertial_vs_numpy_max_abs": 0.0,
                "jax_body_vs_numpy_max_abs": 0.0,
            }
        ],
    }


@pytest.mark.ci_study  # a command timed in a fresh process, JAX imported anew (26 s): CI runs it
def test_bench_fit_rows_machinery(tmp_path):
    """The --fit rows at tiny sizes: a command timed in a fresh process with its own
    compilation cache, reverse mode of a small batch, gradient memory at
    two short horizons, and their table (no timing is asserted)."""
    import benchmarks.bench as bench

    argv = ["simulate", "--scenario", "forward", "--dt", "0.05"]
    cold = bench.timed_command(argv, tmp_path / "cache")
    assert cold["exit_code"] == 0 and "forward" in cold["stdout"]
    assert cold["wall_s"] >= cold["command_s"] >= cold["compile_s"] > 0 and cold["compiles"] > 0
    assert cold["cache_hits"] == 0
    rv = bench.reverse_mode_cost(n=4, T=20, reps=1)
    # Reverse mode runs a forward pass too: its cost over the forward's within a sane range
    # (at 20 steps the per-call overhead dominates both; a ratio of one run, not a speed).
    assert rv["variants"] == 4 and 0.2 < rv["value_and_grad_over_forward"] < 500, rv
    gm = bench.gradient_memory((0.02, 0.08))
    # The plain scan keeps every step for the reverse pass: four times the horizon, more memory.
    assert len(gm["plain"]) == 2 and gm["plain"][1] > gm["plain"][0], gm
    assert gm["plain_ratio"] == gm["plain"][1] / gm["plain"][0]
    res = {**_small(), "gradient": {**_GRAD}, "reverse": rv, "gradient_memory": gm}
    res["fit_timings"] = {
        "rows": [
            {
                **cold,
                "recording": "test",
                "condition": "cold",
                "worst_rel_error": None,
            }
        ]
    }
    text = format_table(res)
    assert "reverse mode" in text and "temporary memory of the gradient" in text and "fresh process" in text


def test_fit_timings_jobs_and_rows(monkeypatch):
    """fit_timings runs each job's command with the job's cache folder and reads the
    fit's estimates (the fit itself replaced by a stub that writes an answer)."""
    import benchmarks.bench as bench

    seen = []
    seen_argv = []

    def fake(argv, cache_dir, timeout=0):
        seen.append((argv[0], cache_dir))
        seen_argv.append((argv, cache_dir))
        if argv[0] == "fit":
            out = argv[len(argv) - 1 - argv[::-1].index("--out") + 1]  # the last command's
            json.dump({"estimates": {"m0": {"value": 22.5 * 1.01}}}, open(out, "w"))
        else:  # simulate: the short recording
            import shutil

            shutil.copy(bench.ROOT / "datasets" / "nexus_run.mcap", argv[argv.index("--out") + 1])
        return {
            "wall_s": 1.0,
            "command_s": 0.9,
            "compile_s": 0.5,
            "compiles": 3,
            "cache_hits": 0,
            "run_s": 0.4,
            "exit_code": 0,
            "stdout": "",
        }

    monkeypatch.setattr(bench, "timed_command", fake)
    res = bench.fit_timings(lambda text: None)
    rows = res["rows"]
    assert [r["condition"] for r in rows] == ["cold", "warm", "after", "same process", "cold", "warm", "cold"]
    assert abs(rows[0]["worst_rel_error"] - 0.01) < 1e-12
    caches = [c for name, c in seen if name == "fit"]
    assert caches[0] == caches[1] == caches[2] != caches[3] != caches[4] == caches[5] != caches[6]
    # The same-process row fits the 60 s recording first, then the short one, in one child.
    same = [argv for argv, _ in seen_argv if "--then" in argv]
    assert len(same) == 1
    first, second = same[0][: same[0].index("--then")], same[0][same[0].index("--then") + 1 :]
    assert first[1].endswith("nexus_run.mcap") and not second[1].endswith("nexus_run.mcap")
    assert seen[0] == ("simulate", None) and "--starts 4" in rows[-1]["options"]


_GRAD = {
    "steps": 1,
    "forward_s": 1.0,
    "value_and_grad_over_forward": 1.0,
    "value_and_grad_checkpointed_over_forward": 1.0,
    "jacfwd_6_over_forward": 1.0,
    "grad_60s_temp_MiB_checkpoint_False": 1.0,
    "grad_60s_temp_MiB_checkpoint_True": 1.0,
}
