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
