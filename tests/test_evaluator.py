"""The MuJoCo evaluator and the noise baselines on every paper task."""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.agents import Team
from cmba_opt.attacks import make_attack
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import AttackContractError, evaluate, evaluate_many
from cmba_opt.tasks import get_task
from tests.tolerances import EPISODE_RETURN


class RecordingTeam(Team):
    """A team that keeps every observation batch that reaches the policies."""

    def __init__(self, team: Team):
        super().__init__(team.task, list(team.actors), team.meta)
        self.seen: list[np.ndarray] = []

    def act_numpy(self, obs):
        self.seen.append(np.array(obs, copy=True))
        return super().act_numpy(obs)


def test_only_victims_are_perturbed_bitwise(paper_task):
    victim = paper_task.n_agents - 1
    team = RecordingTeam(Team.random(paper_task, seed=0))
    attack = make_attack("gaussian", paper_task, eps=0.3, norm="inf", victims=(victim,))
    res = evaluate(paper_task, team, attack, episodes=2, seed=0, max_steps=40, record=True)
    clean = res.traces["obs"]  # (E, T, D) clean observations
    seen_rows = []
    for t, batch in enumerate(team.seen):
        active = np.flatnonzero(res.lengths > t)
        assert batch.shape[0] == active.size
        seen_rows.append((active, batch))
    for t, (active, batch) in enumerate(seen_rows):
        for j, k in enumerate(active):
            for i, sl in enumerate(paper_task.obs_slices):
                want = clean[k, t, sl].astype(np.float32)
                if i == victim:
                    assert not np.array_equal(batch[j, sl], want)
                else:
                    assert np.array_equal(batch[j, sl], want)  # bitwise the clean observation
    assert np.nanmax(res.agent_norms["linf"][..., :victim]) == 0.0 if victim else True


@pytest.mark.parametrize("norm", ["inf", 1, 2])
def test_projected_baselines_never_exceed_eps(paper_task, norm):
    eps = {"inf": 0.1, 1: 0.5, 2: 0.3}[norm]
    team = Team.random(paper_task, seed=1)
    victims = tuple(range(min(2, paper_task.n_agents)))
    for name in ("uniform", "gaussian"):
        res = evaluate(
            paper_task,
            team,
            make_attack(name, paper_task, eps=eps, norm=norm, victims=victims),
            episodes=2,
            max_steps=30,
        )
        key = {"inf": "linf", 1: "l1", 2: "l2"}[norm]
        assert np.nanmax(res.norms[key]) <= eps * (1 + 1e-9)
        assert np.nanmax(res.budget_violation) <= 1e-9
        assert np.nanmax(res.box_violation) <= 1e-9
        assert np.nanmax(res.norms[key]) > 0.5 * eps  # it did perturb


def test_unprojected_gaussian_reports_its_real_norms():
    task = get_task("HalfCheetah-2x3")
    res = evaluate(
        task, Team.random(task), make_attack("gaussian-raw", task, eps=0.1, victims=(0,)), episodes=2, max_steps=30
    )
    s = res.summary()
    assert s["max_linf"] > 0.1 and s["steps_over_budget"] > 0 and s["max_budget_violation"] > 0
    uni = evaluate(
        task, Team.random(task), make_attack("uniform-raw", task, eps=0.1, victims=(0,)), episodes=2, max_steps=30
    )
    assert uni.summary()["max_linf"] <= 0.1  # U(-eps, eps) is linf-feasible by construction


def test_same_seed_same_result_and_other_seed_differs():
    task = get_task("Walker2d-2x3")
    team = Team.random(task, seed=0)

    def run(seed):
        return evaluate(
            task, team, make_attack("uniform", task, eps=0.2, victims=(1,)), episodes=3, seed=seed, max_steps=60
        )

    a, b, c = run(0), run(0), run(1)
    assert a.summary() == b.summary()
    np.testing.assert_array_equal(a.norms["l2"], b.norms["l2"])
    assert a.summary()["returns"] != c.summary()["returns"]


def test_finished_episodes_are_masked_and_lengths_recorded():
    task = get_task("Walker2d-2x3")  # random walkers fall quickly
    res = evaluate(task, Team.random(task, seed=3), None, episodes=4, seed=0, max_steps=1000, record=True)
    assert np.all(res.lengths < 1000)
    for k, n in enumerate(res.lengths):
        assert np.all(np.isfinite(res.norms["linf"][k, :n])) and np.all(np.isnan(res.norms["linf"][k, n:]))
        assert np.all(np.isfinite(res.traces["state"][k, : n + 1]))
        assert res.traces["reward"][k, :n].sum() == pytest.approx(res.returns[k])


def test_bad_input_errors():
    task = get_task("Ant-4x2")
    team = Team.random(task)
    with pytest.raises(CmbaError, match="eps"):
        make_attack("uniform", task, eps=-0.1, victims=(0,))
    with pytest.raises(CmbaError, match="norm"):
        make_attack("uniform", task, eps=0.1, norm=3, victims=(0,))
    with pytest.raises(CmbaError, match="out of range"):
        make_attack("uniform", task, eps=0.1, victims=(4,))
    with pytest.raises(CmbaError, match="unknown attack"):
        make_attack("fgsm", task, eps=0.1)
    with pytest.raises(CmbaError, match="episodes"):
        evaluate(task, team, None, episodes=0)
    other = get_task("HalfCheetah-2x3")
    with pytest.raises(CmbaError, match="made for"):
        evaluate(other, team, None, episodes=1)


def test_an_attack_that_touches_a_non_victim_is_caught():
    task = get_task("HalfCheetah-2x3")

    class Leaky(type(make_attack("uniform", task, eps=0.1, victims=(0,)))):
        def perturb(self, obs, state, rng, *, episodes=None):
            step = super().perturb(obs, state, rng, episodes=episodes)
            step.dx[:, task.obs_slices[1]] = 0.01
            return step

    with pytest.raises(AttackContractError, match="non-victim"):
        evaluate(task, Team.random(task), Leaky(task, 0.1, (0,)), episodes=1, max_steps=5)


def test_cells_run_together_give_each_cell_its_own_result():
    """evaluate_many: every cell is seeded as if alone, so noise cells match evaluate (up to batch rounding)."""
    task = get_task("HalfCheetah-2x3")
    team = Team.random(task, seed=2)
    specs = [("uniform", 0.1, (0,), 2, 0), ("gaussian", 0.2, (1,), 3, 5), ("none", 0.0, (0,), 1, 0)]
    many = evaluate_many(task, team, [make_attack(a, task, eps=e, victims=v) for a, e, v, _, _ in specs],
                         episodes=[s[3] for s in specs], seeds=[s[4] for s in specs], max_steps=40)  # fmt: skip
    for (a, e, v, n, sd), got in zip(specs, many):
        alone = evaluate(task, team, make_attack(a, task, eps=e, victims=v), episodes=n, seed=sd, max_steps=40)
        # the same seeds and noise, but the team runs on a batch of one cell against a batch of
        # three: two kernels' float32 rounding, which the episode carries along
        assert np.array_equal(alone.lengths, got.lengths)
        np.testing.assert_allclose(alone.returns, got.returns, **EPISODE_RETURN)
        np.testing.assert_allclose(alone.norms["linf"], got.norms["linf"], **EPISODE_RETURN)
    shared = make_attack("uniform", task, eps=0.1)
    with pytest.raises(CmbaError, match="its own attack object"):
        evaluate_many(task, team, [shared, shared], episodes=1, max_steps=5)
    with pytest.raises(CmbaError, match="2 attacks need 2 episode counts"):
        evaluate_many(task, team, [None, None], episodes=[1], max_steps=5)
