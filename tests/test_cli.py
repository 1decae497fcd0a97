"""The `prioqp` console script: help, one-line errors, and the hexagon command's files."""

import json
import subprocess
import sys

import pytest

from prioqp_jax.cli import build_parser, main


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
def test_issue6_options_reject_bad_values_in_one_line(args, capsys):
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
