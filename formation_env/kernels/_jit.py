"""The kernels' one decorator: ``numba.njit(cache=True)``, falling back to no disk cache when none is writable.

Numba caches compiled kernels next to their sources (``__pycache__``), or, when that is read-only (a system
install), in the user's cache directory (``~/.cache/numba``); ``NUMBA_CACHE_DIR`` overrides both. When no
directory is writable Numba refuses ``cache=True`` at import time; the kernels then compile on every start
instead, with a warning that says how to keep them.
"""

from __future__ import annotations

import warnings

from numba import njit


def kernel(fn=None, *, inline: str = "never"):
    """``@kernel`` or ``@kernel(inline="always")``: ``numba.njit(cache=True, inline=inline)`` of ``fn``."""
    def wrap(f):
        try:
            return njit(cache=True, inline=inline)(f)
        except RuntimeError as err:                     # "cannot cache function ...: no locator available"
            warnings.warn(f"formation_env.kernels: {err}; the kernels compile on every start. Set NUMBA_CACHE_DIR "
                          "to a writable directory to keep them.", RuntimeWarning, stacklevel=2)
            return njit(inline=inline)(f)
    return wrap if fn is None else wrap(fn)
