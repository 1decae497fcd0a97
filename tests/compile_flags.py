"""The XLA flags the test suite compiles with (set by ``conftest.py``; also read by
``tools/stage_compile_cost.py``, which measures programs as the suite compiles them)."""

#: XLA's CPU compiler at its lowest optimization level, with its older fusion emitters, and
#: with each program's LLVM module compiled whole (the default splits it into parts for
#: parallel code generation, which costs more CPU time than it saves while both test
#: workers keep both cores busy).
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
                      " --xla_cpu_parallel_codegen_split_count=1")
