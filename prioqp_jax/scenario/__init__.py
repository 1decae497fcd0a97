"""Your own team from a file: scenario files (TOML), built into the library's pieces and run.

    spec = load_scenario("experiments/scenarios/line.toml")   # checked, or ScenarioError
    result = run_scenario(spec)                               # JSON-ready dict
    figures.animate(result, "line.gif")

    spec     the file format, its checks (one line naming the key) and `ScenarioSpec`
    build    one team's values (`draw_team`: what the file marks random, drawn) ->
             (Scenario, SimConfig) for `prioqp_jax.simulate`
    run      `run_scenario`: the rollout, per-phase outcomes, the result dict
    figures  snapshots, value curves and the GIF animation of a result

This package sits on the library and under the paper's experiments (`prioqp_jax.paper`,
whose hexagon is one scenario file) and the command line (`prioqp run`).
"""

from prioqp_jax.scenario.build import TeamValues, build, draw_team
from prioqp_jax.scenario.run import run_scenario
from prioqp_jax.scenario.spec import ScenarioError, ScenarioSpec, load_scenario, parse_scenario

__all__ = [
    "ScenarioError",
    "ScenarioSpec",
    "TeamValues",
    "build",
    "draw_team",
    "load_scenario",
    "parse_scenario",
    "run_scenario",
]
