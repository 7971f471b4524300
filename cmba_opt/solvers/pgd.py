"""Projected gradient descent in torch: Algorithm 1 (problems (1)/(2) and (5)) and Algorithm 3 ((6)/(7)).

    y_0 = proj_C(init),   y_{k+1} = proj_C(y_k - alpha * D(grad f(y_k))),   k = 0..K-1      (eq. (3))

with ``f(y) = d(f_d(s, pi(o + y)), s_target)`` and ``D`` the update rule:

- ``adam`` (default): Adam's bias-corrected ``m_hat / (sqrt(v_hat) + 1e-12)``, as the authors' code used;
- ``steepest``: the steepest-descent direction of the budget norm: ``sign(g)`` for linf,
  ``g / ||g||_2`` for l2, and for l1 the signed unit vector of the coordinate of largest ``|g|``;
- ``gd``: the plain gradient, the paper's eq. (3) with an absolute rate ``alpha = lr``;
- ``sparse``: under l1, the steepest direction spread over the ``sparse_share`` of the coordinates
  with the largest ``|g|`` (:func:`sparse_steepest`, SLIDE); the ``steepest`` rule otherwise.

Step sizes are relative to the budget, ``alpha = step * eps`` (foolbox convention), except ``gd``
and except when ``step_abs`` is given: then ``alpha = step_abs`` in every row (the authors' code ran
Adam with the absolute rate 0.5, which with linf budgets of 0.025-0.2 jumps between vertices).
``init`` is ``zero``, ``random`` (uniform in the linf ball, projected) or ``sign``
(``eps * sign(noise)``, projected); ``restarts > 1`` adds starts of kind ``restart_init``
(``random``, ``sign`` or ``mixed``: alternating), and ``initial`` of shape ``(S, B, D)`` gives
``S`` starts (other backends' answers, or starts drawn by the caller). ``schedule = "cosine"``
decays the step, ``alpha_k = alpha (1 + cos(pi k / K)) / 2``. ``action_starts = S_a > 0`` adds
``S_a`` starts aimed in the victims' action space (:func:`action_vertices`): the objective depends
on ``dx`` only through the actions ``pi(o + dx)``, so each start pushes the actions as far as the
budget allows along one of ``S_a`` fixed random directions ``u_j`` (the steepest point of the
linearised ``u_j . pi(o + dx)`` over the ball, then ``action_steps`` ascent steps on the actors
alone, which cost a few percent of a model pass). ``coordinate_starts = S_c > 0`` adds the ``S_c``
best of the ``2 k`` one-coordinate points ``proj_C(+-eps e_j)`` of the ``k`` coordinates the set can
move, by their objective values (:func:`coordinate_starts`; one forward pass each, no gradient):
under l1 these are the ball's vertices, where a sparse optimum lives. ``target_actions = S_t > 0``
adds ``S_t`` starts that realise target actions (:func:`target_action_starts`): the objective, as
a function of the joint action, is scored on a grid of ``target_grid`` values per victim action
coordinate, and the ``S_t`` best joint actions of each row are reached as closely as the set allows
by the action match (``match_starts`` starts aimed in action space, ``match_steps`` steps, on the
actors alone). ``screen = k_s`` with ``keep``
runs every start for ``k_s`` steps (0: by its start value) and only the ``keep`` best of each row
after that. A row stops as soon as it cannot move again (a zero gradient that no momentum carries
past), which changes no answer, and after ``patience`` steps without improvement when ``patience
> 0``. The presets (``paper``, ``default``, ``default-l1``, ``default-action``, ``reference``) are in
:mod:`cmba_opt.solvers.presets`.
Every iterate is feasible (the exact projection of :class:`ConstraintSet` after every step),
every iterate's objective is measured, and the best iterate is returned, not the last; ``dx = 0``
is always a candidate, so the answer is never worse than no attack (``prefer_zero``: ``dx = 0`` is
the incumbent every start must beat strictly, so a tie keeps no perturbation; otherwise it replaces
the best iterate only when strictly lower; ``zero_candidate=False``: ``dx = 0`` is no candidate,
the answer is the best of the starts, for a caller choosing among candidates it gave). ``incumbent_margin = m > 0`` makes the first start the
incumbent: another start (or ``dx = 0``) is chosen only when its value is lower by more than ``m``
(an attack that trusts one candidate over the others' scores). Starts may be drawn by the caller from its own
generator (:func:`draw_starts`) and passed as ``initial``. PGD only evaluates the objective and
its gradient in torch, so it takes every objective of :mod:`cmba_opt.formulations.objectives`.

Problem (5) is solved the way the paper's *greedy* variant does: Algorithm 1 on every victim subset
of size ``n_a``, all subsets in one batch, keeping the subset with the lowest objective.

Problem (6)/(7) (Algorithm 3): ``dx`` and the weights ``theta`` of ``W(s; theta)`` (a softmax MLP,
one network per batch row so rows never interact) are updated together; the candidate answer at
every iterate is ``dx`` kept on the top-``n_a`` agents of ``W`` and zero elsewhere (steps 8-9), and
the best candidate by the true objective is returned. ``theta`` can be passed in (``theta=``) and
is returned in ``extra["theta"]``, so an attack can keep it across timesteps.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.agents.team import agent_action, policy, rows_of
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem, LearnedSelectionProblem, VictimSelectionProblem
from cmba_opt.formulations.sets import ConstraintSet, sort_rows
from cmba_opt.solvers.base import ALL_OBJECTIVES, MAX_ITER, Solver
from cmba_opt.solvers.presets import BASE

UPDATES = ("adam", "steepest", "gd", "sparse")
INITS = ("zero", "random", "sign")
RESTART_INITS = ("random", "sign", "mixed", "alternate")
SCHEDULES = ("constant", "cosine")


def initial_point(kind: str, cset: ConstraintSet, gen: torch.Generator) -> torch.Tensor:
    """A feasible start for every row: ``zero``, ``random`` (uniform in the linf ball), ``sign``
    (a vertex ``eps * sign(u)`` of the linf ball), each projected onto the set."""
    R, D = cset.lo.shape
    if kind == "zero":
        y = torch.zeros(R, D, dtype=torch.float64, device=cset.lo.device)
    else:  # drawn on the CPU generator, then moved: the same starts on every device
        u = (torch.rand(R, D, generator=gen, dtype=torch.float64) * 2 - 1).to(cset.lo.device)
        y = (torch.sign(u) if kind == "sign" else u) * cset.eps.unsqueeze(-1)
    return cset.project(y)


def steepest(g: torch.Tensor, norm) -> torch.Tensor:
    """The steepest-descent direction of the budget norm for the gradient ``g`` (unit in that norm):
    ``sign(g)`` for linf, ``g / ||g||_2`` for l2, and for l1 the signed unit vector of the
    coordinate of largest ``|g|``."""
    if norm == "inf":
        return torch.sign(g)
    if norm == 1:
        top = g.abs().argmax(dim=-1, keepdim=True)
        return torch.zeros_like(g).scatter_(-1, top, torch.sign(g.gather(-1, top)))
    return g / torch.linalg.vector_norm(g, dim=-1, keepdim=True).clamp_min(1e-30)


def sparse_steepest(g: torch.Tensor, share: float) -> torch.Tensor:
    """A sparse l1 descent direction (after SLIDE, Tramer and Boneh 2019): the gradient kept on the
    ``k = ceil(share * m)`` coordinates with the largest ``|g_j|`` of the ``m`` nonzero ones of a row,
    0 elsewhere, scaled to unit l1 norm, ``d = g_K / ||g_K||_1``. Proportional to ``g`` on its
    support (not ``sign(g_K) / k``), so that under the l1 projection's soft threshold the largest
    coordinates win and a vertex optimum is reached; ``k = 1`` is :func:`steepest` for l1."""
    a = g.abs()
    m = (a > 0).sum(-1, keepdim=True)
    k = torch.clamp(torch.ceil(float(share) * m), min=1).to(torch.int64)
    asc = sort_rows(a.reshape(-1, a.shape[-1])).reshape(a.shape)
    thr = asc.gather(-1, torch.clamp(a.shape[-1] - k, min=0))  # the k-th largest |g_j|
    kept = torch.where((a >= thr) & (a > 0), g, 0.0)
    return kept / kept.abs().sum(-1, keepdim=True).clamp_min(1e-30)


def action_directions(count: int, act_dim: int, seed: int) -> torch.Tensor:
    """``(count, act_dim)`` fixed random directions ``u_j ~ N(0, I)`` of the joint action space, drawn
    from their own generator (the same for every row and batch, whatever else is drawn)."""
    return torch.randn(count, act_dim, generator=torch.Generator().manual_seed(int(seed)), dtype=torch.float64)


def action_vertices(team, obs: torch.Tensor, cset: ConstraintSet, directions: torch.Tensor,
                    steps: int = 0) -> torch.Tensor:  # fmt: skip
    """Starts aimed in action space, ``(S, R, D)``: for each direction ``u_j`` (``directions``, ``(S, A)``)
    and row, the point of the set ``C`` (``cset``, ``R`` rows) that moves the joint action
    ``pi(o + y)`` (``team`` on ``obs`` ``(R, D)``) furthest along ``u_j`` to first order,

        y_j = proj_C(eps * steepest(J^T u_j)),   J = d pi(o + y) / dy at y = 0,

    then ``steps`` projected ascent steps ``y <- proj_C(y + 0.5 eps steepest(grad_y u_j . pi(o + y)))``
    on the actors alone. Coordinates the set cannot move get no step; a row whose actions do not
    move (saturated actors, ``J = 0``) gets ``y = 0``."""
    R, S = obs.shape[0], directions.shape[0]
    o = obs.to(torch.float32)
    task = team.task
    # only the actors of agents whose observation the set can move: the others' actions are constant
    free_rows = cset.hi > cset.lo
    moving = [i for i, sl in enumerate(task.obs_slices) if bool(free_rows[:, sl].any())]
    if not moving:
        return torch.zeros(S, R, o.shape[1], dtype=torch.float64, device=o.device)
    oslices, aslices = task.obs_slices, task.act_slices
    u = directions.to(device=o.device)
    # every direction's rows in one batch, laid out as direction j * R + row r
    rows = torch.arange(R, device=o.device).repeat(S)
    big = cset.subset(rows)
    free, eps = big.hi > big.lo, big.eps.unsqueeze(-1)
    uu = u.repeat_interleave(R, dim=0)  # (S R, A)
    g = torch.zeros(S * R, o.shape[1], dtype=torch.float64, device=o.device)
    for i in moving:  # g_j = J^T u_j, agent by agent (a_i depends on o_i alone)
        y0 = torch.zeros_like(o[:, oslices[i]], requires_grad=True)
        a = agent_action(team, i, o[:, oslices[i]] + y0)
        m = a.shape[1]
        jac = torch.stack([torch.autograd.grad(a[:, k].sum(), y0, retain_graph=k < m - 1)[0] for k in range(m)], 1)
        g[:, oslices[i]] = torch.einsum("ra,rad->rd", uu[:, aslices[i]], jac.double()[rows])
    g = torch.where(free, g, 0.0)
    y = big.project(eps * steepest(g, cset.norm))
    oo = o[rows]
    for _ in range(int(steps)):
        yt = y.to(torch.float32).requires_grad_(True)
        val = sum((agent_action(team, i, oo[:, oslices[i]] + yt[:, oslices[i]], rows).double() * uu[:, aslices[i]]).sum()
                  for i in moving)  # fmt: skip
        (gy,) = torch.autograd.grad(val, yt)
        y = big.project(y + 0.5 * eps * steepest(torch.where(free, gy.double(), 0.0), cset.norm))
    return y.detach().reshape(S, R, -1)


@torch.no_grad()
def coordinate_starts(loss, cset: ConstraintSet, count: int, chunk: int = 4096) -> torch.Tensor:
    """The ``count`` best one-coordinate points of the set, ``(count, R, D)``: every coordinate ``j``
    that some row of ``cset`` (``R`` rows) can move, both signs, ``y = proj_C(+-eps e_j)``, scored by
    ``loss(y, rows)`` (``(M,)`` values of the points ``y`` ``(M, D)`` on batch rows ``rows``), lowest first.

    Under l1 these are the ``2 k`` vertices of the ball (clipped by the box), the maximisers of a
    linear objective, and where a sparse optimum lives: on Ant-4x2 the reference's answers to problem
    (1) under l1 move 2-4 of the victim's 42 coordinates (docs/solvers.md). With fewer than ``count``
    points the best is repeated."""
    R, D = cset.lo.shape
    dev = cset.lo.device
    cols = torch.nonzero((cset.hi > cset.lo).any(0)).flatten()
    if len(cols) == 0:
        return torch.zeros(count, R, D, dtype=torch.float64, device=dev)
    M = 2 * len(cols)
    signs = torch.tensor([1.0, -1.0], dtype=torch.float64, device=dev).repeat(len(cols))
    which = cols.repeat_interleave(2)
    # points laid out as point m * R + row r
    y = torch.zeros(M * R, D, dtype=torch.float64, device=dev)
    rows = torch.arange(R, device=dev).repeat(M)
    y[torch.arange(M * R, device=dev), which.repeat_interleave(R)] = signs.repeat_interleave(R) * cset.eps[rows]
    big = cset.subset(rows)
    y = big.project(y)
    f = torch.cat([loss(y[a:a + chunk], rows[a:a + chunk]).double() for a in range(0, M * R, chunk)])
    order = f.reshape(M, R).argsort(0)[:count]  # (min(count, M), R)
    if order.shape[0] < count:
        order = torch.cat([order, order[:1].expand(count - order.shape[0], R)])
    return y.reshape(M, R, D)[order, torch.arange(R, device=dev)]


# the most target actions a grid may score per row (``target_grid ** m`` for ``m`` victim action coordinates)
MAX_TARGET_GRID = 4096


def match_options(opts: dict[str, Any]) -> dict[str, Any]:
    """The search that realises a target action (:func:`target_action_starts`): the action match from
    ``dx = 0`` and ``match_starts`` starts aimed in action space, ``match_steps`` cosine-decayed steps
    of 0.5 eps, with the outer search's rule (``steepest`` where it runs Adam or plain gradients)."""
    rule = opts["update"] if opts["update"] in ("steepest", "sparse") else "steepest"
    return {**BASE, "update": rule, "sparse_share": opts["sparse_share"], "step": 0.5, "schedule": "cosine",
            "steps": int(opts["match_steps"]), "action_starts": int(opts["match_starts"]),
            "action_steps": int(opts["action_steps"]) or 4, "seed": opts["seed"]}  # fmt: skip


def target_action_starts(problem: AttackProblem, cset: ConstraintSet, opts: dict[str, Any]) -> torch.Tensor:
    """Starts that realise the best target actions, ``(k, R, D)`` with ``k = target_actions``:

    1. the victims' action coordinates (``m`` of them: the action columns of every agent ``cset``
       moves) take every point of a grid of ``G = target_grid`` values per coordinate over the
       actors' range ``[-1, 1]``, the other agents' actions their clean values, and each of the
       ``G^m`` joint actions is scored by the objective as a function of the joint action,
       ``F(a)`` with ``f(dx) = F(pi(o + dx))`` (:meth:`~cmba_opt.formulations.objectives.Objective.of_actions`:
       one model pass per point, no gradient, no actor);
    2. the ``k`` best ``a*`` of each row are realised by the action match
       ``min_{dx in C} ||pi_V(o + dx) - a*_V||^2`` (Lin et al.'s inner problem, a second pgd solve on the
       actors alone, :func:`match_options`), all targets in one batch.

    The answers are feasible points of ``C``; the outer search scores and descends from them. This is
    stage 1 and 2 of a target-action attack (issue 28) as starts of one problem: the grid sees the
    whole reachable action box, where the starts aimed in action space only see its edge along
    random directions (on Ant-4x2 under l1 the reference's answers sit at corners of the victim's
    action box that no other start reached, docs/solvers.md)."""
    from cmba_opt.formulations.objectives import ActionMatch
    from cmba_opt.formulations.problems import FixedVictimProblem

    task, objective = problem.task, problem.objective  # _solve refused an objective that does not read actions
    R, k, G = cset.lo.shape[0], int(opts["target_actions"]), int(opts["target_grid"])
    dev = cset.lo.device
    agents = [i for i in range(task.n_agents) if bool(cset.victims[:, i].any())]
    cols = [c for i in agents for c in range(task.act_slices[i].start, task.act_slices[i].stop)]
    m = len(cols)
    if G**m > MAX_TARGET_GRID:
        raise CmbaError(f"target_grid {G} over the victims' {m} action coordinates is {G**m} target actions per row, "
                        f"more than {MAX_TARGET_GRID}: lower target_grid or target fewer victims")  # fmt: skip
    rows = torch.arange(R, device=dev)
    with torch.no_grad():
        clean = policy(problem.team, problem.obs32[rows], rows)  # (R, A)
        axis = torch.linspace(-1.0, 1.0, G, device=dev)
        grid = torch.cartesian_prod(*[axis] * m).reshape(-1, m)  # (M, m)
        M = grid.shape[0]
        a = clean.repeat(M, 1)
        # a row's agents outside its own victim set keep their clean actions
        own = cset.victims[:, [i for i in agents for _ in range(task.act_dims[i])]].repeat(M, 1)  # (M R, m)
        a[:, cols] = torch.where(own, grid.repeat_interleave(R, dim=0), a[:, cols])
        flat = rows.repeat(M)
        chunk = 8192
        f = torch.cat([objective.of_actions(problem, a[j:j + chunk], flat[j:j + chunk]).double()
                       for j in range(0, M * R, chunk)]).reshape(M, R)  # fmt: skip
        best = f.argsort(0)[: min(k, M)]  # (k', R)
    if best.shape[0] < k:
        best = torch.cat([best, best[:1].expand(k - best.shape[0], R)])
    target = a.reshape(M, R, -1)[best, rows][..., cols]  # (k, R, m)
    pick = rows.repeat(k)
    match = FixedVictimProblem(task, rows_of(problem.team, pick.cpu().numpy()), problem.obs[pick.cpu().numpy()], problem.state[pick.cpu().numpy()],
                               cset.subset(pick), ActionMatch(tuple(agents), target.reshape(k * R, m).to(torch.float32)))  # fmt: skip
    dx = PGDSolver().solve(match, **match_options(opts)).dx
    return torch.as_tensor(dx, dtype=torch.float64, device=dev).reshape(k, R, -1)


def restart_kind(restart_init: str, j: int) -> str:
    """The start kind of the ``j``-th extra start (``j >= 1``): ``mixed`` alternates vertices and
    uniform points from a vertex at ``j = 1``, ``alternate`` from a uniform point at ``j = 1`` (so
    the starts ``j = 0, 2, 4, ...`` are vertices when ``init = "sign"``)."""
    if restart_init == "mixed":
        return "sign" if j % 2 else "random"
    if restart_init == "alternate":
        return "random" if j % 2 else "sign"
    return restart_init


def start_kinds(options: dict[str, Any], starts: int | None = None) -> list[str]:
    """The kinds of the drawn starts of the ``pgd`` options ``options``: ``init``, then
    ``restart_kind(restart_init, j)`` for ``j = 1 .. restarts - 1`` (``starts`` overrides ``restarts``)."""
    S = int(options["restarts"]) if starts is None else int(starts)
    return [options["init"]] + [restart_kind(options["restart_init"], j) for j in range(1, S)]


def draw_starts(options: dict[str, Any], batch: int, dim: int, eps: float, rng: np.random.Generator,
                starts: int | None = None, zero_draws: bool = True) -> np.ndarray | None:  # fmt: skip
    """The drawn starts ``(S, B, D)`` of the ``pgd`` options ``options`` (:func:`start_kinds`), from an
    attack's generator ``rng`` instead of the solver's seed, so that a row's starts do not depend on
    which other rows share its batch: start ``j`` is ``eps * sign(u_j)`` (``sign``), ``eps * u_j``
    (``random``) or ``0`` (``zero``), ``u_j`` uniform on ``[-1, 1]^(B x D)``, drawn in order, one
    ``B x D`` draw per start (a ``zero`` start's draw is discarded; with ``zero_draws=False`` a
    ``zero`` start draws nothing, cMBA's stream). None when every start is ``zero`` (then nothing
    is drawn)."""
    kinds = start_kinds(options, starts)
    if all(k == "zero" for k in kinds):
        return None
    out = np.zeros((len(kinds), batch, dim))
    for j, kind in enumerate(kinds):
        if kind == "zero" and not zero_draws:
            continue
        u = rng.uniform(-1.0, 1.0, size=(batch, dim))
        if kind != "zero":
            out[j] = (np.sign(u) if kind == "sign" else u) * eps
    return out


def check_options(opts: dict[str, Any], who: str = "pgd") -> None:
    """Refuse ``pgd`` option values that cannot run, in one line naming ``who`` (the solver or the
    attack whose options they are): checked when an attack is built, and again by every solve."""
    for key, allowed in (("update", UPDATES), ("init", INITS), ("restart_init", RESTART_INITS),
                         ("schedule", SCHEDULES)):  # fmt: skip
        if opts[key] not in allowed:
            raise CmbaError(f"{who} option {key}={opts[key]!r} is not one of {allowed}")
    K, restarts, patience = int(opts["steps"]), int(opts["restarts"]), int(opts["patience"])
    n_action, action_steps = int(opts["action_starts"]), int(opts["action_steps"])
    n_coord = int(opts["coordinate_starts"])
    n_target, grid = int(opts["target_actions"]), int(opts["target_grid"])
    if n_target < 0 or grid < 2 or int(opts["match_steps"]) < 1 or int(opts["match_starts"]) < 0:
        raise CmbaError(f"{who} needs target_actions >= 0, target_grid >= 2, match_steps >= 1 and match_starts >= 0, "
                        f"got target_actions={n_target}, target_grid={grid}, match_steps={opts['match_steps']}, "
                        f"match_starts={opts['match_starts']}")  # fmt: skip
    if (K < 0 or restarts < 1 or patience < 0 or n_action < 0 or action_steps < 0 or n_coord < 0
            or not float(opts["step"]) > 0):  # fmt: skip
        raise CmbaError(f"{who} needs steps >= 0, restarts >= 1, step > 0, patience >= 0, action_starts >= 0, "
                        f"action_steps >= 0 and coordinate_starts >= 0, got steps={K}, restarts={restarts}, "
                        f"step={opts['step']}, patience={patience}, action_starts={n_action}, "
                        f"action_steps={action_steps}, coordinate_starts={n_coord}")  # fmt: skip
    screen = opts["screen"]
    if screen is not None and not 0 <= int(screen):
        raise CmbaError(f"{who} option screen must be None (no screening) or >= 0, got {screen!r}")
    if int(opts["keep"]) < 1:
        raise CmbaError(f"{who} option keep must be >= 1, got {opts['keep']}")
    if not 0 < float(opts["sparse_share"]) <= 1:
        raise CmbaError(f"{who} option sparse_share must be in (0, 1], got {opts['sparse_share']!r}")
    if not opts["zero_candidate"] and opts["prefer_zero"]:
        raise CmbaError(f"{who} options prefer_zero and zero_candidate=False contradict: dx = 0 is either kept on ties or no candidate")
    if not math.isfinite(float(opts["incumbent_margin"])) or float(opts["incumbent_margin"]) < 0:
        raise CmbaError(f"{who} option incumbent_margin must be finite and >= 0, got {opts['incumbent_margin']!r}")
    if opts["step_abs"] is not None and not float(opts["step_abs"]) > 0:
        raise CmbaError(f"{who} option step_abs must be > 0, got {opts['step_abs']!r}")


def step_scale(schedule: str, k: int, K: int) -> float:
    """``alpha_k / alpha``: 1 (``constant``) or ``(1 + cos(pi k / K)) / 2`` (``cosine``: from 1 at the
    first step to 0 at the last)."""
    if schedule == "cosine" and K > 0:
        return 0.5 * (1.0 + math.cos(math.pi * k / K))
    return 1.0


def screen_starts(best_f: torch.Tensor, B: int, keep: int) -> torch.Tensor:
    """A ``(S * B,)`` bool mask of the ``keep`` starts with the lowest ``best_f`` of each problem row
    (rows laid out as ``start * B + row``)."""
    f = best_f.reshape(-1, B)
    k = min(int(keep), f.shape[0])
    top = f.topk(k, dim=0, largest=False).indices  # (k, B)
    mask = torch.zeros_like(f, dtype=torch.bool)
    mask.scatter_(0, top, True)
    return mask.reshape(-1)


class Direction:
    """The update rule ``D(g)`` with its state (Adam moments), per row (see module docstring)."""

    def __init__(self, rule: str, norm, shape, betas=(0.9, 0.999), device: torch.device | None = None,
                 share: float = 0.1) -> None:  # fmt: skip
        self.rule, self.norm, self.b1, self.b2, self.share = rule, norm, *betas, share
        self.m = torch.zeros(shape, dtype=torch.float64, device=device)
        self.v = torch.zeros(shape, dtype=torch.float64, device=device)
        self.k = 0

    def stalled(self, g: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``(R,)``: the rows that never move again, whatever the later gradients at the same point:
        a zero gradient under ``steepest`` / ``gd``; under Adam, a zero gradient at every step so far
        (its moments are 0, and at the same point the gradient stays 0)."""
        if self.rule != "adam":
            return ~(g != 0).any(-1)
        m = self.m if rows is None else self.m[rows]
        return ~(m != 0).any(-1)

    def __call__(self, g: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``D(g)`` for the rows ``rows`` of the state (all rows when None)."""
        if self.rule == "gd":
            return g
        if self.rule == "steepest":
            return steepest(g, self.norm)
        if self.rule == "sparse":
            return sparse_steepest(g, self.share) if self.norm == 1 else steepest(g, self.norm)
        self.k += 1
        m_old, v_old = (self.m, self.v) if rows is None else (self.m[rows], self.v[rows])
        m = self.b1 * m_old + (1 - self.b1) * g
        v = self.b2 * v_old + (1 - self.b2) * g * g
        if rows is None:
            self.m, self.v = m, v
        else:
            self.m[rows], self.v[rows] = m, v
        m_hat = m / (1 - self.b1**self.k)
        v_hat = v / (1 - self.b2**self.k)
        return m_hat / (v_hat.sqrt() + 1e-12)


def descend(objective, cset: ConstraintSet, y: torch.Tensor, K: int, alpha, direction: Direction, *,
            best: torch.Tensor | None = None, best_f: torch.Tensor | None = None,
            trace: list | None = None, schedule: str = "constant", patience: int = 0,
            iterations: torch.Tensor | None = None,
            halving: tuple[int, int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """``K`` projected steps ``y_{k+1} = proj_C(y_k - alpha_k * D(grad f(y_k)))`` from the feasible ``y``.

    ``objective(y_rows, rows)`` maps float64 iterates of the rows ``rows`` of ``y`` (``None``: all
    rows) to their values (it casts as its model needs; the gradient flows through the cast).
    ``alpha_k = alpha * step_scale(schedule, k, K)``. Coordinates the set cannot move get no step.
    Every iterate's value is measured and the best iterate per row is returned with its value;
    ``best`` / ``best_f`` seed the incumbent (e.g. ``dx = 0``). ``trace``, a list, receives every
    iterate.

    A row stops early (its later iterates are not computed) when it cannot move again
    (:meth:`Direction.stalled`: a zero gradient that no momentum carries past), which changes no
    answer; and, with ``patience > 0``, once its best value has not improved for
    ``patience`` consecutive steps (not when ``trace`` is given). ``iterations``, a ``(R,)`` int tensor, receives each row's
    number of gradient steps.

    ``halving = (k_s, keep, B)`` screens the starts: the rows are ``S`` blocks of ``B`` (row
    ``j * B + b`` is start ``j`` of problem row ``b``); after ``k_s`` steps (``k_s = 0``: by the
    start values, before any gradient) only the ``keep`` starts with the lowest best value of each
    problem row go on (successive halving, one round); the screening step evaluates every start's
    value without a gradient and only the survivors' gradients (a screened-out start's would be
    thrown away: 13% of the ``default`` preset's model passes on Ant-4x2).
    """
    R, dev = y.shape[0], y.device
    free = cset.hi > cset.lo  # coordinates that can move (victims, box not degenerate)
    if best is None or best_f is None:
        best, best_f = y.clone(), torch.full((R,), math.inf, dtype=torch.float64, device=dev)
    alpha_rows = alpha if torch.is_tensor(alpha) else None
    stall = torch.zeros(R, dtype=torch.int64, device=dev)
    y = y.detach().clone()
    active: torch.Tensor | None = None  # None: every row is still running
    for k in range(K + 1):
        if trace is not None:
            trace.append(y.clone())
        ya = y if active is None else y[active]
        screen_now = halving is not None and k == halving[0]
        if screen_now:  # the screened-out starts need no gradient: values first, survivors' gradients after
            with torch.no_grad():
                f = objective(ya.detach(), active)
        else:
            yk = ya.detach().requires_grad_(k < K)
            f = objective(yk, active)
        fd = f.detach().double()
        cur = best_f if active is None else best_f[active]
        better = fd < cur
        idx = torch.nonzero(better).squeeze(-1) if active is None else active[better]
        best_f[idx] = fd[better]
        best[idx] = ya.detach()[better]
        if k == K:
            break
        if screen_now:  # only the best starts go on, and only they get a gradient at this step
            rows = torch.arange(R, device=dev) if active is None else active
            pos = screen_starts(best_f, halving[2], halving[1])[rows]
            active, ya, better = rows[pos], ya[pos], better[pos]
            if active.numel() == 0:
                break
            yk = ya.detach().requires_grad_(True)
            f = objective(yk, active)
        (g,) = torch.autograd.grad(f.sum(), yk)
        g = torch.where(free if active is None else free[active], g.double(), 0.0)
        a = alpha if alpha_rows is None else (alpha_rows if active is None else alpha_rows[active])
        sub = cset if active is None else cset.subset(active)
        step = step_scale(schedule, k, K) * a * direction(g, active)
        y_new = sub.project(ya.detach() - step)
        rows = torch.arange(R, device=dev) if active is None else active
        y[rows] = y_new
        if iterations is not None:
            iterations[rows] += 1
        keep = torch.ones(rows.numel(), dtype=torch.bool, device=dev)
        if trace is not None:  # a trace records every iterate of every row: no early stop
            continue
        keep &= ~direction.stalled(g, rows if active is not None else None)
        if patience > 0:
            stall[rows] = torch.where(better, 0, stall[rows] + 1)
            keep &= stall[rows] < patience
        if not bool(keep.all()):
            active = rows[keep]
            if active.numel() == 0:
                break
    return best, best_f


class _RowMLP(torch.nn.Module):
    """``R`` independent softmax MLPs ``W_r(s)`` evaluated with batched matmuls (one per batch row)."""

    def __init__(self, rows: int, in_dim: int, out_dim: int, hidden, gen: torch.Generator) -> None:
        super().__init__()
        dims = (in_dim, *hidden, out_dim)
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(a)  # torch.nn.Linear's default init
            self.weights.append(torch.nn.Parameter((torch.rand(rows, a, b, generator=gen) * 2 - 1) * bound))
            self.biases.append(torch.nn.Parameter((torch.rand(rows, 1, b, generator=gen) * 2 - 1) * bound))

        # plain references for forward (ParameterList indexing costs ~6% of a learned solve);
        # load_state_dict copies into these same tensors, so they stay current
        self._layers = list(zip(self.weights, self.biases))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        h = s.unsqueeze(1)
        last = len(self._layers) - 1
        for k, (w, b) in enumerate(self._layers):
            h = torch.baddbmm(b, h, w)
            if k < last:
                h = torch.relu(h)
        return torch.softmax(h.squeeze(1), dim=-1)


def init_theta(rows: int, state_dim: int, n_agents: int, hidden=(200, 200), seed: int = 0) -> dict[str, torch.Tensor]:
    """Fresh weights ``theta`` of ``rows`` victim-weight networks ``W(s; theta)`` (Algorithm 3)."""
    net = _RowMLP(rows, state_dim, n_agents, hidden, torch.Generator().manual_seed(seed))
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


class PGDSolver(Solver):
    """See module docstring."""

    name: ClassVar[str] = "pgd"
    problems: ClassVar[frozenset[str]] = frozenset({"fixed", "selection", "learned"})
    objectives: ClassVar[frozenset[str]] = ALL_OBJECTIVES  # it only evaluates the objective and its gradient
    multi_step: ClassVar[bool] = True  # the objective is a torch function; its horizon is autograd's business
    options: ClassVar[dict[str, Any]] = BASE  # the neutral options; presets (paper, default, reference) in presets.py
    multi_start: ClassVar[bool] = True  # ``initial`` may hold several starts, (S, B, D)

    def _solve(self, problem: AttackProblem, initial, opts) -> dict[str, Any]:
        check_options(opts)
        K, restarts, patience = int(opts["steps"]), int(opts["restarts"]), int(opts["patience"])
        if int(opts["target_actions"]) and not problem.objective.reads_actions:
            raise CmbaError(f"target_actions needs an objective of this step's joint action alone, and the "
                            f"{problem.objective.name} objective is not one: leave target_actions at 0")  # fmt: skip
        if int(opts["target_actions"]) and getattr(problem.team, "recurrent", False) and problem.objective.reads_later_actions:
            raise CmbaError(f"target_actions needs an objective of this step's joint action alone; the "
                            f"{problem.objective.name} objective runs this recurrent team on later steps, whose memory "
                            "moves with dx: leave target_actions at 0")  # fmt: skip
        if K and not getattr(problem.objective, "differentiable", True):
            raise CmbaError(f"the {problem.objective.name} objective has no gradient: pgd can only score its starts "
                            "(steps=0)")  # fmt: skip
        n_action, action_steps = int(opts["action_starts"]), int(opts["action_steps"])
        n_coord, n_target = int(opts["coordinate_starts"]), int(opts["target_actions"])
        gen = torch.Generator().manual_seed(int(opts["seed"]))
        if isinstance(problem, LearnedSelectionProblem):
            if restarts != 1 or (initial is not None and initial.ndim == 3 and initial.shape[0] != 1):
                raise CmbaError("pgd on the learned-selection problem (7) takes no restarts (theta carries the state)")
            if initial is not None and initial.ndim == 3:
                initial = initial[0]
            if n_action or n_coord or n_target:
                raise CmbaError("pgd on the learned-selection problem (7) takes no action, coordinate or target-action starts "
                                "(one start, theta carries the state)")  # fmt: skip
            return self._learned(problem, initial, opts, gen)
        B, n, dev = problem.batch, problem.task.n_agents, problem.cset.lo.device
        given = [] if initial is None else list(initial if initial.ndim == 3 else initial[None])
        drawn = max(restarts, len(given))  # the given starts first, then drawn ones up to `restarts`
        # then the action-space starts, the coordinate starts, the target-action starts
        restarts = drawn + n_action + n_coord + n_target
        if isinstance(problem, VictimSelectionProblem):
            subsets = problem.subsets()
        else:
            subsets = [None]
        # rows: (subset c, restart r, batch row b) -> flat index ((c * restarts) + r) * B + b
        C = len(subsets)
        rows = torch.arange(B, device=dev).repeat(C * restarts)
        masks = []
        for sub in subsets:
            if sub is None:
                m = problem.cset.victims.cpu().numpy()
            else:
                m = np.zeros((B, n), dtype=bool)
                m[:, list(sub)] = True
            masks.extend([m] * restarts)
        mask = np.concatenate(masks, 0)
        cset = problem.cset.restrict(mask, rows)
        y0 = torch.zeros(C * restarts * B, problem.task.obs_dim, dtype=torch.float64, device=dev)
        if n_action:
            dirs = action_directions(n_action, problem.task.act_dim, opts["seed"])
            obs = torch.as_tensor(problem.obs, dtype=torch.float32, device=dev)
        for j in range(C * restarts):
            block = torch.arange(j * B, (j + 1) * B, device=dev)
            sub = cset.subset(block)
            r = j % restarts
            if r < len(given):
                y0[block] = sub.project(torch.as_tensor(given[r], device=dev))
            elif r < drawn:
                y0[block] = initial_point(opts["init"] if r == 0 else restart_kind(opts["restart_init"], r), sub, gen)
            elif r == drawn and n_action:  # one subset's action starts, all directions at once
                ya = action_vertices(problem.team, obs, sub, dirs, action_steps)
                for i in range(n_action):
                    y0[block + i * B] = ya[i]
            elif r == drawn + n_action and n_coord:  # one subset's coordinate starts
                yc = coordinate_starts(problem.loss, sub, n_coord)
                for i in range(n_coord):
                    y0[block + i * B] = yc[i]
            elif r == drawn + n_action + n_coord and n_target:  # one subset's target-action starts
                yt = target_action_starts(problem, sub, opts)
                for i in range(n_target):
                    y0[block + i * B] = yt[i]
        direction = Direction(opts["update"], cset.norm, y0.shape, device=dev, share=float(opts["sparse_share"]))
        steps_done = torch.zeros(C * restarts * B, dtype=torch.int64, device=dev)
        screen, keep = opts["screen"], int(opts["keep"])
        halving = (int(screen), keep, B) if screen is not None and int(screen) < K and keep < C * restarts else None
        # dx = 0 is always feasible: never return a point worse than no attack (random or sign starts can be);
        # ``zero_candidate=False``: the answer is one of the starts' (a choice among given candidates)
        f_zero = torch.as_tensor(problem.clean_value(), dtype=torch.float64, device=dev)[rows]
        if not opts["zero_candidate"]:
            f_zero = torch.full_like(f_zero, math.inf)
        seed = {"best": torch.zeros_like(y0), "best_f": f_zero.clone()} if opts["prefer_zero"] else {}
        best, best_f = descend(lambda y, idx: problem.loss(y, rows if idx is None else rows[idx]),
                               cset, y0, K, self._alpha(opts, cset), direction, schedule=opts["schedule"],
                               patience=patience, iterations=steps_done, halving=halving, **seed)  # fmt: skip
        margin = float(opts["incumbent_margin"])
        if margin:  # start 0 is kept unless another start (or dx = 0) is lower by more than the margin
            g = (best_f + margin).reshape(C, restarts, B)
            g[:, 0] -= margin
            g = g.reshape(C * restarts, B)
            margin_pick, zero_wins = g.argmin(0), f_zero[:B] + margin < g.amin(0)
            kept = best.reshape(C * restarts, B, -1)[margin_pick, torch.arange(B, device=dev)]
            kept = torch.where(zero_wins[:, None], torch.zeros_like(kept), kept)
        worse = f_zero < best_f
        best[worse], best_f[worse] = 0.0, f_zero[worse]
        # choose, per batch row, the best over subsets and restarts
        f = best_f.reshape(C * restarts, B)
        pick = margin_pick if margin else f.argmin(0)
        dx = kept if margin else best.reshape(C * restarts, B, -1)[pick, torch.arange(B, device=dev)]
        victims = mask.reshape(C * restarts, B, n)[pick.cpu().numpy(), np.arange(B)]
        extra = {"gradient_steps": steps_done.reshape(C * restarts, B).sum(0).cpu().numpy(),  # over all starts
                 "start_objective": f.T.cpu().numpy(),  # (B, C * restarts): each start's best, dx = 0 included
                 "start_dx": best.reshape(C * restarts, B, -1).cpu().numpy()}  # (C * restarts, B, D): those points  # fmt: skip
        if C > 1:
            extra["subset_objective"] = f.reshape(C, restarts, B).amin(1).T.cpu().numpy()  # (B, C)
            extra["subsets"] = subsets
        return {
            "dx": dx.cpu().numpy(),
            "status": np.full(B, MAX_ITER, dtype=object),
            "iterations": np.full(B, K),
            "victims": victims,
            "extra": extra,
        }

    @staticmethod
    def _alpha(opts, cset: ConstraintSet) -> float | torch.Tensor:
        if opts["update"] == "gd":
            return float(opts["lr"])
        if opts["step_abs"] is not None:
            return float(opts["step_abs"])
        return (opts["step"] * cset.eps).reshape(-1, 1)

    def _learned(self, problem: LearnedSelectionProblem, initial, opts, gen) -> dict[str, Any]:
        B, n, K = problem.batch, problem.task.n_agents, int(opts["steps"])
        cset = problem.cset
        dev = cset.lo.device
        W = _RowMLP(B, problem.task.state_dim, n, problem.w_hidden, gen).to(dev)  # drawn on the CPU, then moved
        if opts["theta"] is not None:
            W.load_state_dict(opts["theta"])
        # the fused kernel: one pass over theta per step (B x 46K weights for Ant; 6x the default loop)
        theta_opt = torch.optim.Adam(W.parameters(), lr=float(opts["theta_lr"]), fused=True)
        s = torch.as_tensor(problem.state, dtype=torch.float32, device=dev)
        y = initial_point(opts["init"], cset, gen) if initial is None else cset.project(torch.as_tensor(initial, device=dev))
        alpha = self._alpha(opts, cset)
        direction = Direction(opts["update"], cset.norm, y.shape, device=dev, share=float(opts["sparse_share"]))
        dims = torch.as_tensor(problem.task.obs_dims, device=dev)
        free = cset.hi > cset.lo
        best_f = torch.full((B,), math.inf, dtype=torch.float64, device=dev)
        best = torch.zeros_like(y)
        best_mask = np.zeros((B, n), dtype=bool)
        for k in range(K + 1):
            yt = y.to(torch.float32).requires_grad_(k < K)
            w = W(s)
            # the candidate answer at this iterate: dx on the top-n_a agents of W, zero elsewhere
            with torch.no_grad():
                top = torch.zeros(B, n, dtype=torch.bool, device=dev)
                top.scatter_(1, w.topk(problem.n_victims, dim=1).indices, True)
                cand = torch.where(torch.repeat_interleave(top, dims, dim=1), y, torch.zeros_like(y))
                fc = problem.loss(cand.to(torch.float32)).double()
                better = fc < best_f
                best_f = torch.where(better, fc, best_f)
                best[better] = cand[better]
                best_mask[better.cpu().numpy()] = top[better].cpu().numpy()
            if k == K:
                break
            f = problem.weighted_loss(yt, w)
            theta_opt.zero_grad(set_to_none=True)
            f.sum().backward()
            g = torch.where(free, yt.grad.double(), 0.0)
            theta_opt.step()
            y = cset.project(y - alpha * direction(g))
        with torch.no_grad():  # dx = 0 on the top-n_a agents of the initial W is a candidate too
            f_zero = problem.loss(torch.zeros(B, problem.task.obs_dim, device=dev)).double()
        if opts["zero_candidate"]:
            best[f_zero < best_f] = 0.0
        return {
            "dx": best.cpu().numpy(),
            "status": np.full(B, MAX_ITER, dtype=object),
            "iterations": np.full(B, K),
            "victims": best_mask,
            "extra": {"theta": {k: v.detach().clone() for k, v in W.state_dict().items()}, "weights": W(s).detach().cpu().numpy()},
        }
