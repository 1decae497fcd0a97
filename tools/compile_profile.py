"""pytest plugin: where the test suite's time goes, per test file and per test.

XLA compilation is most of the suite's time, and it is spent per distinct program (a new
shape, dtype or static option of ``solve_qp`` or of a rollout is a new program). This
plugin listens to JAX's monitoring events in every pytest process (the xdist workers
included) and, at the end of the run, prints per test file the seconds of XLA compilation,
of tracing, the number of compiled programs and the wall time of its tests, and writes the
same per test to a JSON file::

    python -m pytest -p tools.compile_profile [--compile-profile PATH]

(run from the project root, so that ``tools`` is importable). PATH defaults to
``.cache/compile-profile.json``. Programs compiled by a test's subprocesses (the CLI and
two-process tests) are not seen; programs loaded from the persistent compilation cache are
counted under ``cache_hits`` rather than compiled.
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
}
_HIT = "/jax/compilation_cache/cache_hits"


_FIELDS = ("compile_s", "trace_s", "programs", "cache_hits", "wall_s")


class _Recorder:
    """Seconds of compilation and tracing, programs and cache hits, per test."""

    def __init__(self):
        self.current = "(collection)"
        self.rows = collections.defaultdict(lambda: dict.fromkeys(_FIELDS, 0))

    def on_duration(self, event, duration, **kwargs):
        key = _EVENTS.get(event)
        if key is not None:
            row = self.rows[self.current]
            row[key] += duration
            if key == "compile_s":
                row["programs"] += 1

    def on_event(self, event, **kwargs):
        if event == _HIT:
            self.rows[self.current]["cache_hits"] += 1

    def merge(self, rows):
        """Add another process's rows (an xdist worker's) to these."""
        for test, row in rows.items():
            mine = self.rows[test]
            for k in _FIELDS:
                mine[k] += row[k]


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
        config.workeroutput["compile_profile"] = dict(config._compile_profile.rows)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """On the xdist controller: add a finished worker's rows."""
    rows = getattr(node, "workeroutput", {}).get("compile_profile")
    if rows:
        node.config._compile_profile.merge(rows)


def _by_file(rows):
    files = collections.defaultdict(lambda: dict.fromkeys(_FIELDS, 0))
    for test, row in rows.items():
        f = files[test.split("::")[0]]
        for k in _FIELDS:
            f[k] += row[k]
    return dict(sorted(files.items(), key=lambda kv: -kv[1]["compile_s"]))


def _line(row, name):
    return (f"{row['compile_s']:10.1f} {row['trace_s']:8.1f} {row['programs']:8d}"
            f" {row['cache_hits']:10d} {row['wall_s']:8.1f}  {name}")


def pytest_terminal_summary(terminalreporter, config):
    if hasattr(config, "workerinput"):
        return
    rows = dict(config._compile_profile.rows)
    files = _by_file(rows)
    out = Path(config.getoption("--compile-profile")).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as f:
        json.dump({"tests": rows, "files": files}, f, indent=1)
    os.replace(f.name, out)
    tr = terminalreporter
    tr.section("compilation per test file (tools.compile_profile)")
    tr.write_line(f"{'compile s':>10} {'trace s':>8} {'programs':>8} {'cache hits':>10}"
                  f" {'tests s':>8}  file")
    for name, row in files.items():
        tr.write_line(_line(row, name))
    total = {k: sum(row[k] for row in files.values()) for k in _FIELDS}
    tr.write_line(_line(total, f"(all; per test: {out})"))
