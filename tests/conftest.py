"""Test configuration: float64 on (the library itself never touches global JAX config),
compiled programs kept on disk, and released from memory before a worker runs out of
memory mappings."""

import functools
import os
from pathlib import Path

# XLA compilation is most of the suite's time (a solve_qp program: ~2 s to trace, ~6 s to
# compile; a closed-loop rollout ~15 s). JAX's persistent compilation cache keeps every
# program that took over a second on disk, so a program compiled by one test worker, by
# a subprocess, or again after `jax.clear_caches()` below is loaded instead (6.7 s -> 2.0 s
# for a solve_qp program), and so is every program of an earlier run on this machine.
# The key is the program and the compiler's flags and version: a change to the code is a
# new entry. Environment variables, so that the tests' subprocesses use it too; set
# JAX_ENABLE_COMPILATION_CACHE=false to run without it.
_CACHE_DIR = Path(__file__).resolve().parents[1] / ".cache" / "jax-compilation"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE_DIR))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 * 2**30))  # LRU, bytes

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
