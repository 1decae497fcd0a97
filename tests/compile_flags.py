"""The XLA flags the test suite compiles with (set by ``conftest.py``; also read by
``tools/stage_compile_cost.py``, which measures programs as the suite compiles them)."""

#: XLA's CPU compiler at its lowest optimization level and with its older fusion emitters.
FAST_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
