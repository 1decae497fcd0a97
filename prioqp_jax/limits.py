"""What one run may ask for: seeds, step counts, and memory (checked before any work).

The experiments estimate the memory a run needs from its sizes (teams, recorded frames,
chunk, batch) with `check_memory`, so that a size that cannot fit is refused with the
estimate in a one-line `ValueError` instead of aborting the process half-way.
"""

from __future__ import annotations

import os

#: Largest PRNG seed: `jax.random.PRNGKey` takes a signed 64-bit integer.
MAX_SEED = 2**63 - 1
#: Most control steps one rollout may take.
MAX_STEPS = 2**31 - 1
#: Share of the machine's memory a run may plan to use (the rest: OS, other processes,
#: and the error of the estimates).
MEMORY_FRACTION = 0.9
#: What every run needs whatever its sizes: the Python/JAX/XLA runtime and compilation
#: (about 0.9 GB peak RSS for a hexagon run on the 2-core test machine).
BASE_BYTES = 1 << 30

_GB = 1e9


def check_seed(seed, name: str = "seed") -> int:
    """`seed` as an int, or ValueError naming `name` unless an integer in [0, MAX_SEED]."""
    if isinstance(seed, bool) or not hasattr(seed, "__index__"):
        raise ValueError(f"{name} must be an integer in [0, 2**63 - 1], got {seed!r}")
    seed = int(seed)
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"{name} must be in [0, 2**63 - 1], got {seed}")
    return seed


def machine_memory_bytes() -> int:
    """Physical memory, or the cgroup's memory limit when that is lower (containers)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return int(total)


def check_memory(estimate_bytes: float, what: str) -> None:
    """Refuse a run whose estimated memory exceeds MEMORY_FRACTION of the machine's.

    Args:
        estimate_bytes: the run's estimated peak memory.
        what: the arguments that set the sizes, for the message (e.g. "--teams 10000000000").

    Raises:
        ValueError: one line with the estimate and the machine's memory.
    """
    have = MEMORY_FRACTION * machine_memory_bytes()
    if estimate_bytes > have:
        raise ValueError(
            f"{what} needs about {estimate_bytes / _GB:,.1f} GB of memory (estimated from "
            f"its sizes), more than the {have / _GB:,.1f} GB available to a run here"
        )
