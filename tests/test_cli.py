"""The `prioqp` console script: help, one-line errors, and the hexagon command's files."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from prioqp_jax.cli import build_parser, compilation_cache_dir, cpu_device_flags, main


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "prioqp_jax.cli", *args], capture_output=True, text=True,
        timeout=600,
    )


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "hexagon" in out


def test_subcommand_help_describes_options(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["hexagon", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--out", "--value-functions", "--l", "--kappa", "--dt", "--speed-limit"):
        assert opt in out


@pytest.mark.parametrize(
    "args",
    [
        ["hexagon"],  # --out missing
        ["hexagon", "--out", "x", "--l", "2"],
        ["hexagon", "--out", "x", "--kappa", "-1"],
        ["hexagon", "--out", "x", "--dt", "abc"],
        ["hexagon", "--out", "x", "--value-functions", "magic"],
        ["no-such-command"],
    ],
)
def test_bad_arguments_exit_nonzero_with_one_line(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err


def test_value_errors_become_one_line_messages(capsys, tmp_path):
    # dt = 0.007 does not divide 45 s: caught by the settings, reported as one line
    code = main(["hexagon", "--out", str(tmp_path), "--dt", "0.007"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err and "dt" in err


@pytest.mark.slow
def test_hexagon_command_writes_json_and_figures(tmp_path):
    # A coarse run (dt = 0.01) exercises the command end to end in a subprocess.
    res = run_cli("hexagon", "--out", str(tmp_path), "--dt", "0.01", "--record-every", "100",
                  "--value-functions", "analytic")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "hexagon.json").read_text())
    for key in ("t", "positions", "goals", "J", "W", "switch_times", "phases"):
        assert key in data
    assert len(data["positions"][0]) == 6 and len(data["J"][0]) == 4
    for png in ("hexagon_snapshots.png", "hexagon_values.png"):
        assert (tmp_path / png).stat().st_size > 10_000


@pytest.mark.parametrize(
    "args",
    [
        ["hexagon", "--out", "x", "--robot", "quadrotor"],
        ["hexagon", "--out", "x", "--safety-radius", "-0.3"],
        ["compare"],  # --out missing
        ["compare", "--out", "x", "--timing-states", "0"],
    ],
)
def test_hexagon_and_compare_options_reject_bad_values_in_one_line(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err


def test_safety_radius_too_large_is_a_one_line_error(capsys, tmp_path):
    # dt = 0.007 does not divide 45 s; a radius of 1.6 exceeds the hexagon's side (and the
    # initial closest pair, 1.51): both caught by the settings before anything runs
    assert main(["hexagon", "--out", str(tmp_path), "--safety-radius", "0.99",
                 "--dt", "0.007"]) == 2
    assert main(["hexagon", "--out", str(tmp_path), "--safety-radius", "1.6"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert all(e.startswith("prioqp: error:") for e in err) and "safety_radius" in err[-1]
    assert "compare" in build_parser().format_help()


# --------------------------------------------------------------------------- result sets
# Each command's computation is replaced by a canned result (the property is about the
# files, not the numbers); a writer that fails after other files of the run were produced
# must leave the previous result set byte for byte and no temporary behind.


def _previous_set(directory, names):
    directory.mkdir(parents=True, exist_ok=True)
    for name in names:
        (directory / name).write_bytes(f"previous {name}".encode())
    return {name: (directory / name).read_bytes() for name in names}


def _assert_unchanged(directory, before):
    assert sorted(p.name for p in directory.iterdir()) == sorted(before)
    for name, data in before.items():
        assert (directory / name).read_bytes() == data, name


def _fake_hexagon_result(settings):
    import numpy as np

    from prioqp_jax.paper.hexagon import HEXAGON_GOALS, HEXAGON_STACKS, HEXAGON_X0, TASK_NAMES
    from prioqp_jax.tasks import hexagon_weights

    t = [0.0, 15.0, 30.0, 45.0]
    return {
        "t": t, "positions": [HEXAGON_X0.tolist()] * 4, "goals": HEXAGON_GOALS.tolist(),
        "J": np.ones((4, 4)).tolist(), "W": hexagon_weights().tolist(),
        "switch_times": [15.0, 30.0], "task_names": list(TASK_NAMES),
        "stacks": [{"start": s, "levels": [list(v) for v in lv]} for s, lv in HEXAGON_STACKS],
        "phases": [{"phase": k + 1, "t": t[k + 1], "worst_edge_error": 0.0,
                    "goal_distance": [0.0] * 3} for k in range(3)],
        "compile_s": 0.0, "wall_s": 0.0, "failed_steps": 0, "min_pair_distance": 1.0,
    }


def _raise(error):
    def writer(*args, **kwargs):
        raise error
    return writer


@pytest.mark.parametrize(
    "failing, error, code",
    [("value_curves", OSError(28, "No space left on device"), 1),
     ("hexagon_snapshots", KeyboardInterrupt(), 130)],
)
def test_hexagon_failure_after_the_json_keeps_the_previous_results(
    tmp_path, monkeypatch, capsys, failing, error, code
):
    from prioqp_jax.paper import figures, hexagon

    before = _previous_set(tmp_path, ["hexagon.json", "hexagon_snapshots.png",
                                      "hexagon_values.png"])
    monkeypatch.setattr(hexagon, "run_hexagon", _fake_hexagon_result)
    monkeypatch.setattr(figures, failing, _raise(error))
    assert main(["hexagon", "--out", str(tmp_path), "--value-functions", "analytic"]) == code
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp:") and "\n" not in err
    _assert_unchanged(tmp_path, before)


def test_hexagon_success_replaces_the_whole_set(tmp_path, monkeypatch):
    from prioqp_jax.paper import hexagon

    before = _previous_set(tmp_path, ["hexagon.json", "hexagon_snapshots.png",
                                      "hexagon_values.png"])
    monkeypatch.setattr(hexagon, "run_hexagon", _fake_hexagon_result)
    assert main(["hexagon", "--out", str(tmp_path), "--value-functions", "analytic"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before)
    assert json.loads((tmp_path / "hexagon.json").read_text())["t"][-1] == 45.0
    for name in before:
        assert (tmp_path / name).read_bytes() != before[name]


def test_compare_failure_after_the_json_keeps_the_previous_results(tmp_path, monkeypatch):
    from prioqp_jax.paper import compare, figures

    def fake_compare(settings, **kwargs):
        phase = {"final_error": [0.1] * 4, "time_to_converge": [None, 1.0, 2.0, 3.0],
                 "qp_time_per_step_us": 1.0}
        scheme = {"phases": [phase] * 3, "failed_steps": 0, "max_qp_iterations": 1,
                  "rollout_wall_s": 0.0, "compile_s": 0.0, "t": [0.0], "errors": [[0.1] * 4]}
        return {"tol": 0.05, "schemes": {"k-matrix": scheme},
                "phases": [{"phase": k + 1, "start": 15.0 * k, "end": 15.0 * (k + 1),
                            "levels": [[0], [1, 2, 3]]} for k in range(3)]}

    before = _previous_set(tmp_path, ["compare.json", "compare.md", "compare.png"])
    monkeypatch.setattr(compare, "run_compare", fake_compare)
    monkeypatch.setattr(figures, "compare_errors", _raise(OSError(28, "disk full")))
    assert main(["compare", "--out", str(tmp_path), "--value-functions", "analytic"]) == 1
    _assert_unchanged(tmp_path, before)


def _fake_montecarlo_result(settings, **kwargs):
    q = {50: 0.0, 90: 0.0, 99: 0.0, 100: 0.0}
    return {"settings": {"mode": settings.mode, "horizon_s": 1.0}, "final_KJ_norm": [0.0],
            "KJ_ratio": [1e-3], "top_level_error": [1e-3], "tolerance": 1e-2,
            "converged_fraction": 1.0, "failed_steps": 0, "compile_s": 0.0, "wall_s": 1.0,
            "team_steps_per_s": 1.0, "KJ_ratio_quantiles": q, "top_level_error_quantiles": q,
            "not_converged": {"still moving at T": 0}, "teams_with_all_task_rows_active": 1,
            "converged_fraction_with_all_task_rows_active": 1.0}


def test_montecarlo_both_writes_both_studies_or_neither(tmp_path, monkeypatch):
    from prioqp_jax.paper import montecarlo

    names = ["montecarlo.json", "montecarlo_hist.png", "montecarlo_unrealizable.json",
             "montecarlo_unrealizable_hist.png"]
    before = _previous_set(tmp_path, names)
    monkeypatch.setattr(montecarlo, "run_montecarlo", _fake_montecarlo_result)
    real_figure, calls = montecarlo.histogram_figure, []

    def second_figure_fails(result, path):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real_figure(result, path)

    monkeypatch.setattr(montecarlo, "histogram_figure", second_figure_fails)
    argv = ["montecarlo", "--out", str(tmp_path), "--mode", "both", "--no-progress"]
    assert main(argv) == 130
    _assert_unchanged(tmp_path, before)
    monkeypatch.setattr(montecarlo, "histogram_figure", real_figure)
    assert main(argv) == 0  # --mode both, as --help offers it
    for name in names:
        assert (tmp_path / name).read_bytes() != before[name]
    modes = [json.loads((tmp_path / n).read_text())["settings"]["mode"] for n in names[::2]]
    assert modes == ["realizable", "unrealizable"]


def _fake_training(monkeypatch):
    import jax

    from prioqp_jax.learning.fvi import FVIResult
    from prioqp_jax.paper import training

    def train_setup(su, progress=True, snapshot_at=()):
        d = training.input_dim(su)
        params = jax.jit(lambda key: su.net.init(key, d))(jax.random.PRNGKey(0))
        history = {"loss": [1.0], "residual": [1.0]}
        return FVIResult(params, history, {e: params for e in snapshot_at}, 0.1,
                         {"median": 1.0, "mean": 1.0, "rms": 1.0})

    monkeypatch.setattr(training, "train_setup", train_setup)
    monkeypatch.setattr(training, "evaluate", lambda su, params: {})
    return training


def test_train_all_failure_in_the_last_task_keeps_every_previous_file(tmp_path, monkeypatch):
    training = _fake_training(monkeypatch)
    names = [f"{t}{ext}" for t in ("double-integrator", "go-to-goal", "formation")
             for ext in (".msgpack", ".json", "_training.png")] + ["train_summary.json"]
    before = _previous_set(tmp_path, names)
    real_plot, calls = training.plot_training, []

    def third_plot_fails(history, path, title):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real_plot(history, path, title)

    monkeypatch.setattr(training, "plot_training", third_plot_fails)
    assert main(["train", "all", "--out", str(tmp_path), "--quiet"]) == 1
    assert len(calls) == 3  # two tasks' checkpoints were written before the failure
    _assert_unchanged(tmp_path, before)


def test_double_integrator_failure_in_a_figure_keeps_the_previous_json(tmp_path, monkeypatch):
    training = _fake_training(monkeypatch)
    before = _previous_set(tmp_path, ["double_integrator.json", "double_integrator.png",
                                      "double_integrator_training.png"])
    monkeypatch.setattr(training, "plot_training", _raise(OSError(28, "disk full")))
    argv = ["double-integrator", "--out", str(tmp_path), "--epochs", "1", "--quiet"]
    assert main(argv) == 1
    _assert_unchanged(tmp_path, before)


LINE = str(Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "line.toml")
COMMANDS = {  # each subcommand with valid options that would otherwise start computing
    "run": ["run", LINE],
    "hexagon": ["hexagon", "--value-functions", "analytic"],
    "compare": ["compare", "--value-functions", "analytic"],
    "montecarlo": ["montecarlo", "--no-progress"],
    "train": ["train", "go-to-goal", "--quiet"],
    "double-integrator": ["double-integrator", "--quiet"],
}


@pytest.fixture
def no_computation(monkeypatch):
    """Make every command's computation fail loudly: a bad argument must stop before it."""
    from prioqp_jax import scenario
    from prioqp_jax.paper import compare, hexagon, montecarlo, training

    def computed(*args, **kwargs):
        raise AssertionError("the computation started")

    for module, name in [(hexagon, "run_hexagon"), (compare, "run_compare"),
                         (montecarlo, "run_montecarlo"), (training, "train_setup"),
                         (scenario, "run_scenario"),
                         (montecarlo, "run_scenario_montecarlo")]:
        monkeypatch.setattr(module, name, computed)


def test_every_subcommand_is_covered():
    names = set(build_parser()._subparsers._group_actions[0].choices)
    assert names == set(COMMANDS)


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("where", ["empty", "file", "below a file", "unwritable"])
def test_bad_out_is_refused_before_any_work(command, where, tmp_path, capsys,
                                             no_computation):
    (tmp_path / "file").write_text("x")
    out = {"empty": "", "file": str(tmp_path / "file"),
           "below a file": str(tmp_path / "file" / "sub"),
           "unwritable": "/proc/prioqp-test/out"}[where]
    try:
        code = main([*COMMANDS[command], "--out", out])
    except SystemExit as e:
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err and "--out" in err
    assert (tmp_path / "file").read_text() == "x"


_NUMBER_CLASSES = ["-1", "0", "abc", "nan", "inf", "-inf"]
_HEXAGON_BAD = [
    *[("--l", v) for v in [*_NUMBER_CLASSES, "0.7", "1e-300", "1e300"]],
    *[("--kappa", v) for v in [*_NUMBER_CLASSES, "1e-300", "1e300"]],
    *[("--dt", v) for v in [*_NUMBER_CLASSES, "0.2", "0.09", "1e-8", "1e300"]],
    *[("--speed-limit", v) for v in [*_NUMBER_CLASSES, "1e-300", "1e300"]],
    *[("--record-every", v) for v in ["-1", "0", "abc", "nan", "1.5", "7", str(10**30)]],
    *[("--safety-radius", v) for v in [*_NUMBER_CLASSES, "2", "1e300"]],
    ("--robot", "quadrotor"), ("--value-functions", "magic"),
]
BAD_VALUES = [
    *[("hexagon", opt, v) for opt, v in _HEXAGON_BAD],
    *[("compare", opt, v) for opt, v in _HEXAGON_BAD],
    *[("compare", "--timing-states", v) for v in ["-1", "0", "abc", "1.5"]],
    *[("compare", "--repeats", v) for v in ["-1", "0", "abc", str(10**9)]],
    *[("montecarlo", "--teams", v) for v in ["-1", "0", "abc", "1.5", "1e3"]],
    *[("montecarlo", "--dt", v) for v in [*_NUMBER_CLASSES, "0.5"]],
    *[("montecarlo", "--steps", v) for v in ["-1", "0", "abc", str(2**31)]],
    *[("montecarlo", "--chunk", v) for v in ["-1", "0", "abc"]],
    *[("montecarlo", "--tolerance", v) for v in [*_NUMBER_CLASSES, "1", "1e300"]],
    *[("montecarlo", "--qp-tol", v) for v in [*_NUMBER_CLASSES, "1e-300", "0.5"]],
    *[("montecarlo", "--seed", v) for v in ["-1", "abc", "1.5", "nan", str(2**63),
                                           "18446744073709551616"]],
    ("montecarlo", "--dtype", "float16"), ("montecarlo", "--mode", "x"),
    ("montecarlo", "--value-functions", "magic"), ("montecarlo", "--scenario", "none.toml"),
    *[("run", "--fps", v) for v in [*_NUMBER_CLASSES, "0.5", "100"]],
    *[("run", "--seed", v) for v in ["-1", "abc", str(2**63)]],
    ("run", "--value-functions", "magic"), ("hexagon", "--fps", "0"),
    ("hexagon", "--value-functions", "no/such/dir"),
    *[("train", "--seed", v) for v in ["-1", "abc", str(2**63), "18446744073709551616"]],
    *[("train", "--epochs", v) for v in ["-1", "0", "abc", "1.5"]],
    *[("train", "--batch-size", v) for v in ["-1", "0", "abc", "1.5"]],
    *[("double-integrator", "--seed", v) for v in ["-1", "abc", "18446744073709551616"]],
    *[("double-integrator", "--epochs", v) for v in ["-1", "0", "abc", "inf"]],
]


@pytest.mark.parametrize("command, option, value", BAD_VALUES)
def test_every_bad_value_is_one_line_naming_the_option_before_any_work(
    command, option, value, tmp_path, capsys, no_computation
):
    out = tmp_path / "out"
    try:
        code = main([*COMMANDS[command], "--out", str(out), option, value])
    except SystemExit as e:
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err, err
    name = option.lstrip("-")
    assert option in err or name.replace("-", "_") in err, err
    assert not out.exists()  # refused before anything was created


@pytest.mark.parametrize("argv, names", [
    (["montecarlo", "--teams", "10000000000"], "--teams 10000000000"),
    (["montecarlo", "--teams", "1000000", "--chunk", "1000000"], "--chunk 1000000"),
    (["hexagon", "--dt", "1e-7", "--record-every", "1"], "--dt 1e-07"),
    (["compare", "--dt", "1e-7", "--record-every", "1"], "--dt 1e-07"),
    (["train", "go-to-goal", "--batch-size", str(10**12)], "--batch-size"),
    (["double-integrator", "--epochs", str(10**12)], "--epochs"),
])
def test_sizes_that_cannot_fit_are_refused_with_the_estimate(argv, names, tmp_path, capsys,
                                                             monkeypatch, no_computation):
    from prioqp_jax import limits

    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: 16 * 10**9)  # a 16 GB box
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error:") and "\n" not in err, err
    assert names in err and "GB of memory" in err and "14.4 GB" in err, err
    assert not (tmp_path / "out").exists()


def test_montecarlo_gets_one_cpu_device_per_core():
    """The console script asks XLA for one CPU device per core for `montecarlo` only, keeps
    the other flags, and leaves a device count the user set (or one core) alone."""
    argv = ["montecarlo", "--out", "x"]
    assert cpu_device_flags(argv, {}, 2) == "--xla_force_host_platform_device_count=2"
    assert cpu_device_flags(argv, {"XLA_FLAGS": "--xla_cpu_foo=1"}, 4) == (
        "--xla_cpu_foo=1 --xla_force_host_platform_device_count=4")
    user = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    assert cpu_device_flags(argv, user, 2) is None
    assert cpu_device_flags(argv, {}, 1) is None
    assert cpu_device_flags(["hexagon", "--out", "x"], {}, 2) is None
    assert cpu_device_flags([], {}, 2) is None


def test_the_console_script_keeps_compiled_programs_in_a_user_cache(tmp_path):
    """The console script's compilation cache: under XDG_CACHE_HOME (created), never where
    JAX's own settings say otherwise, and off where the folder cannot be made."""
    got = compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path / "c")}, None, True)
    assert got == str(tmp_path / "c" / "prioqp_jax" / "jax-compilation")
    assert Path(got).is_dir()
    assert compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path / "d")}, "/elsewhere",
                                 True) is None
    assert compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path / "e")}, None, False) is None
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert compilation_cache_dir({"XDG_CACHE_HOME": str(blocker)}, None, True) is None


# (the full suite; the cache folder's rules in the edit loop: the test above)
@pytest.mark.slow
def test_the_console_script_fills_its_cache_and_a_later_run_reads_it(tmp_path):
    """End to end in fresh processes: the console script's compiled program lands in the
    user cache folder, and a second process loads it from there instead of compiling."""
    code = ("import jax, prioqp_jax.cli as cli\n"
            "def main():\n"
            "    print(float(jax.jit(lambda x: x * 2.0 + 1.0)(3.0)))\n"
            "    return 0\n"
            "cli.main = main\n"
            "cli.console_main()\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_LOG_COMPILES="1")  # (logs each persistent-cache hit)
    folder = tmp_path / "prioqp_jax" / "jax-compilation"

    def run():
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0 and res.stdout.strip() == "7.0", res.stderr
        hit = "Persistent compilation cache hit for 'jit__lambda'" in res.stderr
        return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}, hit

    first, hit = run()
    assert first, "nothing was written to the cache folder"
    assert not hit, "the first run found a program in an empty cache folder"
    second, hit = run()
    assert hit and second == first  # (read, not compiled and written again)
    for off in ("false", "0", "OFF"):  # (JAX's spellings of off, read by JAX)
        env["JAX_ENABLE_COMPILATION_CACHE"] = off
        env["XDG_CACHE_HOME"] = str(tmp_path / off)
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        assert not (tmp_path / off).exists()
