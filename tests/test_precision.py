"""float64 is the caller's choice: importing the package changes nothing, the model runs in
both precisions, and the identification refuses float32 with a message that says what to do."""

import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import mecanum_jax as mj
from identification.fit.problem import prepare


def test_importing_the_packages_leaves_jax_in_its_default_precision():
    code = "import jax, mecanum_jax, identification, identification.fit.run; print(jax.config.read('jax_enable_x64'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_model_runs_in_float32_and_agrees_with_float64():
    scenario = mj.paper_scenario("forward-right")
    with jax.enable_x64(False):
        traj32 = mj.simulate(mj.nexus_params(rho1=0.15), mj.rest_state(), scenario.torques, scenario.dt)
        assert traj32.pose.dtype == np.float32
    traj64 = mj.simulate(mj.nexus_params(rho1=0.15), mj.rest_state(), scenario.torques, scenario.dt)
    assert traj64.pose.dtype == np.float64
    # 200 RK4 steps in float32 (eps 6e-8): the path agrees to well under a millimetre.
    np.testing.assert_allclose(np.asarray(traj32.pose), np.asarray(traj64.pose), atol=1e-4)


def test_the_identification_refuses_float32_and_says_how_to_switch():
    run = mj.load_run(Path(__file__).resolve().parents[1] / "datasets" / "nexus_run.mcap")
    with jax.enable_x64(False), pytest.raises(mj.PrecisionError, match=r"mecanum_jax\.enable_x64\(\)"):
        prepare(run)
    assert mj.x64_enabled()  # the context restored the suite's float64
