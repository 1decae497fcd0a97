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
