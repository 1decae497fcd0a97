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


class _Recorder:
    """Seconds of compilation and tracing, programs and cache hits of the running test."""

    def __init__(self):
        self.current = "(collection)"
        self.rows = collections.defaultdict(
            lambda: {"compile_s": 0.0, "trace_s": 0.0, "programs": 0, "cache_hits": 0,
                     "wall_s": 0.0})

    def on_duration(self, event, duration, **kwargs):
        key = _EVENTS.get(event)
        if key is not None:
            row = self.rows[self.current]
            row[key] += duration
            row["programs"] += key == "compile_s"

    def on_event(self, event, **kwargs):
        if event == _HIT:
            self.rows[self.current]["cache_hits"] += 1


def pytest_addoption(parser):
    parser.addoption("--compile-profile", default=".cache/compile-profile.json",
                     help="where tools.compile_profile writes its per-test JSON")


def pytest_configure(config):
    import jax

    recorder = _Recorder()
    config._compile_profile = recorder
    jax.monitoring.register_event_duration_secs_listener(recorder.on_duration)
    jax.monitoring.register_event_listener(recorder.on_event)
    out = Path(config.getoption("--compile-profile")).resolve()
    config._compile_profile_parts = out.with_name(out.name + ".parts")
    if not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        config._compile_profile_parts.mkdir(parents=True, exist_ok=True)
        for old in config._compile_profile_parts.glob("*.json"):
            old.unlink()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    recorder = item.config._compile_profile
    recorder.current = item.nodeid
    start = time.perf_counter()
    yield
    recorder.rows[item.nodeid]["wall_s"] += time.perf_counter() - start
    recorder.current = "(between tests)"


def pytest_sessionfinish(session):
    config = session.config
    parts = config._compile_profile_parts
    parts.mkdir(parents=True, exist_ok=True)
    (parts / f"{os.getpid()}.json").write_text(json.dumps(config._compile_profile.rows))


def _by_file(rows):
    files = collections.defaultdict(collections.Counter)
    for test, row in rows.items():
        files[test.split("::")[0]].update(row)
    return sorted(files.items(), key=lambda kv: -kv[1]["compile_s"])


def pytest_terminal_summary(terminalreporter, config):
    if hasattr(config, "workerinput"):
        return
    rows = {}
    for part in sorted(config._compile_profile_parts.glob("*.json")):
        rows.update(json.loads(part.read_text()))
    out = Path(config.getoption("--compile-profile")).resolve()
    with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as f:
        json.dump({"tests": rows, "files": dict(_by_file(rows))}, f, indent=1)
    os.replace(f.name, out)
    tr = terminalreporter
    tr.section("compilation per test file (tools.compile_profile)")
    tr.write_line(f"{'compile s':>10} {'trace s':>8} {'programs':>8} {'cache hits':>10}"
                  f" {'tests s':>8}  file")
    total = collections.Counter()
    for name, row in _by_file(rows):
        total.update(row)
        tr.write_line(f"{row['compile_s']:10.1f} {row['trace_s']:8.1f} {row['programs']:8d}"
                      f" {row['cache_hits']:10d} {row['wall_s']:8.1f}  {name}")
    tr.write_line(f"{total['compile_s']:10.1f} {total['trace_s']:8.1f} {total['programs']:8d}"
                  f" {total['cache_hits']:10d} {total['wall_s']:8.1f}  (all; per test: {out})")
