"""The task registry against the real MaMuJoCo environments."""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.errors import CmbaError
from cmba_opt.tasks import PAPER_TASKS, get_task


def test_shapes_and_observation_map_match_the_environment(paper_task):
    env = paper_task.make_env()
    try:
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(0)
        for _ in range(5):
            state = np.asarray(env.state())
            assert state.shape == (paper_task.state_dim,)
            assert tuple(env.possible_agents) == paper_task.agents
            for a, d, idx in zip(paper_task.agents, paper_task.obs_dims, paper_task.obs_index):
                assert obs[a].shape == (d,)
                # every local observation is the global state at the recorded indices (Walker2d-v5 clips
                # the velocities of its global state to +-10, the local observations are not clipped)
                sub = state[list(idx)]
                same = (obs[a] == sub) | ((np.abs(sub) == 10.0) & (np.abs(obs[a]) >= 10.0))
                assert same.all()
            acts = {a: rng.uniform(-1, 1, m).astype(np.float32) for a, m in zip(paper_task.agents, paper_task.act_dims)}
            for a, m in zip(paper_task.agents, paper_task.act_dims):
                assert env.action_space(a).shape == (m,)
            obs, *_ = env.step(acts)
    finally:
        env.close()


def test_paper_targets_and_layout():
    assert get_task("Walker2d-2x3").target_indices == (0,)
    assert get_task("HalfCheetah-2x3").target_indices == (8,)
    assert get_task("HalfCheetah-6x1").target_indices == (8,)
    assert get_task("Ant-4x2").target_indices == (13, 14)
    assert get_task("HalfCheetah-6x1").n_agents == 6
    assert get_task("HalfCheetah-6x1").layout["forward_velocity"] == 8
    assert get_task("Ant-4x2").layout["x_velocity"] == 13
    for name in PAPER_TASKS:
        t = get_task(name)
        assert all(v == 0.0 for v in t.target_values)
        # the target indices are observed by every agent (so a perturbation can act on them)
        for idx in t.obs_index:
            assert set(t.target_indices) <= set(idx)


def test_other_configurations_and_obsk():
    hop = get_task("Hopper-3x1")
    assert hop.n_agents == 3 and hop.state_dim == 11
    t0, t2 = get_task("HalfCheetah-2x3", agent_obsk=0), get_task("HalfCheetah-2x3", agent_obsk=2)
    assert t0.obs_dim < get_task("HalfCheetah-2x3").obs_dim <= t2.obs_dim


@pytest.mark.parametrize("name", ["Foo-2x3", "Walker2d-9x9", "walker", ""])
def test_unknown_task_is_a_clear_error(name):
    with pytest.raises(CmbaError, match="task"):
        get_task(name)


def test_bad_victims_and_obsk():
    t = get_task("Ant-4x2")
    with pytest.raises(CmbaError, match="out of range"):
        t.check_victims((4,))
    with pytest.raises(CmbaError, match="out of range"):
        t.check_victims((-1,))
    with pytest.raises(CmbaError, match="agent_obsk"):
        get_task("Ant-4x2", agent_obsk=-1)
    assert t.check_victims((2, 0)) == (0, 2)
    with pytest.raises(CmbaError, match="victim 2 is named twice"):
        t.check_victims((2, 0, 2))


def test_shipped_bounds_cover_random_rollouts(paper_task):
    lo, hi = paper_task.obs_bounds()
    assert lo.shape == hi.shape == (paper_task.obs_dim,)
    assert np.all(lo < hi)
    slo, shi = paper_task.state_bounds()
    from cmba_opt.tasks import collect_state_range

    # a rollout with another seed than the one the bounds came from stays (almost) inside them
    rlo, rhi = collect_state_range(paper_task, steps=300, seed=12345)
    inside = (rlo >= slo) & (rhi <= shi)
    assert inside.mean() > 0.9
