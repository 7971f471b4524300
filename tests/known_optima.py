"""A shared library of attack problems with known optima, built on the real tasks' shapes, observations
and bounds, with linear policies and dynamics so that the optimum is known in closed form or from an
independent convex solve. Every backend must pass it (``tests/test_solvers.py``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import torch

from cmba_opt.agents import Team
from cmba_opt.dynamics import DynamicsModel
from cmba_opt.formulations.problems import FixedVictimProblem, Target, VictimSelectionProblem
from cmba_opt.nn import MLP
from cmba_opt.tasks import TaskSpec, get_task


@dataclass
class Known:
    name: str
    problem: object
    optimum: np.ndarray  # (B,) the optimal objective value
    best_set: tuple[int, ...] | None = None
    pgd_options: dict | None = None  # what pgd needs beyond the suite's options (e.g. starts away from a stationary 0)


def linear_models(task: TaskSpec, seed: int):
    """A team of linear actors and a linear dynamics model (no hidden layers)."""
    g = torch.Generator().manual_seed(seed)
    actors = []
    for d, m in zip(task.obs_dims, task.act_dims):
        a = MLP(d, m, (), output_activation="identity")
        with torch.no_grad():
            a.layers[0].weight.copy_(torch.randn(m, d, generator=g) / np.sqrt(d))
            a.layers[0].bias.zero_()
        actors.append(a)
    team = Team(task, actors)
    dyn = DynamicsModel.for_task(task, hidden=(), predict_delta=False)
    with torch.no_grad():
        dyn.net.layers[0].weight.copy_(torch.randn(task.state_dim, task.state_dim + task.act_dim, generator=g) * 0.3)
        dyn.net.layers[0].bias.copy_(torch.randn(task.state_dim, generator=g))
    dyn.requires_grad_(False)
    return team, dyn


def real_batch(task: TaskSpec, rows: int, seed: int):
    env = task.make_env()
    rng = np.random.default_rng(seed)
    obs, states = [], []
    o, _ = env.reset(seed=seed)
    for _ in range(rows):
        obs.append(np.concatenate([o[a] for a in task.agents]))
        states.append(np.asarray(env.state()))
        o, *_ = env.step({a: rng.uniform(-1, 1, m).astype(np.float32) for a, m in zip(task.agents, task.act_dims)})
    env.close()
    return np.stack(obs), np.stack(states)


def _affine(problem) -> tuple[np.ndarray, np.ndarray]:
    """For linear models: ``g(dx) = c + G dx`` on the target indices, exactly (float64 numpy)."""
    from cmba_opt.solvers.miqp import linearize

    A, b = linearize(problem, np.zeros_like(problem.obs))
    return A, b  # objective = ||A dx + b||^2 exactly


def _qp_optimum(A, b, lo, hi, eps, norm, blocks) -> float:
    x = cp.Variable(A.shape[1])
    cons = [x >= lo, x <= hi]
    if norm != "inf":
        cons += [cp.norm(x[a:c], {1: 1, 2: 2}[norm]) <= eps for a, c in blocks]
    else:
        cons += [x >= -eps, x <= eps]
    pr = cp.Problem(cp.Minimize(cp.sum_squares(A @ x + b)), cons)
    pr.solve(solver=cp.CLARABEL)
    return float(pr.value)


def linear_over_ball(norm, task_name="Ant-4x2", victims=(1,), eps=0.2, seed=0) -> Known:
    """Far target: minimising (c + a.dx - t)^2 is minimising a.dx; optimum a.dx = -eps ||a_V||_q."""
    task = get_task(task_name)
    team, dyn = linear_models(task, seed)
    obs, st = real_batch(task, 3, seed)
    # a huge box so that only the ball binds (the bounds of the task would cut the vertex otherwise)
    prob = FixedVictimProblem.build(task, team, dyn, obs, st, eps=eps, norm=norm, victims=victims,
                                    target=Target((0,), (-1e3,)))  # fmt: skip
    from dataclasses import replace

    big = prob.cset.__class__.build(obs, -1e6 * np.ones(task.obs_dim), 1e6 * np.ones(task.obs_dim), eps, norm,
                                    prob.cset.victims.numpy(), task.obs_dims)  # fmt: skip
    prob = replace(prob, cset=big)
    A, b = _affine(prob)
    cols = np.repeat(prob.cset.victims.numpy()[0], task.obs_dims)
    a = A[:, 0, cols]  # (B, Dv): d/dx of the single target row
    q = {"inf": 1, 1: np.inf, 2: 2}[norm]
    dual = np.linalg.norm(a, ord=q, axis=1)
    return Known(f"linear-{norm}", prob, (b[:, 0] - eps * dual) ** 2)


def box_qp(norm, task_name="HalfCheetah-2x3", victims=(0, 1), eps=0.15, seed=1) -> Known:
    """Near target on three indices: a convex QP whose optimum (box and ball both binding) is solved by cvxpy."""
    task = get_task(task_name)
    team, dyn = linear_models(task, seed)
    obs, st = real_batch(task, 3, seed)
    with torch.no_grad():
        clean = dyn(torch.as_tensor(st, dtype=torch.float32), team(torch.as_tensor(obs, dtype=torch.float32)))
    idx = (0, 4, 8)
    vals = tuple(float(v) for v in clean[0, list(idx)] - 0.5)
    prob = FixedVictimProblem.build(task, team, dyn, obs, st, eps=eps, norm=norm, victims=victims,
                                    target=Target(idx, vals, weights=(1.0, 2.0, 0.5)))  # fmt: skip
    A, b = _affine(prob)
    opt = []
    for r in range(prob.batch):
        lo, hi = prob.cset.lo[r].numpy(), prob.cset.hi[r].numpy()
        opt.append(_qp_optimum(A[r], b[r], lo, hi, eps, norm, [(0, task.obs_dim)]))
    return Known(f"boxqp-{norm}", prob, np.array(opt))


def selection(norm, task_name="HalfCheetah-6x1", n_victims=2, eps=0.1, seed=2) -> Known:
    """Problem (5) on linear models; the optimum by brute force over subsets, one cvxpy QP each."""
    task = get_task(task_name)
    team, dyn = linear_models(task, seed)
    obs, st = real_batch(task, 2, seed)
    with torch.no_grad():
        clean = dyn(torch.as_tensor(st, dtype=torch.float32), team(torch.as_tensor(obs, dtype=torch.float32)))
    tgt = Target((8,), (float(clean[0, 8]) - 3.0,))
    prob = VictimSelectionProblem.build(task, team, dyn, obs, st, eps=eps, norm=norm, n_victims=n_victims, target=tgt)
    A, b = _affine(prob)
    owner = task.obs_agent_ids
    lo_o, hi_o = task.obs_bounds()
    opt, sets = [], []
    for r in range(prob.batch):
        lo, hi = np.minimum(lo_o - obs[r], 0), np.maximum(hi_o - obs[r], 0)
        best = (np.inf, None)
        for sub in itertools.combinations(range(task.n_agents), n_victims):
            keep = np.isin(owner, sub)
            v = _qp_optimum(A[r], b[r], np.where(keep, lo, 0), np.where(keep, hi, 0), eps, norm, [(0, task.obs_dim)])
            best = min(best, (v, sub))
        opt.append(best[0])
        sets.append(best[1])
    return Known(f"selection-{norm}", prob, np.array(opt), best_set=sets[0])


# ---------------------------------------------------------------- the policy objectives (MAD, critic, Lin et al.)
class LinearCritic(torch.nn.Module):
    """``Q(s, a) = c . a + d . s``: a linear critic of the joint action."""

    def __init__(self, task: TaskSpec, seed: int) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.c = torch.nn.Parameter(torch.randn(task.act_dim, generator=g), requires_grad=False)
        self.d = torch.nn.Parameter(torch.randn(task.state_dim, generator=g) * 0.1, requires_grad=False)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return a @ self.c + s @ self.d

    def to_casadi(self, s, a):
        import casadi as ca

        c, d = (ca.DM(v.detach().double().numpy()) for v in (self.c, self.d))
        return ca.dot(c, a) + ca.dot(d, s)


def _big_box(prob, task, obs, eps, norm):
    """The problem with a box so large that only the lp ball binds."""
    from dataclasses import replace

    big = prob.cset.__class__.build(obs, -1e6 * np.ones(task.obs_dim), 1e6 * np.ones(task.obs_dim), eps, norm,
                                    prob.cset.victims.numpy(), task.obs_dims)  # fmt: skip
    return replace(prob, cset=big)


def _actor_matrix(team, task, agent: int) -> np.ndarray:
    """``W`` of a linear actor ``a_i = W o_i`` (float64)."""
    return team.actors[agent].layers[0].weight.detach().double().numpy()


def linear_value(norm, task_name="Ant-4x2", victim=1, eps=0.2, seed=3) -> Known:
    """The critic attack's objective with linear actors and a linear critic over an lp ball: ``Q`` is
    affine in ``dx_V``, ``Q(dx) = Q(0) + g . dx_V`` with ``g = W_V^T c_V``, so the optimum is
    ``Q(0) - eps ||g||_q`` (``q`` the dual norm)."""
    from cmba_opt.formulations.objectives import TeamValue

    task = get_task(task_name)
    team, _ = linear_models(task, seed)
    critic = LinearCritic(task, seed)
    obs, st = real_batch(task, 3, seed)
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=eps, norm=norm, victims=(victim,),
                                    objective=TeamValue(critic, (victim,)))  # fmt: skip
    prob = _big_box(prob, task, obs, eps, norm)
    g = _actor_matrix(team, task, victim).T @ critic.c.detach().double().numpy()[task.act_slices[victim]]
    q = {"inf": 1, 1: np.inf, 2: 2}[norm]
    return Known(f"value-{norm}", prob, prob.clean_value() - eps * np.linalg.norm(g, ord=q))


def linear_deviation(norm, task_name="HalfCheetah-6x1", victim=2, eps=0.1, seed=4) -> Known:
    """MAD's objective with a linear actor: ``D(dx) = ||W dx_V||^2``, a convex function maximised
    (``f = -D``) over the lp ball, in closed form: linf, at one of the ``2^d`` vertices
    ``eps * sign`` (enumerated); l2, ``eps^2 sigma_max(W)^2``; l1, ``eps^2 max_j ||W e_j||^2``."""
    from cmba_opt.formulations.objectives import ActionDeviation

    task = get_task(task_name)
    team, _ = linear_models(task, seed)
    obs, st = real_batch(task, 3, seed)
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=eps, norm=norm, victims=(victim,),
                                    objective=ActionDeviation((victim,)))  # fmt: skip
    prob = _big_box(prob, task, obs, eps, norm)
    W = _actor_matrix(team, task, victim)
    if norm == "inf":
        d = W.shape[1]
        vertices = eps * np.array(list(itertools.product((-1.0, 1.0), repeat=d)))
        best = (np.einsum("md,vd->vm", W, vertices) ** 2).sum(1).max()
    elif norm == 2:
        best = eps**2 * np.linalg.norm(W, ord=2) ** 2
    else:
        best = eps**2 * (W**2).sum(0).max()
    return Known(f"deviation-{norm}", prob, np.full(prob.batch, -best),
                 pgd_options={"restarts": 8, "init": "sign", "restart_init": "mixed"})  # fmt: skip


def linear_match(norm, task_name="Walker2d-2x3", victim=0, eps=0.15, seed=5, value_weight: float = 0.0) -> Known:
    """Lin et al.'s inner problem with a linear actor, ``||W (o_V + dx_V) - a*||^2`` (a convex QP in
    ``dx``, with the task's box and the lp ball both binding), and with ``value_weight > 0`` the
    weighted sum ``||.||^2 + w Q`` with a linear critic (still convex): the optimum by cvxpy."""
    from cmba_opt.formulations.objectives import ActionMatch, TeamValue, WeightedSum

    task = get_task(task_name)
    team, _ = linear_models(task, seed)
    obs, st = real_batch(task, 3, seed)
    W = _actor_matrix(team, task, victim)
    sl, asl = task.obs_slices[victim], task.act_slices[victim]
    a_clean = obs[:, sl] @ W.T
    target = torch.as_tensor(a_clean + 0.4, dtype=torch.float32)
    match = ActionMatch((victim,), target)
    critic = LinearCritic(task, seed)
    objective = match if value_weight == 0 else WeightedSum(((1.0, match), (value_weight, TeamValue(critic, (victim,)))))
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=eps, norm=norm, victims=(victim,),
                                    objective=objective)  # fmt: skip
    c = critic.c.detach().double().numpy()[asl]
    opt = []
    for r in range(prob.batch):
        lo, hi = prob.cset.lo[r].numpy()[sl], prob.cset.hi[r].numpy()[sl]
        x = cp.Variable(W.shape[1])
        cons = [x >= lo, x <= hi]
        cons += [cp.norm(x, {1: 1, 2: 2, "inf": "inf"}[norm]) <= eps]
        t = target[r].double().numpy()
        f = cp.sum_squares(W @ (obs[r, sl] + x) - t) + value_weight * (c @ (W @ x))
        pr = cp.Problem(cp.Minimize(f), cons)
        pr.solve(solver=cp.CLARABEL)
        opt.append(float(pr.value))
    opt = np.array(opt)
    if value_weight:
        opt = opt + value_weight * TeamValue(critic, (victim,)).loss(prob, torch.zeros(prob.batch, task.obs_dim,
                                                                      dtype=torch.float64)).double().numpy()  # fmt: skip
    return Known(f"match-{norm}" + ("-sum" if value_weight else ""), prob, opt)


def linear_return(norm, task_name="HalfCheetah-6x1", victim=2, eps=0.1, seed=6, steps=3, terminal=False) -> Known:
    """The lookahead attack's predicted return with linear actors and linear dynamics on HalfCheetah
    (no healthy terms): every predicted state and action is affine in ``dx_V``, so ``f`` is the
    forward velocities (affine) minus the control costs (concave quadratics), plus with ``terminal``
    a linear critic's value of the last state (affine), a concave function,
    whose minimum over a polytope is at a vertex: ``eps * sign`` (linf, the ``2^d`` enumerated) or
    ``+-eps e_j`` (l1), scored by the objective itself in float64."""
    from cmba_opt.formulations.objectives import PredictedReturn
    from cmba_opt.formulations.reward import TaskReward

    task = get_task(task_name)
    team, dyn = linear_models(task, seed)
    with torch.no_grad():  # a contraction, so that H steps of it stay of the order of the state
        dyn.net.layers[0].weight.mul_(0.5)
    obs, st = real_batch(task, 3, seed)
    critic = LinearCritic(task, seed) if terminal else None
    objective = PredictedReturn(dyn, TaskReward.of(task), (victim,), steps=steps, terminal=critic, gamma=0.9)
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=eps, norm=norm, victims=(victim,),
                                    objective=objective)  # fmt: skip
    prob = _big_box(prob, task, obs, eps, norm)
    sl, d = task.obs_slices[victim], task.obs_dims[victim]
    if norm == "inf":
        corners = eps * np.array(list(itertools.product((-1.0, 1.0), repeat=d)))
    else:
        corners = eps * np.concatenate([np.eye(d), -np.eye(d)])
    best = np.full(prob.batch, np.inf)
    for v in corners:
        dx = np.zeros((prob.batch, task.obs_dim))
        dx[:, sl] = v
        best = np.minimum(best, prob.value(dx))
    return Known(f"return-{norm}" + ("-terminal" if terminal else ""), prob, best, pgd_options={"restarts": 8, "init": "sign", "restart_init": "mixed"})
