"""Test configuration: float64 on (the library itself never touches global JAX config), and
compiled programs released before a worker runs out of memory mappings."""

import functools
import os

# Tests that need two host devices set this before JAX initialises; everything else
# runs on one CPU device as CI does.
os.environ.setdefault("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

#: Every executable XLA's CPU backend keeps alive holds memory mappings (a closed-loop
#: rollout about 1,900), and a process may hold at most ``vm.max_map_count`` (65,530 by
#: default) before the next compilation fails with a segmentation fault. A test worker
#: compiles hundreds of programs, so caches are cleared once the mappings pass this share.
MAP_SHARE = 0.4


def _map_count() -> int | None:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux
        return None


@functools.lru_cache(maxsize=1)
def _map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """After a test: clear JAX's caches if the process holds too many memory mappings."""
    yield
    count = _map_count()
    if count is not None and count > MAP_SHARE * _map_limit():
        jax.clear_caches()
