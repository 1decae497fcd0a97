"""Count XLA compilations per function (``jax.monitoring``), for the no-recompile tests."""

import collections

import jax

_COUNTS: collections.Counter = collections.Counter()


def _listener(event, duration, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
        _COUNTS[kwargs.get("fun_name", "")] += 1


jax.monitoring.register_event_duration_secs_listener(_listener)


def compiles(fun_name: str) -> int:
    """How many programs named ``jit(fun_name)`` this process has compiled so far."""
    return _COUNTS[f"jit({fun_name})"]
