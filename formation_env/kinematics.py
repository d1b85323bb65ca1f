"""Unicycle-with-speed kinematics (eq. 22) and its integrators (spec §1.2), vectorised over robots.

State ``q`` has shape (M, 4) = (px, py, theta, v); input ``u`` has shape (M, 2) = (a, omega). The numerics are
the compiled kernels of :mod:`formation_env.kernels.kinematics`; this module checks and reshapes.
"""

from __future__ import annotations

import math

import numpy as np

from .kernels import kinematics as _kin

__all__ = ["INTEGRATORS", "integrate", "integrator_code", "wrap_angle"]

INTEGRATORS = ("euler", "semi_implicit", "rk4")


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def integrator_code(method: str) -> int:
    """The kernel code of an integrator name (``"euler"``, ``"semi_implicit"``, ``"rk4"``).

    Raises:
        ValueError: an unknown name.
    """
    if method not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {method!r}")
    return INTEGRATORS.index(method)


def integrate(q: np.ndarray, u: np.ndarray, dt: float, method: str = "euler", substeps: int = 10,
              speed_limits: tuple[float | None, float | None] = (None, None)) -> np.ndarray:
    """One sampling interval with the input held constant (zero-order hold).

    Args:
        q: (..., 4) states.
        u: (..., 2) inputs (already saturated).
        dt: interval [s].
        method: ``"euler"`` (the scheme whose error dynamics are exactly eq. 25), ``"semi_implicit"``
            (speed first, then position with the new speed) or ``"rk4"`` (``substeps`` RK4 sub-steps).
        speed_limits: optional (v_min, v_max) applied after the step.

    Returns:
        (..., 4) next states, theta wrapped to [-pi, pi).
    """
    code = integrator_code(method)
    q, u = np.asarray(q, dtype=np.float64), np.asarray(u, dtype=np.float64)
    if q.shape[-1:] != (4,) or u.shape[-1:] != (2,):
        raise ValueError(f"integrate needs states (..., 4) and inputs (..., 2), got {q.shape} and {u.shape}")
    lo, hi = speed_limits
    limits = (-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi))
    if (q.ndim == 2 and u.ndim == 2 and q.shape[1] == 4 and u.shape == (q.shape[0], 2) and q.flags.c_contiguous
            and u.flags.c_contiguous):
        return _kin.integrate(q, u, float(dt), code, int(substeps), *limits)      # (M, 4): no reshaping
    lead = np.broadcast_shapes(q.shape[:-1], u.shape[:-1])
    qb = np.ascontiguousarray(np.broadcast_to(q, lead + (4,))).reshape(-1, 4)
    ub = np.ascontiguousarray(np.broadcast_to(u, lead + (2,))).reshape(-1, 2)
    return _kin.integrate(qb, ub, float(dt), code, int(substeps), *limits).reshape(lead + (4,))
