"""Kernels of the plant: unicycle-with-speed kinematics (eq. 22) integrated over one sampling interval.

States ``q`` are (n, 4) float64 = (px [m], py [m], theta [rad], v [m/s]); inputs ``u`` are (n, 2) float64 =
(a [m/s^2], omega [rad/s]), held constant over the interval (zero-order hold).
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

EULER, SEMI_IMPLICIT, RK4 = 0, 1, 2
"""Integrator codes of :func:`integrate` (``formation_env.kinematics.INTEGRATORS`` in this order)."""


@kernel
def wrap(a: float) -> float:
    """One angle [rad] mapped to [-pi, pi) (the float modulo of Python and NumPy: bitwise ``wrap_angle``)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@kernel
def wrap_array(a: np.ndarray) -> np.ndarray:
    """Angles (n,) float64 [rad] -> (n,) float64 wrapped to [-pi, pi)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = wrap(a[i])
    return out


@kernel
def integrate(q: np.ndarray, u: np.ndarray, dt: float, method: int, substeps: int, v_min: float,
              v_max: float) -> np.ndarray:
    """One interval of eq. (22) for n robots.

    Args:
        q: (n, 4) float64 states. u: (n, 2) float64 inputs (already saturated).
        dt: interval [s]. method: ``EULER`` (0) (the scheme whose error dynamics are exactly eq. 25),
            ``SEMI_IMPLICIT`` (1) (speed first, then position with the new speed) or ``RK4`` (2) (``substeps``
            classical Runge-Kutta sub-steps).
        v_min, v_max: speed bounds applied after the step [m/s] (-inf / inf: none).

    Returns:
        (n, 4) float64 next states, theta wrapped to [-pi, pi).
    """
    n = q.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        px, py, th, v = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        a, om = u[i, 0], u[i, 1]
        if method == RK4:
            h = dt / substeps
            hh = 0.5 * h
            h6 = h / 6.0
            for _ in range(substeps):
                k1x, k1y = v * math.cos(th), v * math.sin(th)
                th2, v2 = th + hh * om, v + hh * a
                k2x, k2y = v2 * math.cos(th2), v2 * math.sin(th2)
                th3, v3 = th + hh * om, v + hh * a
                k3x, k3y = v3 * math.cos(th3), v3 * math.sin(th3)
                th4, v4 = th + h * om, v + h * a
                k4x, k4y = v4 * math.cos(th4), v4 * math.sin(th4)
                px = px + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
                py = py + h6 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
                th = th + h6 * (om + 2.0 * om + 2.0 * om + om)
                v = v + h6 * (a + 2.0 * a + 2.0 * a + a)
            nx, ny, nth, nv = px, py, th, v
        else:
            nv = v + dt * a
            vp = v if method == EULER else nv
            nx = px + dt * vp * math.cos(th)
            ny = py + dt * vp * math.sin(th)
            nth = th + dt * om
        out[i, 0] = nx
        out[i, 1] = ny
        out[i, 2] = wrap(nth)
        if nv < v_min:
            nv = v_min
        if nv > v_max:
            nv = v_max
        out[i, 3] = nv
    return out
