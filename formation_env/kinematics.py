"""Unicycle-with-speed kinematics (eq. 22) and its integrators (spec §1.2), vectorised over robots.

State ``q`` has shape (M, 4) = (px, py, theta, v); input ``u`` has shape (M, 2) = (a, omega).
"""

from __future__ import annotations

import numpy as np

__all__ = ["INTEGRATORS", "integrate", "wrap_angle"]

INTEGRATORS = ("euler", "semi_implicit", "rk4")


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _qdot(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    th, v = q[..., 2], q[..., 3]
    return np.stack((v * np.cos(th), v * np.sin(th), u[..., 1], u[..., 0]), axis=-1)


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
    if method == "euler" or method == "semi_implicit":
        # element-wise assignment into one array: np.stack costs as much as the arithmetic at small M
        out = np.empty(np.broadcast_shapes(np.shape(q), np.shape(u)[:-1] + (4,)))
        th = q[..., 2]
        v2 = q[..., 3] + dt * u[..., 0]
        v = q[..., 3] if method == "euler" else v2
        out[..., 0] = q[..., 0] + dt * v * np.cos(th)
        out[..., 1] = q[..., 1] + dt * v * np.sin(th)
        out[..., 2] = th + dt * u[..., 1]
        out[..., 3] = v2
    elif method == "rk4":
        h = dt / substeps
        out = np.array(q, dtype=float)
        for _ in range(substeps):
            k1 = _qdot(out, u)
            k2 = _qdot(out + 0.5 * h * k1, u)
            k3 = _qdot(out + 0.5 * h * k2, u)
            k4 = _qdot(out + h * k3, u)
            out = out + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    else:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {method!r}")
    out[..., 2] = wrap_angle(out[..., 2])
    lo, hi = speed_limits
    if lo is not None or hi is not None:
        out[..., 3] = np.clip(out[..., 3], lo, hi)
    return out
