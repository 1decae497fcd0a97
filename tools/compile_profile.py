"""pytest plugin: where the test suite's time goes, per test file and per test.

XLA compilation is most of the suite's time, and it is spent per distinct program (a new
shape, dtype or static option of ``solve_qp`` or of a rollout is a new program). This
plugin listens to JAX's monitoring events in every pytest process (the xdist workers
included) and, at the end of the run, prints per test file the seconds of XLA compilation,
of tracing and of lowering, the number of compiled programs and the wall time of its
tests, then the compilation seconds per jitted function, and writes the same per test and
per function to a JSON file::

    python -m pytest -p tools.compile_profile [--compile-profile PATH]

(run from the project root, so that ``tools`` is importable). PATH defaults to
``.cache/compile-profile.json``. Programs compiled by a test's subprocesses (the CLI and
two-process tests) are not seen. A program loaded from the persistent compilation cache is
counted under ``cache_hits`` too, and its loading time (about a third of its compilation
for a solve_qp program) under ``compile_s``: JAX times the two as one step.
"""

from __future__ import annotations

import collections
import json
import os
import tempfile
import time
from pathlib import Path

import pytest

_EVENTS = {
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
}
_HIT = "/jax/compilation_cache/cache_hits"


_FIELDS = ("compile_s", "trace_s", "lower_s", "programs", "cache_hits", "wall_s")


class _Recorder:
    """Seconds of compilation, tracing and lowering, programs and cache hits, per test;
    programs and seconds of compilation per jitted function."""

    def __init__(self):
        self.current = "(collection)"
        self.rows = collections.defaultdict(lambda: dict.fromkeys(_FIELDS, 0))
        #: per function name: [programs compiled, seconds of compilation]
        self.functions = collections.defaultdict(lambda: [0, 0.0])

    def _add_function(self, name, count, seconds):
        entry = self.functions[name]
        entry[0] += count
        entry[1] += seconds

    def on_duration(self, event, duration, fun_name="", **kwargs):
        key = _EVENTS.get(event)
        if key is not None:
            row = self.rows[self.current]
            row[key] += duration
            if key == "compile_s":
                row["programs"] += 1
                self._add_function(fun_name, 1, duration)

    def on_event(self, event, **kwargs):
        if event == _HIT:
            self.rows[self.current]["cache_hits"] += 1

    def merge(self, rows, functions):
        """Add another process's rows and functions (an xdist worker's) to these."""
        for test, row in rows.items():
            mine = self.rows[test]
            for k in _FIELDS:
                mine[k] += row[k]
        for name, (count, seconds) in functions.items():
            self._add_function(name, count, seconds)


def pytest_addoption(parser):
    parser.addoption("--compile-profile", default=".cache/compile-profile.json",
                     help="where tools.compile_profile writes its per-test JSON")


def pytest_configure(config):
    import jax

    config._compile_profile = recorder = _Recorder()
    jax.monitoring.register_event_duration_secs_listener(recorder.on_duration)
    jax.monitoring.register_event_listener(recorder.on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    recorder = item.config._compile_profile
    recorder.current = item.nodeid
    start = time.perf_counter()
    yield
    recorder.rows[item.nodeid]["wall_s"] += time.perf_counter() - start
    recorder.current = "(between tests)"


def pytest_sessionfinish(session):
    """On an xdist worker: hand the rows to the controller (``pytest_testnodedown``)."""
    config = session.config
    if hasattr(config, "workeroutput"):
        recorder = config._compile_profile
        config.workeroutput["compile_profile"] = (dict(recorder.rows), dict(recorder.functions))


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """On the xdist controller: add a finished worker's rows."""
    output = getattr(node, "workeroutput", {}).get("compile_profile")
    if output:
        node.config._compile_profile.merge(*output)


def _by_file(rows):
    files = collections.defaultdict(lambda: dict.fromkeys(_FIELDS, 0))
    for test, row in rows.items():
        f = files[test.split("::")[0]]
        for k in _FIELDS:
            f[k] += row[k]
    return dict(sorted(files.items(), key=lambda kv: -kv[1]["compile_s"]))


def _line(row, name):
    return (f"{row['compile_s']:10.1f} {row['trace_s']:8.1f} {row['lower_s']:8.1f}"
            f" {row['programs']:8d}"
            f" {row['cache_hits']:10d} {row['wall_s']:8.1f}  {name}")


def pytest_terminal_summary(terminalreporter, config):
    if hasattr(config, "workerinput"):
        return
    rows = dict(config._compile_profile.rows)
    files = _by_file(rows)
    functions = dict(sorted(config._compile_profile.functions.items(), key=lambda kv: -kv[1][1]))
    out = Path(config.getoption("--compile-profile")).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as f:
        json.dump({"tests": rows, "files": files, "functions": functions}, f, indent=1)
    os.replace(f.name, out)
    tr = terminalreporter
    tr.section("compilation per test file (tools.compile_profile)")
    tr.write_line(f"{'compile s':>10} {'trace s':>8} {'lower s':>8} {'programs':>8}"
                  f" {'cache hits':>10}"
                  f" {'tests s':>8}  file")
    for name, row in files.items():
        tr.write_line(_line(row, name))
    total = {k: sum(row[k] for row in files.values()) for k in _FIELDS}
    tr.write_line(_line(total, f"(all; per test: {out})"))
    tr.section("compilation per function (the fifteen costliest)")
    for name, (count, seconds) in list(functions.items())[:15]:
        tr.write_line(f"{seconds:10.1f} {count:8d}  {name}")
