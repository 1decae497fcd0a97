"""Scenario files: the format's checks, the shipped files, `prioqp run`, trained networks
plugged back in, the animation, and Monte-Carlo over a file."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from prioqp_jax.cli import main
from prioqp_jax.paper.hexagon import (
    HEXAGON_FILE,
    HEXAGON_GOALS,
    HEXAGON_STACKS,
    HEXAGON_X0,
    HexagonSettings,
)
from prioqp_jax.scenario import (
    ScenarioError,
    build,
    draw_team,
    load_scenario,
    parse_scenario,
    run_scenario,
)
from prioqp_jax.scenario.build import build_batch, num_rows
from prioqp_jax.scenario.spec import tomllib
from prioqp_jax.tasks import hexagon_weights

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "experiments" / "scenarios").glob("*.toml")) + [HEXAGON_FILE]

TRIANGLE = """
name = "triangle"
[robots]
count = 3
positions = [[-1.0, -1.0], [1.0, -1.2], [0.2, 1.3]]
[[tasks]]
name = "triangle"
type = "formation"
shape = "polygon"
side = 1.0
value_function = "analytic"
[[tasks]]
name = "goal"
type = "go-to-goal"
robot = 1
goal = [-2.0, 0.0]
[[schedule]]
t = 0.0
stack = [["triangle"], ["goal"]]
[[schedule]]
t = 6.0
stack = [["goal"]]
[simulation]
dt = 0.1
horizon = 10.0
record_every = 5
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_every_shipped_file_is_valid():
    assert len(SHIPPED) == 4
    for path in SHIPPED:
        spec = load_scenario(path)
        values = draw_team(spec)
        assert values.positions.shape == (spec.robots.count, 2)
        assert len(values.stacks) == len(spec.schedule)


def test_the_hexagon_file_is_the_papers_experiment():
    spec = load_scenario(HEXAGON_FILE)
    np.testing.assert_array_equal(HEXAGON_X0, [[-1.0, -2.0], [0.5, -2.2], [1.8, -0.5],
                                               [1.2, 1.6], [-0.6, 1.9], [-2.0, 0.4]])
    np.testing.assert_array_equal(HEXAGON_GOALS, [[-2.0, -1.0], [0.5, 2.0], [2.5, -0.5]])
    assert HEXAGON_STACKS == ((0.0, ((1, 2, 3), (0,))), (15.0, ((0,), (1, 2, 3))),
                              (30.0, ((0,), (1,), (2, 3))))
    np.testing.assert_array_equal(spec.tasks[0].W, hexagon_weights())
    assert (spec.simulation.dt, spec.simulation.horizon) == (1e-3, 45.0)
    assert (spec.controller.kappa, spec.controller.l) == (10.0, 1e-3)


def test_a_scenario_builds_into_the_library_pieces():
    spec = parse_scenario(tomllib.loads(TRIANGLE))
    with jax.enable_x64(True):
        scen, config = build(spec)
    assert scen.x0.shape == (6,) and len(scen.tasks) == 2
    # phase 2 switches the formation off: its mask is 0 and no K row names it
    np.testing.assert_array_equal(np.asarray(scen.schedule.task_mask), [[1, 1], [0, 1]])
    assert float(np.abs(np.asarray(scen.schedule.upper)[1, :, 0]).sum()) == 0
    assert config.num_steps == 100 and config.record_every == 5
    W = spec.tasks[0].W
    np.testing.assert_allclose(W[W > 0], 1.0)  # a triangle of side 1: every pair at 1


def test_random_draws_follow_the_seed_and_batch_with_one_network_copy():
    spec = load_scenario(ROOT / "experiments" / "scenarios" / "line.toml")
    a, b = draw_team(spec, np.random.default_rng(1)), draw_team(spec, np.random.default_rng(1))
    np.testing.assert_array_equal(a.positions, b.positions)
    c = draw_team(spec, np.random.default_rng(2))
    assert not np.allclose(a.positions, c.positions)
    d = np.linalg.norm(c.positions[:, None] - c.positions[None], axis=-1)
    assert d[~np.eye(10, dtype=bool)].min() >= 0.5  # min_separation
    with jax.enable_x64(True):
        scen, axes, _ = build_batch(spec, [a, c])
    assert scen.x0.shape == (2, 20) and axes.x0 == 0
    assert jax.tree_util.tree_leaves(axes.tasks[0]) == []  # the formation's W: stored once


def test_a_random_stack_covers_its_tasks_with_enough_levels():
    text = TRIANGLE.replace('stack = [["triangle"], ["goal"]]',
                            'stack = {random = ["triangle", "goal"], min_levels = 2}')
    spec = parse_scenario(tomllib.loads(text))
    for s in range(20):
        levels = draw_team(spec, np.random.default_rng(s)).stacks[0]
        assert len(levels) == 2 and sorted(i for lv in levels for i in lv) == [0, 1]
    assert num_rows(spec) == 1


@pytest.mark.parametrize("text, message", [
    (TRIANGLE + "colour = 1\n", "unknown key 'simulation.colour'"),
    ("colour = 1\n" + TRIANGLE, "unknown key 'colour'"),
    (TRIANGLE.replace("count = 3", 'count = "three"'), "key 'robots.count': expected an integer"),
    (TRIANGLE.replace("count = 3", "count = 4"), "key 'robots.positions': expected 4 positions"),
    (TRIANGLE.replace('type = "formation"', 'type = "flocking"'),
     "key 'tasks.triangle.type': expected one of \"formation\", \"go-to-goal\""),
    (TRIANGLE.replace("robot = 1", "robot = 7"),
     "key 'tasks.goal.robot': expected a robot number in 1..3"),
    (TRIANGLE.replace('stack = [["goal"]]', 'stack = [["goal"], ["circle"]]'),
     "key 'schedule[1].stack': expected task names defined in [[tasks]]"),
    (TRIANGLE.replace("horizon = 10.0", "horizon = 5.0"), "the last stack starts at 6.0 s"),
    (TRIANGLE.replace("dt = 0.1", "dt = 0.03"), "key 'simulation.dt': 0.03 must divide"),
    (TRIANGLE.replace('shape = "polygon"', 'shape = "hexagon"'),
     "the hexagon needs 6 robots, got 3"),
    (TRIANGLE.replace("goal = [-2.0, 0.0]", 'goal = "home"'),
     "key 'tasks.goal.goal': expected [x, y]"),
    (TRIANGLE.replace('value_function = "analytic"', 'value_function = "nets/none.msgpack"'),
     "key 'tasks.triangle.value_function': expected \"analytic\", \"learned\" or an existing"),
    (TRIANGLE.replace("t = 6.0", "t = 0.0"), "key 'schedule[1].t': expected a time after"),
    (TRIANGLE.replace("[simulation]", "[controller]\nkappa = -1\n[simulation]"),
     "key 'controller.kappa': expected values in [1e-2, 1e4], got -1"),
    ("robots = [", "not valid TOML"),
    (TRIANGLE.replace('name = "triangle"', 'name = "../escape"', 1), "key 'name': expected a file"),
])
def test_a_bad_file_gets_one_line_naming_the_key_and_exit_2(tmp_path, capsys, monkeypatch,
                                                            text, message):
    from prioqp_jax import scenario

    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert message in str(info.value) and "\n" not in str(info.value)

    def computed(*a, **k):
        raise AssertionError("the computation started")

    monkeypatch.setattr(scenario, "run_scenario", computed)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prioqp: error: ") and message in err and "\n" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_run_writes_the_result_set_and_the_phases_are_the_switch_states(tmp_path):
    path = _write(tmp_path, TRIANGLE)
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--animate",
                 "--fps", "10"]) == 0
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == [
        "triangle.gif", "triangle.json", "triangle_snapshots.png", "triangle_values.png"]
    r = json.loads((out / "triangle.json").read_text())
    assert r["failed_steps"] == 0
    assert [p["t"] for p in r["phases"]] == [6.0, 10.0]
    # phase 1: the formation on top, met; phase 2: the formation off, robot 1 goes to its
    # goal
    assert r["phases"][0]["task_errors"]["triangle"] < 0.05
    assert r["phases"][1]["task_errors"]["goal"] < r["phases"][0]["task_errors"]["goal"]
    assert r["stacks"][1]["names"] == [["goal"]]
    from PIL import Image

    with Image.open(out / "triangle.gif") as gif:
        assert gif.n_frames == len(r["t"])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["line", "handover", "unicycles"])
def test_the_shipped_scenarios_run_at_a_coarse_step(name):
    spec = load_scenario(ROOT / "experiments" / "scenarios" / f"{name}.toml")
    if name != "unicycles":  # the unicycles' formation needs the file's finer step
        spec = spec.with_changes(simulation={"dt": 0.05, "record_every": 2})
    with jax.enable_x64(True):
        r = run_scenario(spec)
    assert r["failed_steps"] == 0
    last = r["phases"][-1]["task_errors"]
    if name == "line":  # phase 2: the line on top and (nearly) formed
        assert last["line"] < 0.15
    if name == "handover":  # the ring, then the two lines: each formed in its phase
        assert r["phases"][0]["task_errors"]["ring"] < 0.1
        assert max(last["line-a"], last["line-b"]) < 0.1
        assert "ring" not in r["stacks"][1]["names"][0]  # handed over: the ring is off
        assert r["phases"][1]["worst_edge_error"] == max(last["line-a"], last["line-b"])
    if name == "unicycles":  # axle centres never closer than the safety radius
        assert r["min_center_distance"] >= 0.3 - 1e-6
        assert last["hexagon"] < 0.1


def test_hexagon_settings_are_the_shipped_file_with_overrides():
    with jax.enable_x64(True):
        spec = HexagonSettings(kappa=5.0, dt=0.1, robot="unicycle").spec()
    assert spec.controller.kappa == 5.0 and spec.simulation.dt == 0.1
    assert spec.robots.model == "unicycle"
    assert {t.value_function for t in spec.tasks} == {"analytic"}


@pytest.mark.slow
def test_a_network_trained_for_a_scenario_drives_it(tmp_path, capsys):
    """`prioqp train formation --scenario` -> `prioqp run --value-functions DIR`; the
    network is refused for another graph."""
    text = TRIANGLE.replace('value_function = "analytic"', 'value_function = "learned"')
    path = _write(tmp_path, text)
    nets = tmp_path / "nets"
    assert main(["train", "formation", "--scenario", str(path), "--epochs", "3",
                 "--batch-size", "256", "--quiet", "--out", str(nets)]) == 0
    header = json.loads((nets / "formation.json").read_text())
    W = np.asarray(header["cost"]["W"])
    assert W.shape == (3, 3) and np.allclose(W[W > 0], 1.0)
    # the shipped hexagon network does not fit a triangle
    assert main(["run", str(path), "--out", str(tmp_path / "a")]) == 2
    assert "trained for 6 robots" in capsys.readouterr().err
    # the network trained for it does, and it drives the run
    assert main(["run", str(path), "--value-functions", str(nets),
                 "--out", str(tmp_path / "b")]) == 0
    r = json.loads((tmp_path / "b" / "triangle.json").read_text())
    assert r["failed_steps"] == 0 and r["settings"]["value_functions"] == str(nets)
    # ... and is refused for the hexagon (another robot count)
    assert main(["hexagon", "--value-functions", str(nets), "--dt", "0.1",
                 "--out", str(tmp_path / "c")]) == 2
    assert "trained for 3 robots" in capsys.readouterr().err


def test_a_checkpoint_path_in_the_file_is_relative_to_the_file(tmp_path):
    from prioqp_jax.learning.learned_tasks import pretrained_path

    (tmp_path / "nets").mkdir()
    target = tmp_path / "nets" / "g.msgpack"
    target.write_bytes(pretrained_path("go-to-goal").read_bytes())
    text = TRIANGLE.replace('robot = 1\ngoal', 'robot = 1\nvalue_function = "nets/g.msgpack"\ngoal')
    spec = load_scenario(_write(tmp_path, text))
    assert spec.tasks[1].value_function == target
    with jax.enable_x64(True):
        scen, _ = build(spec)
    assert "net" in scen.tasks[1].params and scen.tasks[1].params["net"] is not None
    # a go-to-goal network where a formation network belongs is refused
    bad = TRIANGLE.replace('value_function = "analytic"', 'value_function = "nets/g.msgpack"')
    spec = load_scenario(_write(tmp_path, bad, "bad.toml"))
    with pytest.raises(ScenarioError, match="task 'triangle'.*go-to-goal"), \
            jax.enable_x64(True):
        build(spec)


@pytest.mark.slow
def test_montecarlo_over_a_scenario(tmp_path):
    text = TRIANGLE.replace("positions = [[-1.0, -1.0], [1.0, -1.2], [0.2, 1.3]]",
                            "positions = {random = [[-2.0, -2.0], [2.0, 2.0]], "
                            "min_separation = 0.3}")
    text = text.replace("goal = [-2.0, 0.0]", "goal = {random = [[-3.0, -3.0], [3.0, 3.0]]}")
    text = text.replace("[simulation]", "[controller]\nkappa = {random = [1.0, 100.0], "
                                        "log = true}\n[simulation]")
    path = _write(tmp_path, text)
    assert main(["montecarlo", "--scenario", str(path), "--teams", "5", "--chunk", "4",
                 "--no-progress", "--out", str(tmp_path / "mc")]) == 0
    r = json.loads((tmp_path / "mc" / "triangle_montecarlo.json").read_text())
    assert len(r["final_KJ_norm"]) == 5 and r["failed_steps"] == 0
    assert len(set(r["kappa"])) == 5 and all(1.0 <= k <= 100.0 for k in r["kappa"])
    assert (tmp_path / "mc" / "triangle_montecarlo_hist.png").is_file()
    # team n does not depend on the team count or the chunking
    with jax.enable_x64(True):
        from prioqp_jax.paper.montecarlo import run_scenario_montecarlo

        spec = load_scenario(path)
        r2 = run_scenario_montecarlo(spec, 2, chunk=2, progress=False)
    np.testing.assert_allclose(r2["final_KJ_norm"], r["final_KJ_norm"][:2], rtol=1e-9)


def test_montecarlo_scenario_refuses_the_options_the_file_sets(tmp_path, capsys):
    path = _write(tmp_path, TRIANGLE)
    assert main(["montecarlo", "--scenario", str(path), "--dt", "0.01",
                 "--out", str(tmp_path / "mc")]) == 2
    assert "--dt does not go with --scenario" in capsys.readouterr().err


def test_with_changes_is_checked_like_a_file():
    spec = parse_scenario(tomllib.loads(TRIANGLE))
    with pytest.raises(ScenarioError, match="simulation.dt"):
        spec.with_changes(simulation={"dt": 0.03})
    assert spec.with_changes(simulation={"dt": 0.05}).simulation.num_steps == 200


def test_the_readme_example_file_is_valid_and_runs_as_documented(tmp_path):
    text = (ROOT / "README.md").read_text()
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    spec = parse_scenario(tomllib.loads(block))
    assert spec.task_names == ("triangle", "goal")
    assert spec.tasks[1].value_function == "learned"
    with jax.enable_x64(True):
        scen, config = build(spec)
    assert config.num_steps == 100


def test_value_functions_dir_feeds_hexagon_compare_and_montecarlo(tmp_path):
    """`--value-functions DIR` (what `prioqp train all --out DIR` writes) reaches the tasks
    of `hexagon`, `compare` (both build `hexagon_problem`) and `montecarlo` (`hexagon_tasks`)."""
    import shutil

    from prioqp_jax.learning.learned_tasks import pretrained_path
    from prioqp_jax.paper.hexagon import hexagon_problem, hexagon_tasks
    from prioqp_jax.paper.montecarlo import MonteCarloSettings

    for name in ("formation", "go-to-goal"):
        shutil.copy(pretrained_path(name), tmp_path / f"{name}.msgpack")
    with jax.enable_x64(True):
        shipped = hexagon_tasks(value_functions="learned")
        mine = hexagon_tasks(value_functions=str(tmp_path))
        scen, _ = hexagon_problem(HexagonSettings(value_functions=str(tmp_path), dt=0.1))
        MonteCarloSettings(teams=2, value_functions=str(tmp_path))  # accepted
    for a, b in ((shipped, mine), (shipped, scen.tasks)):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    (tmp_path / "formation.msgpack").unlink()
    with pytest.raises(ScenarioError, match="no formation.msgpack"), jax.enable_x64(True):
        hexagon_tasks(value_functions=str(tmp_path))
