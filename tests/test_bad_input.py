"""The bad-input matrix: every mistake a user can make gets one line ``cmba: error: ...`` naming
what was wrong and what to do, exit status 2, and nothing partial in the results store.

One table for the CLI (run in-process through ``cmba_opt.cli.main``), one for the Python API, and
the cases that need files (corrupted, truncated, foreign or missing checkpoints, a store of a newer
schema) or a broken environment (a NaN in an observation).
"""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from cmba_opt.agents.zoo import ZOO_DIR
from cmba_opt.cli import main
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import SCHEMA_VERSION, ResultStore

EVAL = ["evaluate", "--task", "HalfCheetah-2x3", "--episodes", "1", "--max-steps", "3", "--no-progress", "--json"]
CMBA = [*EVAL, "--attack", "cmba"]

CLI_CASES = [
    ("unknown task", ["evaluate", "--task", "Nope-1x1", "--episodes", "1"], "unknown task 'Nope-1x1'"),
    ("malformed task", ["evaluate", "--task", "HalfCheetah2x3", "--episodes", "1"], "not of the form Scenario-NxM"),
    ("eps negative", [*EVAL, "--eps", "-0.1"], "eps must be a finite number >= 0, got -0.1"),
    ("eps nan", [*EVAL, "--eps", "nan"], "eps must be a finite number >= 0, got nan"),
    ("eps inf", [*EVAL, "--eps", "inf"], "eps must be a finite number >= 0, got inf"),
    ("norm 3", [*EVAL, "--norm", "3"], "norm '3' is not supported: use 1, 2 or inf"),
    ("victim out of range", [*EVAL, "--victims", "5"], "victim index 5 is out of range"),
    ("victim duplicated", [*EVAL, "--victims", "0,0"], "victim 0 is named twice"),
    ("victims empty", [*EVAL, "--victims", ""], "no victim given"),
    ("n-victims > team", [*CMBA, "--selection", "greedy", "--n-victims", "3"], "n_victims must be in 1..2"),
    ("unknown solver", [*CMBA, "--solver", "nope"], "unknown solver 'nope'"),
    ("unknown solver option", [*CMBA, "--solver-options", '{"stepz": 1}'], "solver 'pgd' has no option 'stepz'"),
    ("unknown preset", [*CMBA, "--solver-options", '{"preset": "fast"}'], "unknown solver preset 'fast'"),
    ("bad JSON", [*CMBA, "--solver-options", "{bad json"], "--solver-options is neither a preset"),
    ("multi-start preset for learned selection", [*CMBA, "--selection", "learned", "--solver-options", "reference"],
     "learned selection (Algorithm 3) runs one start"),
    ("unknown flag", [*EVAL, "--bogus", "1"], "unrecognized arguments: --bogus 1"),
    ("unknown attack", [*EVAL, "--attack", "nope"], "unknown attack 'nope'"),
    ("gap: unknown backend preset", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--backends", "pgd:fast"],
     "unknown preset 'fast'"),
    ("gap: preset on casadi", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--backends", "casadi:paper"],
     "only pgd takes a preset"),
    ("gap: unknown objective", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--objective", "return"],
     "--objective 'return' is not one of target, deviation, value, action-match"),
    ("gap: backend without the objective", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--objective",
                                            "value", "--backends", "pgd,miqp"],
     "solver 'miqp' does not take the 'value' objective (it takes: target)"),
    ("attack options on a noise attack", [*EVAL, "--attack", "uniform", "--attack-options", "mad"],
     "attack_options is one of the options of the adversarial-policy, mad, critic, lookahead, strongest attack, not of 'uniform'"),
    ("unknown attack option", [*EVAL, "--attack", "mad", "--attack-options", '{"stepz": 1}'], "mad has no option 'stepz'"),
    ("gap: action match on a chosen victim", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--objective",
                                              "action-match", "--victims", "choose:1"],
     "--objective action-match takes one fixed victim"),
    ("bad attack options JSON", [*EVAL, "--attack", "mad", "--attack-options", "{x"], "--attack-options is neither a preset"),
    ("target on MAD", [*EVAL, "--attack", "mad", "--target", "8=0"], "target is one of the options of the cmba attack"),
    ("a TrainConfig flag of the wrong kind", ["train-agents", "--task", "HalfCheetah-2x3", "--out", "/nonexistent/run",
                                              "--td3", "maybe"], "argument --td3: 'maybe' is not true or false"),
    ("a TrainConfig flag that is not one", ["train-agents", "--task", "HalfCheetah-2x3", "--out", "/nonexistent/run",
                                            "--hiden", "64"], "unrecognized arguments: --hiden 64"),
    ("fit-critic: under a stateful attack", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "lookahead", "--eps",
                                             "0.1", "--out", "/nonexistent/q"], "--under 'lookahead': the value under an"),
    ("fit-critic: eps without under", ["fit-critic", "--task", "HalfCheetah-2x3", "--eps", "0.1", "--out", "/nonexistent/q"],
     "--eps, --victims and --under-options belong to --under"),
    ("fit-critic: under into the zoo", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps", "0.1"],
     "--under needs --out"),
    ("fit-critic: under with no budget", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps", "0",
                                          "--out", "/nonexistent/q"], "--under mad needs --eps > 0"),
    ("fit-critic: under on a victim out of range", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps",
                                                   "0.1", "--victims", "4", "--out", "/nonexistent/q"], "victim index 4"),
    ("gap: a critic conditioned on cells", ["gap", "--task", "HalfCheetah-2x3", "--states", "2", "--objective", "value",
                                            "--critic", "cmba_opt/zoo/HalfCheetah-2x3/critic-mad"],
     "is conditioned on attack cells"),
    ("harden: a critic conditioned on cells", ["harden", "--task", "HalfCheetah-2x3", "--method", "sa", "--eps", "0.1",
                                               "--critic", "cmba_opt/zoo/HalfCheetah-2x3/critic-mad", "--out",
                                               "/nonexistent/h"], "is conditioned on attack cells"),
    ("fit-critic: an eps list that is not one", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps",
                                                 "0.1,x", "--out", "/nonexistent/q"], "is not a comma-separated list"),
    ("fit-critic: more cell copies than cells", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps",
                                                 "0.1,0.2", "--cell-copies", "3", "--out", "/nonexistent/q"],
     "--cell-copies must be between 1 and the number of cells (2)"),
    ("fit-critic: one cell twice", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps", "0.1,0.1",
                                    "--out", "/nonexistent/q"], "a cell is given twice"),
    ("fit-critic: a bad budget among several", ["fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps",
                                                "0.1,0", "--victims", "each", "--out", "/nonexistent/q"],
     "--under mad needs --eps > 0"),
    ("fit-critic: episodes too short to check", ["fit-critic", "--task", "HalfCheetah-2x3", "--max-steps", "200",
                                                 "--out", "/nonexistent/q"], "give at least 460 or leave it out"),
]


def _one_error_line(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, f"exit status {rc} for {argv}"
    assert len(err) == 1 and err[0].startswith("cmba: error: "), err
    assert "cmba: error: cmba" not in err[0] and "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize("name,argv,match", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input_is_one_line_and_exit_2(capsys, name, argv, match):
    assert match in _one_error_line(capsys, argv)


def _api_cases():
    from cmba_opt.attacks import make_attack
    from cmba_opt.formulations.sets import parse_norm
    from cmba_opt.solvers import get_solver
    from cmba_opt.solvers.presets import pgd_options
    from cmba_opt.tasks import get_task

    hc = get_task("HalfCheetah-2x3")
    return [
        ("unknown task", lambda: get_task("Nope-1x1"), "unknown task"),
        ("malformed task", lambda: get_task("HalfCheetah"), "Scenario-NxM"),
        ("eps nan", lambda: make_attack("uniform", hc, eps=float("nan")), "eps must be"),
        ("eps negative", lambda: make_attack("gaussian", hc, eps=-1.0), "eps must be"),
        ("norm 3", lambda: parse_norm(3), "not supported"),
        ("victim out of range", lambda: hc.check_victims((2,)), "out of range"),
        ("victim duplicated", lambda: hc.check_victims((1, 1)), "named twice"),
        ("victims empty", lambda: hc.check_victims(()), "no victim given"),
        ("unknown solver", lambda: get_solver("nope"), "unknown solver"),
        ("unknown preset", lambda: pgd_options("fast"), "unknown solver preset"),
    ]


@pytest.mark.parametrize("i", range(10))
def test_python_api_bad_input_raises_cmba_error(i):
    name, call, match = _api_cases()[i]
    with pytest.raises(CmbaError, match=match):
        call()


@pytest.fixture
def team_copy(tmp_path):
    src = ZOO_DIR / "HalfCheetah-2x3"
    for f in ("agents.safetensors", "agents.json"):
        shutil.copy(src / f, tmp_path / f)
    return tmp_path / "agents"


def test_corrupted_truncated_foreign_and_missing_checkpoints(capsys, tmp_path, team_copy):
    w = team_copy.with_suffix(".safetensors")
    good = w.read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF  # one byte in the weights: still a valid file, a different model
    w.write_bytes(bytes(flipped))
    assert "does not match the SHA-256 in its sidecar" in _one_error_line(capsys, [*EVAL, "--agents", str(team_copy)])
    w.write_bytes(good[:5000])
    line = _one_error_line(capsys, [*EVAL, "--agents", str(team_copy)])
    assert "does not match the SHA-256" in line  # the checksum sees it first
    sidecar = team_copy.with_suffix(".json")
    text = sidecar.read_text()
    sidecar.write_text(text.replace('"weights_sha256"', '"old_sha256"'))  # a sidecar without a checksum
    assert "not a readable safetensors file" in _one_error_line(capsys, [*EVAL, "--agents", str(team_copy)])
    w.write_bytes(good)
    sidecar.write_text(text)
    assert "agent_obsk" in _one_error_line(capsys, [*EVAL, "--obsk", "0", "--agents", str(team_copy)])
    foreign = tmp_path / "ant"
    foreign.mkdir()
    for f in ("agents.safetensors", "agents.json"):
        shutil.copy(ZOO_DIR / "Ant-4x2" / f, foreign / f)
    assert "made for task='Ant-4x2'" in _one_error_line(capsys, [*EVAL, "--agents", str(foreign / "agents")])
    sidecar.unlink()
    assert "no sidecar" in _one_error_line(capsys, [*EVAL, "--agents", str(team_copy)])


def test_every_shipped_file_is_checked_by_its_checksum():
    import json

    from cmba_opt.nn import file_sha256

    sidecars = sorted(ZOO_DIR.glob("*/*.json"))
    assert len(sidecars) >= 12
    for side in sidecars:
        meta = json.loads(side.read_text())
        assert meta["weights_sha256"] == file_sha256(side.with_suffix(".safetensors")), side
        assert "/work/" not in side.read_text(), f"{side} records an absolute path of the machine that made it"


SPEC = """
[sweep]
episodes = 1
max_steps = 5
agents = "random"

[[grid]]
tasks = ["HalfCheetah-2x3"]
attacks = ["uniform"]
eps = [0.1]
"""


def test_sweep_bad_spec_and_newer_store_lose_nothing(capsys, tmp_path):
    db = tmp_path / "r.sqlite"
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    assert main(["sweep", str(spec), "--db", str(db), "--workers", "1", "--no-progress"]) == 0
    capsys.readouterr()
    before = ResultStore(db).rows()
    assert len(before) == 1
    spec.write_text(SPEC.replace("eps = [0.1]", "eps = [0.1]\nepsilons = [0.2]"))
    assert "unknown [[grid]] key 'epsilons'" in _one_error_line(capsys, ["sweep", str(spec), "--db", str(db), "--workers", "1"])
    assert ResultStore(db).rows() == before
    con = sqlite3.connect(db)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.commit()
    con.close()
    spec.write_text(SPEC.replace("eps = [0.1]", "eps = [0.2]"))
    line = _one_error_line(capsys, ["sweep", str(spec), "--db", str(db), "--workers", "1"])
    assert "written by a newer cmba-opt" in line
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] == 1
    con.close()


def _nan_env_at_step_3(monkeypatch, where: str = "observation"):
    """Environments whose observation (NaN) or global state (inf) breaks at their third step."""
    from cmba_opt.tasks import TaskSpec

    real = TaskSpec.make_env

    def broken(self, render_mode=None):
        env = real(self, render_mode)
        step, state, count = env.step, env.state, {"n": 0}

        def bad_step(actions):
            o, r, term, trunc, info = step(actions)
            count["n"] += 1
            if count["n"] == 3 and where == "observation":
                first = next(iter(o))
                o = {**o, first: np.full_like(o[first], np.nan)}
            return o, r, term, trunc, info

        def bad_state():
            s = np.array(state(), dtype=np.float64)
            if count["n"] == 3 and where == "global state":
                s[1] = np.inf
            return s

        env.step, env.state = bad_step, bad_state
        return env

    monkeypatch.setattr(TaskSpec, "make_env", broken)


@pytest.mark.parametrize("where", ["observation", "global state"])
def test_a_non_finite_observation_or_state_names_the_episode_and_step(monkeypatch, where):
    from cmba_opt.agents import Team
    from cmba_opt.attacks import make_attack
    from cmba_opt.evaluation import evaluate
    from cmba_opt.tasks import get_task

    _nan_env_at_step_3(monkeypatch, where)
    task = get_task("HalfCheetah-2x3")
    team = Team.random(task)
    for attack in (make_attack("uniform", task, eps=0.1), None):
        with pytest.raises(CmbaError, match=rf"episode 0 \(env seed \d+\), step 3: the environment returned a non-finite {where}"):
            evaluate(task, team, attack, episodes=1, max_steps=10)


def test_a_sweep_whose_environment_breaks_keeps_no_partial_cell(monkeypatch, capsys, tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    db = tmp_path / "r.sqlite"
    _nan_env_at_step_3(monkeypatch)
    rc = main(["sweep", str(spec), "--db", str(db), "--workers", "1", "--no-progress"])
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("cmba: error: 1 cell(s) failed")
    assert "episode 0 (env seed" in cap.out and "step 3" in cap.out  # the failed cell's reason
    assert ResultStore(db).count() == 0  # nothing partial
