"""The derivative of a trajectory with respect to every parameter, through the rollout.

    python examples/trajectory_gradient.py [OUT_DIR]

``mecanum_jax.simulate`` is a pure JAX function, so ``jax.jacfwd`` and ``jax.grad`` go
through the whole RK4 rollout.  For the paper's ``forward-right`` ramp (2 s, the NEXUS
robot with its centre of mass 3 cm behind the geometric centre and some wheel friction) this
prints

- d(x, y, psi at t = 2 s) / d(parameter) for all fifteen parameters (``jax.jacfwd``: a
  ``Params`` of derivatives comes back, one field per parameter), and the same relative
  (per 1% change of the parameter);
- the gradient of a scalar loss (squared distance of the whole path from the nominal
  path of a centred vehicle) by reverse mode (``jax.grad``), checked against a central
  finite difference for one parameter;

and writes ``OUT_DIR/gradient.json`` and ``OUT_DIR/path_jacobian.npz`` (the derivative of
the path x(t), y(t), psi(t) with respect to every parameter, shape (T + 1, 3) each).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

mj.enable_x64()  # float64, as the command line computes (the fits need it)


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="gradient-"))
    out.mkdir(parents=True, exist_ok=True)

    params = mj.nexus_params(rho1=0.17, b=0.003, tau_c=0.025)  # rho2 = 0.4 - rho1 = 0.23
    scenario = mj.paper_scenario("forward-right")  # M_i = (1, 0, 0, 1) x 0.9 t / 2 N m, dt = 10 ms
    torques, dt = jnp.asarray(scenario.torques), scenario.dt

    def path(p: mj.Params):
        return mj.simulate(p, mj.rest_state(), torques, dt, substeps=4).pose  # (T + 1, 3)

    # Forward mode: one tangent per parameter (12), the whole path's derivative at once.
    jac = jax.jit(jax.jacfwd(path))(params)  # a Params whose fields are (T + 1, 3) arrays
    end = np.asarray(path(params)[-1])
    print(f"forward-right ramp, 2 s: the robot ends at x = {end[0]:.4f} m, y = {end[1]:.4f} m, psi = {end[2]:.4f} rad")
    print(
        f"{'parameter':<9} {'value':>10} {'dx/dp':>12} {'dy/dp':>12} {'dpsi/dp':>12}   "
        f"{'x, y [mm], psi [mrad] per +1%':>32}"
    )
    table = {}
    for name in mj.PARAM_NAMES:
        value = float(getattr(params, name))
        d_end = np.asarray(getattr(jac, name)[-1])  # d(x, y, psi)(2 s) / d name
        per_percent = d_end * 0.01 * value * 1e3
        table[name] = {"value": value, "d_final_pose": d_end.tolist(), "per_percent_mm_mrad": per_percent.tolist()}
        print(
            f"{name:<9} {value:>10.4g} {d_end[0]:>12.4g} {d_end[1]:>12.4g} {d_end[2]:>12.4g}   "
            f"{per_percent[0]:>10.3f} {per_percent[1]:>10.3f} {per_percent[2]:>10.3f}"
        )

    # Reverse mode: the gradient of one scalar with respect to every parameter.
    centred = path(params.replace(rho1=0.2, rho2=0.2))

    def loss(p: mj.Params):
        return jnp.sum((path(p)[:, :2] - centred[:, :2]) ** 2) * dt  # m^2 s

    value, grad = jax.jit(jax.value_and_grad(loss))(params)
    h = 1e-6
    fd = (
        loss(params.replace(rho1=params.rho1 + h, rho2=params.rho2 - h))
        - loss(params.replace(rho1=params.rho1 - h, rho2=params.rho2 + h))
    ) / (2 * h)
    # Moving the centre of mass with the axles held changes rho1 and rho2 in opposite directions.
    along = float(grad.rho1 - grad.rho2)
    print(
        f"path loss against a centred vehicle: {float(value):.5g} m^2 s; d loss / d rho1 (rho1 + rho2 held): "
        f"jax.grad {along:.8g}, central difference {float(fd):.8g}"
    )

    (out / "gradient.json").write_text(
        json.dumps(
            {
                "scenario": scenario.name,
                "final_pose": end.tolist(),
                "d_final_pose": table,
                "loss": float(value),
                "loss_gradient": {n: float(getattr(grad, n)) for n in mj.PARAM_NAMES},
                "d_loss_d_rho1_wheelbase_held": {"jax_grad": along, "central_difference": float(fd)},
            },
            indent=2,
        )
    )
    np.savez(
        out / "path_jacobian.npz",
        time=np.asarray(mj.simulate(params, mj.rest_state(), torques, dt).time),
        **{name: np.asarray(getattr(jac, name)) for name in mj.PARAM_NAMES},
    )
    print(f"wrote {out / 'gradient.json'} and {out / 'path_jacobian.npz'}")


if __name__ == "__main__":
    main()
