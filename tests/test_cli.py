"""The ``cmba`` command: JSON output, determinism and one-line errors with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cmba_opt.agents import Team
from cmba_opt.cli import main
from cmba_opt.tasks import get_task

EVAL = ["evaluate", "--task", "Ant-4x2", "--agents", "random", "--attack", "uniform", "--eps", "0.1", "--victims", "0"]


def test_tasks_lists_the_paper_tasks(capsys):
    assert main(["tasks", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["Walker2d-2x3", "HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-4x2"]
    assert rows[3]["target"] == {"13": 0.0, "14": 0.0}


def test_evaluate_json_from_the_console_script_is_deterministic():
    cmd = [
        sys.executable,
        "-m",
        "cmba_opt.cli",
        *EVAL,
        "--episodes",
        "2",
        "--seed",
        "0",
        "--max-steps",
        "100",
        "--json",
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    outs = [subprocess.run(cmd, capture_output=True, text=True, env=env, check=True).stdout for _ in range(2)]
    assert outs[0] == outs[1]
    data = json.loads(outs[0])
    for key in ("mean_return", "std_return", "mean_length", "max_linf", "returns"):
        assert key in data
    assert len(data["returns"]) == 2 and data["max_linf"] <= 0.1


@pytest.mark.parametrize(
    "args, needle",
    [
        (["evaluate", "--task", "Nope-2x3", "--agents", "random"], "unknown task"),
        ([*EVAL, "--eps", "-1"], "eps must be"),
        ([*EVAL, "--norm", "3"], "norm '3'"),
        ([*EVAL, "--victims", "7"], "out of range"),
        ([*EVAL, "--victims", "a,b"], "comma-separated"),
        (["evaluate", "--task", "Ant-4x2", "--attack", "zap", "--agents", "random"], "unknown attack"),
        (["evaluate", "--task", "Ant-4x2", "--bogus"], "unrecognized arguments"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(capsys, args, needle):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cmba: error:") and needle in err


def test_checkpoint_for_another_task_is_refused(tmp_path, capsys):
    Team.random(get_task("HalfCheetah-2x3")).save(tmp_path / "cheetah")
    assert main([*EVAL[:3], "--agents", str(tmp_path / "cheetah"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "HalfCheetah-2x3" in err and "Ant-4x2" in err


def test_no_cli_function_is_over_80_lines():
    """The redesign's rule for ``cli.py``: every command stays a short function (flags from config
    dataclasses, work in the library)."""
    import ast
    from pathlib import Path

    import cmba_opt.cli

    tree = ast.parse(Path(cmba_opt.cli.__file__).read_text())
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, ast.FunctionDef) and n.end_lineno - n.lineno + 1 > 80]  # fmt: skip
    assert not long, long
