"""The benchmark runs and its rows measure the same computation (issue 6)."""

import json

from benchmarks.bench import format_table, run_bench
from identification.cli import main


def test_bench_rows_agree_and_print(tmp_path):
    res = run_bench(sizes=(1, 64), reps=1, quick=True, progress=False)
    assert [r["variants"] for r in res["rows"]] == [1, 64]
    for r in res["rows"]:
        # The same RK4 of the same equations: numpy, C and the library's inertial form agree.
        assert r["jax_inertial_vs_numpy_max_abs"] < 1e-9
        assert r.get("c_vs_numpy_max_abs", 0.0) < 1e-9
        assert r["jax_body_vs_numpy_max_abs"] < 1e-6
        assert r["numpy_f64"] > 0 and r["jax_body_float64"] > 0
    g = res["gradient"]
    assert g["value_and_grad_over_forward"] > 0 and g["grad_60s_temp_MiB_checkpoint_True"] is not None
    text = format_table(res)
    assert "variant-steps per second" in text and "jax/numpy" in text


def test_bench_cli_json(tmp_path, capsys, monkeypatch):
    import benchmarks.bench as bench

    monkeypatch.setattr(
        bench,
        "_gradient_costs",
        lambda reps: {
            "steps": 1,
            "forward_s": 1.0,
            "value_and_grad_over_forward": 1.0,
            "value_and_grad_checkpointed_over_forward": 1.0,
            "jacfwd_6_over_forward": 1.0,
            "grad_60s_temp_MiB_checkpoint_False": 1.0,
            "grad_60s_temp_MiB_checkpoint_True": 1.0,
        },
    )
    monkeypatch.setattr(bench, "run_bench", lambda **kw: {**_small(), "gradient": bench._gradient_costs(1)})
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out), "--quiet"]) == 0
    assert "compile time" in capsys.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["variants"] == 1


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
    assert rv["variants"] == 4 and rv["value_and_grad_over_forward"] > 0
    gm = bench.gradient_memory((0.02, 0.08))
    assert len(gm["plain"]) == 2 and gm["plain"][1] is not None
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
