"""The numba cache is keyed by the kernel file's resolved path (flapwing_sim.core.kernel_cache).

The colcon install imports the kernel module through a symbolic link and the source tree
imports it directly; both must land on one cache entry, or set-up compiles every kernel twice.
"""

from __future__ import annotations

import os
from pathlib import Path

from flapwing_sim.core import kernel, kernel_cache

# numba's caching module through the kernel's import: numba reads NUMBA_CACHE_DIR when first
# imported, and the kernel module sets it first.
caching = kernel_cache.caching


def test_kernels_use_the_shared_locator() -> None:
    locator = kernel.advance_kernel._cache._impl._locator
    assert isinstance(locator, kernel_cache.SharedPathLocator)
    assert caching.CacheImpl._locator_classes[0] is kernel_cache.SharedPathLocator


def test_a_linked_import_path_shares_the_cache_entry(tmp_path: Path) -> None:
    real_file = Path(kernel.__file__).resolve()
    link = tmp_path / 'linked_core'
    link.symlink_to(real_file.parent, target_is_directory=True)
    linked_file = link / real_file.name
    func = kernel.advance_kernel.py_func
    through_link = kernel_cache.SharedPathLocator.from_function(func, str(linked_file))
    direct = kernel_cache.SharedPathLocator.from_function(func, str(real_file))
    assert through_link is not None
    assert direct is not None
    assert through_link.get_cache_path() == direct.get_cache_path()
    assert through_link.get_cache_path().startswith(os.environ['NUMBA_CACHE_DIR'])
    # numba's own locator keys the two paths apart: that is what the shared one fixes.
    own_link = caching.UserProvidedCacheLocator.from_function(func, str(linked_file))
    own_direct = caching.UserProvidedCacheLocator.from_function(func, str(real_file))
    assert own_link.get_cache_path() != own_direct.get_cache_path()


def test_files_of_other_packages_keep_numbas_locator(tmp_path: Path) -> None:
    other = tmp_path / 'other.py'
    other.write_text('def f():\n    return 1\n')

    def f() -> int:
        return 1

    assert kernel_cache.SharedPathLocator.from_function(f, str(other)) is None
