"""Test configuration: float64 on (the library itself never touches global JAX config),
programs compiled at XLA's lowest CPU optimization level, kept on disk, and released from
memory before a worker runs out of memory mappings."""

import functools
import os
from pathlib import Path

# XLA compilation is most of the suite's time (a solve_qp program: ~2 s to trace, ~4 s to
# compile; a closed-loop rollout ~15 s). JAX's persistent compilation cache keeps every
# program on disk, so a program compiled by one test worker, by a subprocess, or again
# after `jax.clear_caches()` below is loaded instead (6.7 s -> 2.0 s for a solve_qp
# program), and so is every program of an earlier run on this machine: also the ~2,000
# small programs of eager operations, each ~15 ms to compile (`-m "not slow"` with a
# filled cache, two alternating runs each, 2026-12-24: compilation and cache loads took 68
# and 41 test-seconds instead of 84 and 85 when only programs over a second were kept; from
# an empty cache the same). The key is the program and the compiler's flags and version: a
# change to the code is a new entry. Environment variables, so that the tests'
# subprocesses use it too; set JAX_ENABLE_COMPILATION_CACHE=false to run without it.
# The cache's size is capped by pruning it when a session starts (below), not by JAX's
# own limit: with a limit, JAX's every write lists and reads the whole directory (~80 ms
# a write at ~4,000 entries: more than compiling a small program anew).
_CACHE_DIR = Path(__file__).resolve().parents[1] / ".cache" / "jax-compilation"
#: The default cache folder's size after pruning, bytes (the whole suite's programs:
#: ~110 MB; each change to the solver adds its programs anew).
CACHE_MAX_BYTES = 4 * 2**30
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE_DIR))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# XLA's CPU compiler at its lowest optimization level and with its older fusion emitters:
# a solve_qp program (n = 8, m = 10, batch 64) compiles in 6 s instead of 18 s (and runs in
# 4.4 ms instead of 3.5 ms); tests/test_qp.py from an empty cache 288 s instead of 435 s
# (2 cores, 2026-12-19). A long rollout runs slower (the 30,000-step hexagon 64 s instead
# of 21 s after compiling), but compilation is most of the suite. The tests check answers,
# not speed; the benchmarks time XLA's defaults. PRIOQP_TEST_XLA_DEFAULTS=1 tests those.
# Each program's LLVM module is compiled whole: with both cores busy with test workers the
# default split for parallel code generation only adds work (a solve_qp program, batch
# 300, n = 8, m = 12: 5.4 s of CPU instead of 6.2 s, four alternating runs, 2026-12-21).
# Appended to the environment, so the tests' subprocesses compile the same way; tests that
# need two host devices add their flag to these.
from compile_flags import FAST_COMPILE_FLAGS  # noqa: E402

if os.environ.get("PRIOQP_TEST_XLA_DEFAULTS") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    if FAST_COMPILE_FLAGS not in _flags:  # (xdist workers inherit the controller's)
        os.environ["XLA_FLAGS"] = f"{_flags} {FAST_COMPILE_FLAGS}".strip()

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


def prune_cache(folder: Path, max_bytes: int) -> int:
    """Delete the oldest-written files of ``folder`` until the rest hold at most
    ``max_bytes``; returns the bytes deleted (0 if the folder does not exist)."""
    try:
        files = [(f.stat(), f) for f in folder.iterdir() if f.is_file()]
    except OSError:  # no cache yet
        return 0
    total = sum(st.st_size for st, _ in files)
    deleted = 0
    for st, f in sorted(files, key=lambda sf: sf[0].st_mtime):
        if total - deleted <= max_bytes:
            break
        try:
            f.unlink()
            deleted += st.st_size
        except OSError:  # removed by another process meanwhile
            pass
    return deleted


def pytest_sessionstart(session):
    """Cap the default compilation cache folder (in the controlling process only, before
    any worker runs)."""
    if not hasattr(session.config, "workerinput") and \
            os.environ["JAX_COMPILATION_CACHE_DIR"] == str(_CACHE_DIR):
        prune_cache(_CACHE_DIR, CACHE_MAX_BYTES)


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """After a test: clear JAX's caches if the process holds too many memory mappings."""
    yield
    count = _map_count()
    if count is not None and count > MAP_SHARE * _map_limit():
        jax.clear_caches()
