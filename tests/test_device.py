"""``--device``: accepted by every command that runs torch; an unavailable device is one line and
exit 2; on the CPU nothing changes. The CUDA checks run where a GPU is present and skip elsewhere.

(That CPU results are bit-identical to the engine before ``--device`` was checked once against the
previous commit, with a fingerprint of evaluations, solves, a fit and a training run: the note of
the change says so. Here the CPU path with ``device="cpu"`` is compared with the default path: one
path, run twice, exact.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.cli import build_parser, main
from cmba_opt.device import resolve_device
from cmba_opt.dynamics import load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.tasks import get_task

TORCH_COMMANDS = ["evaluate", "gap", "sweep", "reproduce", "report", "train-agents", "train-adversary", "collect",
                  "train-dynamics", "dynamics-report"]  # fmt: skip
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_every_torch_command_takes_device():
    sub = next(a for a in build_parser()._actions if a.dest == "command" or getattr(a, "choices", None))
    for name in TORCH_COMMANDS:
        opts = {o for a in sub.choices[name]._actions for o in a.option_strings}
        assert "--device" in opts, name


@pytest.mark.parametrize("dev,match", [("tpu", "not a torch device"), ("cuda:99", "CUDA device")])
def test_unavailable_device_is_one_line(capsys, dev, match):
    if dev.startswith("cuda") and torch.cuda.is_available() and torch.cuda.device_count() > 99:
        pytest.skip("this machine has 100 GPUs")
    rc = main(["evaluate", "--task", "HalfCheetah-2x3", "--episodes", "1", "--max-steps", "2", "--device", dev])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_refused_without_a_gpu():
    with pytest.raises(CmbaError, match="no CUDA device"):
        resolve_device("cuda")


def test_cpu_device_is_the_default_path_bit_for_bit():
    task = get_task("HalfCheetah-2x3")
    res = []
    for dev in (None, "cpu"):
        team = load_agents("zoo", task, device=dev)
        dyn = load_dynamics("zoo", task, device=dev)
        res.append(evaluate(task, team, make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn), episodes=2,
                            seed=0, max_steps=10))  # fmt: skip
    np.testing.assert_array_equal(res[0].returns, res[1].returns)
    np.testing.assert_array_equal(res[0].objective, res[1].objective)


@CUDA
@pytest.mark.parametrize("selection", ["fixed", "greedy", "learned"])
def test_cuda_solve_matches_cpu(selection):
    task = get_task("Ant-4x2")
    obs, st = sample_states(task, load_agents("zoo", task), 16, seed=0, episodes=1)
    out = []
    for dev in ("cpu", "cuda"):
        t, d = load_agents("zoo", task, device=dev), load_dynamics("zoo", task, device=dev)
        if selection == "fixed":
            prob = FixedVictimProblem.build(task, t, d, obs, st, eps=0.05, victims=(0,))
            sol = get_solver("pgd").solve(prob, steps=20)
            out.append(sol.objective)
        else:
            a = make_attack("cmba", task, eps=0.05, team=t, dynamics=d, selection=selection, n_victims=1)
            a.reset(obs.shape[0], np.random.default_rng(0))
            out.append(a.perturb(obs, st, np.random.default_rng(0)).objective)
    np.testing.assert_allclose(out[1], out[0], rtol=1e-3, atol=1e-4)


@CUDA
def test_cuda_evaluation_training_and_fit_run(tmp_path):
    task = get_task("HalfCheetah-2x3")
    team, dyn = load_agents("zoo", task, device="cuda"), load_dynamics("zoo", task, device="cuda")
    for name in ("cmba", "mad", "adversarial-policy"):
        r = evaluate(task, team, make_attack(name, task, eps=0.1, team=team, dynamics=dyn), episodes=2, max_steps=5)
        assert np.all(np.isfinite(r.returns)) and r.summary()["max_budget_violation"] <= 1e-9
    from cmba_opt.dynamics.data import collect, load_transitions
    from cmba_opt.dynamics.fit import FitConfig, fit
    from cmba_opt.training.maddpg import TrainConfig, train

    cfg = TrainConfig(learning_starts=100, eval_every=200, eval_episodes=1, checkpoint_every=200, hidden=(32, 32),
                      critic_hidden=(32, 32))  # fmt: skip
    path = train(task, steps=300, seed=0, out=tmp_path / "a", config=cfg, progress=False, device="cuda")
    assert load_agents(str(path), task).device.type == "cpu"
    data = load_transitions([collect(task, "zoo", 400, 0, tmp_path / "t", progress=False, device="cuda")], task)
    m = fit(task, data, tmp_path / "f", FitConfig(epochs=1, test_size=80, select_samples=100, hidden=(32, 32)),
            progress=False, device="cuda")  # fmt: skip
    assert all(torch.isfinite(p).all() for p in m.parameters())
