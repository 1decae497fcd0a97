"""Test configuration: float64 on (the library itself never touches global JAX config)."""

import os

# Tests that need two host devices set this before JAX initialises; everything else
# runs on one CPU device as CI does.
os.environ.setdefault("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
