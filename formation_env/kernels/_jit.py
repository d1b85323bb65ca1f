"""The kernels' one decorator: ``numba.njit(cache=True)``, with the cache keyed by the whole kernel package.

Numba caches compiled kernels next to their sources (``__pycache__``), or, when that is read-only (a system
install), in the user's cache directory (``~/.cache/numba``); ``NUMBA_CACHE_DIR`` overrides both. When no
directory is writable Numba refuses ``cache=True`` at import time; the kernels then compile on every start
instead, with a warning that says how to keep them.

Numba checks a cached kernel against its own source file only, so a kernel that calls one from another file
would keep running the callee's old code after that file changes (an edit, or an upgrade that leaves the old
``__pycache__``). Here every kernel's cache entry is stamped with a hash of all the package's kernel sources
instead: any change to any of them recompiles them all.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import pathlib
import warnings

from numba import njit


@functools.lru_cache(maxsize=None)
def package_stamp(directory: str) -> bytes:
    """SHA-256 of the names and contents of the ``*.py`` files in ``directory``."""
    digest = hashlib.sha256()
    for path in sorted(pathlib.Path(directory).glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.digest()


def _stamp_with_package(dispatcher, fn) -> None:
    # numba 0.68 (pinned): Cache._cache_file is the IndexDataCacheFile whose _source_stamp it compares with the
    # stored index on load and writes on save; a NullCache (no cache directory) has no such file
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is not None:
        cache_file._source_stamp = package_stamp(str(pathlib.Path(inspect.getfile(fn)).resolve().parent))


def kernel(fn=None, *, inline: str = "never"):
    """``@kernel`` or ``@kernel(inline="always")``: ``numba.njit(cache=True, inline=inline)`` of ``fn``."""
    def wrap(f):
        try:
            dispatcher = njit(cache=True, inline=inline)(f)
        except RuntimeError as err:                     # "cannot cache function ...: no locator available"
            warnings.warn(f"formation_env.kernels: {err}; the kernels compile on every start. Set NUMBA_CACHE_DIR "
                          "to a writable directory to keep them.", RuntimeWarning, stacklevel=2)
            return njit(inline=inline)(f)
        _stamp_with_package(dispatcher, f)
        return dispatcher
    return wrap if fn is None else wrap(fn)
