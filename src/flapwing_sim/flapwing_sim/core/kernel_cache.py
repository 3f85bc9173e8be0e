"""One numba cache entry per kernel, whatever path the kernel module was imported from.

numba keys a cached kernel by the directory of its source file as imported (``abspath``, links
not resolved). The colcon install (``build/flapwing_sim/flapwing_sim``, a symbolic link to the
source folder) and the source tree (benchmarks and scripts put ``src/flapwing_sim`` on
``sys.path``) import the same file under two paths, so every kernel was compiled and stored twice,
about 30 s each on a fresh machine (issue 28). :class:`SharedPathLocator` keys the kernels of
this package by their resolved path instead, so both imports share one cache entry.

The source stamp numba checks before loading an entry is the file's content hash, the same
through either path, so an edited kernel is still recompiled. numba 0.68 chooses a locator from
the class list of its cache implementation (``numba.core.caching.CacheImpl``); :func:`install`
puts this locator first, for this package's files only.
"""

from __future__ import annotations

import os
from typing import Any

from numba.core import caching

_PACKAGE_DIR = os.path.dirname(os.path.realpath(__file__))


class SharedPathLocator(caching.UserProvidedCacheLocator):  # type: ignore[misc]
    """The user-provided cache directory (``NUMBA_CACHE_DIR``), keyed by the resolved file path."""

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> SharedPathLocator | None:
        """Locator of a kernel of this package (any import path), else None (numba's own)."""
        real = os.path.realpath(py_file)
        if os.path.dirname(real) != _PACKAGE_DIR:
            return None
        locator: SharedPathLocator | None = super().from_function(py_func, real)
        return locator


def install() -> None:
    """Put :class:`SharedPathLocator` first in numba's locator list (idempotent)."""
    classes: list[Any] = caching.CacheImpl._locator_classes
    if SharedPathLocator not in classes:
        classes.insert(0, SharedPathLocator)
