"""The compiled per-step pipeline of SL-DMPC (Numba): the one implementation of its numerics.

Every module holds pure functions of arrays in and arrays out (no Python objects, no globals), float64 and int64
throughout, axis 0 the robot:

* :mod:`.barrier` — the truncated recentred log barrier of spec §3.2 over a robot's obstacle, look-ahead and
  collision-set terms (with the speed-aware pair term), its gradients in pose and error coordinates, the guard's
  margins and the relative actor features, for all robots of one stage;
* :mod:`.prediction` — one predicted stage: the policy of eq. (19) with the relative features, the Euler or
  semi-implicit unicycle step and the formation error of eq. (23) from the in-neighbours' predicted positions;
* :mod:`.rollout` — a whole predicted horizon with its cost J̄_N and margins (one call per rollout);
* :mod:`.adjoint` — the exact gradient of J̄_N by the backward (costate) pass, open or closed loop, and the
  weight step of the descent learner.

Neighbour data moves only through the index arrays of the published graph (``neighbor_index``: each robot's
in-neighbours, −1 where padded) and of the collision sets (``partner_index``); the Python layer above
(:mod:`sldmpc_agents.learner`, :mod:`sldmpc_agents.descent`) counts the messages those gathers stand for in
:class:`sldmpc_agents.network.Network`, so the audit of the distributed claim is unchanged.

Kernels are compiled on first use and cached on disk (``cache=True``); ``NUMBA_DISABLE_JIT=1`` runs the same
functions as plain Python (slow, for debugging and coverage).
"""

from __future__ import annotations

from formation_env.kernels import kernel as _kernel

__all__ = ["jit"]


def jit(fn):
    """The env's kernel decorator (:func:`formation_env.kernels.kernel`): ``numba.njit(cache=True)`` with every
    cache entry stamped by a hash of this package's kernel sources, so that a kernel calling one from another
    file (the rollout calls the barrier, the policy stage and the prediction) recompiles when that file changes
    — Numba alone checks a cached kernel against its own file only and would keep the callee's old code."""
    return _kernel(fn)
