"""The env's compiled per-step numerics (Numba ``njit`` kernels), one module per concern.

Every kernel is a pure function of float64 / int64 NumPy arrays and scalars (no Python objects, no globals),
so it runs compiled or, under ``NUMBA_DISABLE_JIT=1``, as plain Python (for debugging and coverage). The
Python layer above (:mod:`formation_env.env`, :mod:`formation_env.kinematics`, :mod:`formation_env.formation`)
only gathers inputs and unpacks outputs.

- :mod:`.kinematics`: the plant integrators of eq. (22) and the angle wrap.
- :mod:`.formation`: the formation error (corrected eq. 23), the stage cost of eq. (5), the slot errors.
- :mod:`.constraints`: robot-robot and robot-obstacle distances, violation counts, the nearest robots and
  obstacles (a cell grid over the sensing radius, O(M) per step).
- :mod:`.messages`: measurement noise, message delays and burst drops.
- :mod:`.observation`: the flat observation rows of the ParallelEnv.
- :mod:`.sensing`: one compiled call per step that composes the four above.

Compilation is lazy (on the first call) and cached on disk (``cache=True``): next to the sources in
``__pycache__``, or, when that directory is not writable (a read-only install), in Numba's user cache
directory; ``NUMBA_CACHE_DIR`` overrides both.
"""

from ._jit import kernel, package_stamp  # noqa: E402  (the one decorator, also for sldmpc_agents' kernels)

__all__ = ["kernel", "package_stamp"]
