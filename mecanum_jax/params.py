"""Physical parameters of a four-wheel mecanum vehicle, as a pytree.

Symbols follow Becker et al. (2014), section 2.2, eq. (2.42):

============  ======  ==========================================================
field         unit    meaning
============  ======  ==========================================================
``m0``        kg      mass of the chassis (body)
``m1``        kg      mass of one wheel
``J0``        kg m^2  chassis moment of inertia about the vertical axis through C
``J1``        kg m^2  moment of inertia of one wheel about its spin axis
``J2``        kg m^2  moment of inertia of one wheel about the vertical axis
                      through the wheel centre
``rho1``      m       distance from C to the axle of wheels 3 and 4 (at body x = -rho1)
``rho2``      m       distance from C to the axle of wheels 1 and 2 (at body x = +rho2)
``l``         m       half track width (wheel centres at body y = +-l)
``R``         m       wheel radius
``b``         N m s   viscous wheel friction (model-notes section 6; 0 in the paper)
``tau_c``     N m     Coulomb wheel friction torque (0 in the paper)
``omega_s``   rad/s   smoothing rate of the Coulomb term, tanh(phidot / omega_s)
``b_roller``  N s/m   viscous loss of the rollers' rolling, on each wheel centre's
                      sideways speed (beyond the paper and model-notes: roller_forces)
``k_y``       1       the rollers' kinematic factor across the wheel: sideways the
                      wheels turn k_y times as fast as (2.13)-(2.16) say (1 in the
                      paper; kinematics.kinematic_factors)
``k_psi``     1       the same factor for the yaw rate (1 in the paper)
============  ======  ==========================================================

The paper's text calls the rho1 axle the *front* one, but its equations (2.13)-(2.16) and
(2.42) put it at negative body x (model-notes section 2).  We keep the symbols exactly as
the equations use them: wheels 1, 2 (front_left, front_right) sit at x = +rho2, wheels 3, 4
(rear_left, rear_right) at x = -rho1.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Params",
    "ParameterError",
    "PARAM_NAMES",
    "PARAM_UNITS",
    "nexus_params",
    "total_mass",
    "inertia_about_C",
    "yaw_inertia",
    "wheel_inertia_ratio",
    "hold_wheelbase",
]


class ParameterError(ValueError):
    """A parameter value is not physical (names the field and the value)."""


PARAM_NAMES: tuple[str, ...] = (
    "m0",
    "m1",
    "J0",
    "J1",
    "J2",
    "rho1",
    "rho2",
    "l",
    "R",
    "b",
    "tau_c",
    "omega_s",
    "b_roller",
    "k_y",
    "k_psi",
)
#: Unit of each parameter (the table above), for tables and plot axes.
PARAM_UNITS: dict[str, str] = {
    "m0": "kg",
    "m1": "kg",
    "J0": "kg m^2",
    "J1": "kg m^2",
    "J2": "kg m^2",
    "rho1": "m",
    "rho2": "m",
    "l": "m",
    "R": "m",
    "b": "N m s",
    "tau_c": "N m",
    "omega_s": "rad/s",
    "b_roller": "N s/m",
    "k_y": "1",
    "k_psi": "1",
}

# Which check each field gets when its value is concrete.
_POSITIVE = ("m0", "m1", "J0", "J1", "J2", "l", "R", "omega_s", "k_y", "k_psi")
_NON_NEGATIVE = ("rho1", "rho2", "b", "tau_c", "b_roller")


def _is_concrete(value: Any) -> bool:
    if isinstance(value, jax.core.Tracer):
        return False
    return isinstance(value, (int, float, np.ndarray, np.generic, jax.Array))


@dataclasses.dataclass(frozen=True)
class Params:
    """Vehicle parameters (a pytree whose fifteen leaves are the fields below).

    Leaves are scalars (Python floats or 0-d arrays); a batch of variants is a Params whose
    leaves have a leading axis, mapped with ``jax.vmap``.  Concrete values are checked when the
    object is built by a caller; objects rebuilt by JAX transformations (tracers,
    gradients, batched placeholders) are not, because a gradient is not a parameter set.

    Raises:
        ParameterError: a mass, inertia, ``l``, ``R``, ``omega_s``, ``k_y`` or ``k_psi`` that is not positive,
            a negative ``rho1``, ``rho2``, ``b``, ``tau_c`` or ``b_roller``, or a non-finite value.
    """

    m0: Any
    m1: Any
    J0: Any
    J1: Any
    J2: Any
    rho1: Any
    rho2: Any
    l: Any  # noqa: E741 -- the paper's symbol for the half track width
    R: Any
    b: Any = 0.0
    tau_c: Any = 0.0
    omega_s: Any = 0.1
    b_roller: Any = 0.0
    k_y: Any = 1.0
    k_psi: Any = 1.0

    def __post_init__(self) -> None:
        for name in PARAM_NAMES:
            value = getattr(self, name)
            if not _is_concrete(value):
                continue
            arr = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(arr)):
                raise ParameterError(f"parameter {name} must be finite, got {value!r}")
            if name in _POSITIVE and np.any(arr <= 0):
                raise ParameterError(f"parameter {name} must be positive, got {value!r}")
            if name in _NON_NEGATIVE and np.any(arr < 0):
                raise ParameterError(f"parameter {name} must be non-negative, got {value!r}")

    def replace(self, **changes: Any) -> Params:
        """A copy with some fields changed (validated like a new object)."""
        unknown = set(changes) - set(PARAM_NAMES)
        if unknown:
            raise ParameterError(f"unknown parameter name(s) {sorted(unknown)}; known: {', '.join(PARAM_NAMES)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in PARAM_NAMES}

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: Params | None = None) -> Params:
        """Build from a mapping of field names; missing fields come from ``base``."""
        unknown = set(values) - set(PARAM_NAMES)
        if unknown:
            raise ParameterError(f"unknown parameter name(s) {sorted(unknown)}; known: {', '.join(PARAM_NAMES)}")
        if base is None:
            missing = [n for n in PARAM_NAMES[:9] if n not in values]
            if missing:
                raise ParameterError(f"missing parameter(s) {missing}")
            return cls(**values)
        return base.replace(**values)

    def astype(self, dtype: Any) -> Params:
        """All leaves as arrays of ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype=dtype), self)


def _flatten(p: Params):
    return tuple(getattr(p, n) for n in PARAM_NAMES), None


def _unflatten(_aux, leaves) -> Params:
    # Bypasses __post_init__: JAX rebuilds Params from tracers, gradients and placeholders.
    obj = object.__new__(Params)
    for name, leaf in zip(PARAM_NAMES, leaves):
        object.__setattr__(obj, name, leaf)
    return obj


jax.tree_util.register_pytree_node(Params, _flatten, _unflatten)


def nexus_params(rho1: float = 0.2, rho2: float | None = None, **overrides: Any) -> Params:
    """The NEXUS robot of the paper's section 3, with stated inertia assumptions.

    From the paper's table: m0 = 20 kg, m1 = 0.3 kg, rho1 + rho2 = 0.4 m, l = 0.18 m,
    R = 0.05 m.  ``rho2`` defaults to ``0.4 - rho1`` so that the axle spacing stays 0.4 m.

    The paper gives no inertias; these are *assumptions* (model-notes section 3):

    - ``J1 = m1 R^2 / 2 = 3.75e-4 kg m^2``: the wheel as a uniform disc about its axle.
    - ``J2 = m1 (3 R^2 + w^2) / 12 = 2.5e-4 kg m^2``: the same wheel as a solid cylinder of
      width w = 0.05 m about a diameter (R^2/4 plus the width term).
    - ``J0 = m0 ((rho1 + rho2)^2 + (2 l)^2) / 12 = 0.48267 kg m^2``: the chassis as a
      uniform plate spanning the wheelbase (0.4 m) and the track (0.36 m).

    Friction is zero (the paper's model) unless given in ``overrides``.
    """
    m0, m1, l, R, wheelbase = 20.0, 0.3, 0.18, 0.05, 0.4
    if rho2 is None:
        rho2 = wheelbase - rho1
    wheel_width = 0.05
    values = dict(
        m0=m0,
        m1=m1,
        J0=m0 * (wheelbase**2 + (2 * l) ** 2) / 12.0,
        J1=m1 * R**2 / 2.0,
        J2=m1 * (3 * R**2 + wheel_width**2) / 12.0,
        rho1=rho1,
        rho2=rho2,
        l=l,
        R=R,
    )
    values.update(overrides)
    return Params.from_dict(values)


def hold_wheelbase(base: Params, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` (new values for some fields of ``base``, possibly traced) with the other
    of rho1 and rho2 added where one is given alone, so that rho1 + rho2, the axle spacing
    of ``base``, is held: a new rho1 moves the centre of mass C between fixed axles."""
    values = dict(values)
    total = float(base.rho1 + base.rho2)
    if "rho1" in values and "rho2" not in values:
        values["rho2"] = total - values["rho1"]
    elif "rho2" in values and "rho1" not in values:
        values["rho1"] = total - values["rho2"]
    return values


def total_mass(p: Params):
    """m = m0 + 4 m1 (the paper's m below (2.48))."""
    return p.m0 + 4.0 * p.m1


def inertia_about_C(p: Params):
    """J_C = J0 + 4 J2 + 2 m1 (rho1^2 + rho2^2 + 2 l^2), the general meaning of J_c in (2.45).

    For rho1 = rho2 = rho this is the paper's J0 + 4 [J2 + m1 (l^2 + rho^2)] (model-notes 1).
    """
    return p.J0 + 4.0 * p.J2 + 2.0 * p.m1 * (p.rho1**2 + p.rho2**2 + 2.0 * p.l**2)


def wheel_inertia_ratio(p: Params):
    """k = J1 / R^2, the wheels' spin inertia seen as a mass."""
    return p.J1 / p.R**2


def yaw_inertia(p: Params):
    """Jz = J_C + 2 k k_psi^2 ((l + rho1)^2 + (l + rho2)^2), the coefficient of psi'' in (2.45)
    (with the rollers' kinematic factor k_psi, 1 in the paper: dynamics module docstring)."""
    k = wheel_inertia_ratio(p)
    return inertia_about_C(p) + 2.0 * k * p.k_psi**2 * ((p.l + p.rho1) ** 2 + (p.l + p.rho2) ** 2)
