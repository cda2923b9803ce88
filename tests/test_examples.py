"""The examples run and say something right; the documentation site builds strictly and
documents every public name.

Each example runs as a user would run it, in a subprocess with an output folder of its
own.  Together they take several minutes on two cores (most of it compilation), so all but
the shortest are ``slow``: ``pytest -m slow tests/test_examples.py`` runs them.
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _env(**extra: str) -> dict[str, str]:
    """This environment, with this checkout first on the import path."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


def run_example(name: str, out: Path, *args: str, timeout: float = 900, env: dict | None = None) -> str:
    """Run ``examples/NAME`` with ``out`` as its output folder; its stdout."""
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), str(out), *args],
        cwd=out.parent,
        env=_env(MPLBACKEND="Agg", **(env or {})),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert proc.returncode == 0, f"{name} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_every_example_is_tested():
    tested = {"fit_recording.py", "payload_sweep.py", "monte_carlo.py", "trajectory_gradient.py", "batched_fits.py"}
    # design_check.py runs in tests/test_studies.py (test_experiment_design_acceptance, and
    # its closed loop in the default design test).
    tested.add("design_check.py")
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


@pytest.mark.slow
def test_fit_recording(tmp_path):
    import mecanum_jax as mj

    out = tmp_path / "fit"
    stdout = run_example("fit_recording.py", out, env={"MECANUM_JAX_CACHE": str(tmp_path / "cache")})
    assert "wrote" in stdout
    run = mj.load_run(ROOT / "datasets" / "nexus_run.mcap", warn=False)
    table = tomllib.loads((out / "vehicle.toml").read_text())["vehicle"]
    assert set(mj.PARAM_NAMES) <= set(table) and set(mj.MOUNT_NAMES) <= set(table)
    fitted = mj.Params.from_dict({k: table[k] for k in mj.PARAM_NAMES})  # a valid vehicle
    report = json.loads((out / "fit.json").read_text())
    for name in ("m0", "J0", "J1", "rho1", "b", "tau_c"):
        # The bundled run was made by this model with realistic sensors: the README's fit
        # is within 1e-5 relative; 1e-3 leaves room for the shorter formulation used here.
        assert abs(table[name] / run.truth[name] - 1) < 1e-3, name
        assert report["estimates"][name]["std"] > 0
    assert float(fitted.rho1 + fitted.rho2) == pytest.approx(0.4)  # the wheelbase is held
    # The vehicle file is one the command line reads.
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "identification.cli",
            "simulate",
            "--scenario",
            "forward",
            "--params",
            str(out / "vehicle.toml"),
            "--out",
            str(tmp_path / "sim.mcap"),
        ],
        env=_env(MECANUM_JAX_CACHE="off"),
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr


def test_payload_sweep(tmp_path):
    out = tmp_path / "sweep"
    stdout = run_example("payload_sweep.py", out, "--points", "21")
    assert "largest offset" in stdout
    with open(out / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 21 * 3
    by_point = {(round(float(r["rho1"]), 6), float(r["m0"])): float(r["final_offset"]) for r in rows}
    assert by_point[(0.2, 20.0)] == pytest.approx(0.0, abs=1e-12)  # the nominal robot itself
    # A centre of mass off the geometric centre curves the path: 5 cm gives decimetres.
    assert by_point[(0.15, 20.0)] > 0.3 and by_point[(0.25, 20.0)] > 0.3
    # The mirror image: a payload as far ahead as behind ends as far off (to 1%).
    assert by_point[(0.15, 20.0)] == pytest.approx(by_point[(0.25, 20.0)], rel=0.01)
    assert (out / "sweep.png").stat().st_size > 0


@pytest.mark.slow
def test_monte_carlo(tmp_path):
    out = tmp_path / "mc"
    stdout = run_example("monte_carlo.py", out)
    assert "100000 variants" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 100_000
    # The README's numbers for this study (bit-reproducible for any chunk size; 1% here
    # for other JAX versions and CPUs).
    assert summary["final_offset"]["p50"] == pytest.approx(0.26866, rel=0.01)
    assert summary["final_offset"]["p95"] == pytest.approx(0.61838, rel=0.01)
    data = np.load(out / "variants.npz")
    assert data["metrics"].shape == (100_000, 7)
    assert list(data["metric_names"])[3] == "final_offset"
    assert data["drawn"].shape == (100_000, len(data["drawn_names"]))  # what each variant drew


@pytest.mark.slow
def test_trajectory_gradient(tmp_path):
    import mecanum_jax as mj

    out = tmp_path / "grad"
    stdout = run_example("trajectory_gradient.py", out)
    assert "jax.grad" in stdout
    report = json.loads((out / "gradient.json").read_text())
    assert set(report["d_final_pose"]) == set(mj.PARAM_NAMES)
    check = report["d_loss_d_rho1_wheelbase_held"]
    # Central difference with h = 1e-6 on a smooth loss: agreement to about 1e-7 relative.
    assert check["jax_grad"] == pytest.approx(check["central_difference"], rel=1e-5)
    jac = np.load(out / "path_jacobian.npz")
    assert jac["m0"].shape == (len(jac["time"]), 3)
    assert np.all(jac["m0"][0] == 0)  # the start does not depend on the parameters


@pytest.mark.slow
def test_batched_fits(tmp_path):
    out = tmp_path / "batched"
    stdout = run_example("batched_fits.py", out, "--robots", "8")
    assert "one batched computation" in stdout
    with open(out / "estimates.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8
    for row in rows:
        # Every fit reaches the noise (residual RMS / noise about 1) ...
        assert 0.9 < float(row["rms_over_noise"]) < 1.1, row
        for name in ("m0", "J0", "rho1"):
            err = (float(row[f"{name}_estimate"]) - float(row[f"{name}_truth"])) / float(row[f"{name}_std"])
            # ... and the truth within 4 standard errors (8 robots x 3 parameters: a
            # 4-sigma miss by chance is below 0.2%).
            assert abs(err) < 4, (name, row)


def _public_names():
    import identification
    import mecanum_jax

    return {f"mecanum_jax.{n}" for n in mecanum_jax.__all__} | {f"identification.{n}" for n in identification.__all__}


def test_api_reference_lists_every_public_name():
    """Every name of ``mecanum_jax.__all__`` and ``identification.__all__`` has its
    ``::: package.name`` entry in docs/api/ (a new export needs one)."""
    documented = set()
    for page in (ROOT / "docs" / "api").glob("*.md"):
        documented |= set(re.findall(r"^::: (\S+)", page.read_text(), re.MULTILINE))
    missing = sorted(_public_names() - documented)
    assert not missing, f"public names without an entry in docs/api/*.md: {missing}"


def test_docs_build_strict(tmp_path):
    """``mkdocs build --strict`` (warnings fail) builds the site offline."""
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        pytest.importorskip(module, reason="the docs extra is not installed (pip install -e '.[docs]')")
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=_env(NO_MKDOCS_2_WARNING="1"),
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    html = "".join(p.read_text() for p in (site / "api").glob("*.html"))
    missing = sorted(n for n in _public_names() if f'id="{n}"' not in html)
    assert not missing, f"not rendered: {missing}"
    # Offline: no page loads anything from another host (fonts, scripts, styles).
    for page in site.rglob("*.html"):
        text = page.read_text()
        external = re.findall(r'<(?:link|script)[^>]+(?:href|src)="(https?://[^"]+)"', text)
        assert not external, f"{page.relative_to(site)} loads {external}"
