"""Floating-point precision: float64 is a choice the caller makes, not an import side effect.

JAX computes in float32 unless its 64-bit mode (``jax_enable_x64``) is on.  The model,
the integrator and the batched studies work in either precision (their dtype follows the
inputs); the identification needs float64: its Gauss-Newton normal equations square the
condition number of the residual Jacobian, and float32's 1e-7 leaves no digits for
friction or the wheel inertia.  The command line turns float64 on; in a script call
:func:`enable_x64` once, before creating arrays (or use ``with jax.enable_x64(True):``).
"""

from __future__ import annotations

import jax

__all__ = ["PrecisionError", "enable_x64", "require_x64", "x64_enabled"]


class PrecisionError(RuntimeError):
    """A computation that needs float64 was asked for while JAX works in float32."""


def enable_x64(enabled: bool = True) -> None:
    """Turn JAX's 64-bit mode on (or off, ``enabled=False``) for the whole process.

    Arrays created before the call keep their dtype; call it at the start of a script.
    """
    jax.config.update("jax_enable_x64", bool(enabled))


def x64_enabled() -> bool:
    """Whether JAX's 64-bit mode is on (globally or inside ``jax.enable_x64(True)``)."""
    return bool(jax.config.read("jax_enable_x64"))


def require_x64(what: str) -> None:
    """Raise :class:`PrecisionError` naming ``what`` unless float64 is on."""
    if not x64_enabled():
        raise PrecisionError(
            f"{what} needs float64, and JAX is in float32 mode: call mecanum_jax.enable_x64() "
            "at the start of the script (the mecanum-jax command line does this itself)"
        )
