"""Projected gradient descent in torch: Algorithm 1 (problems (1)/(2) and (5)) and Algorithm 3 ((6)/(7)).

    y_0 = proj_C(init),   y_{k+1} = proj_C(y_k - alpha * D(grad f(y_k))),   k = 0..K-1      (eq. (3))

with ``f(y) = d(f_d(s, pi(o + y)), s_target)`` and ``D`` the update rule:

- ``adam`` (default): Adam's bias-corrected ``m_hat / (sqrt(v_hat) + 1e-12)``, as the authors' code used;
- ``steepest``: the steepest-descent direction of the budget norm: ``sign(g)`` for linf,
  ``g / ||g||_2`` for l2, and for l1 the signed unit vector of the coordinate of largest ``|g|``;
- ``gd``: the plain gradient, the paper's eq. (3) with an absolute rate ``alpha = lr``.

Step sizes are relative to the budget, ``alpha = step * eps`` (foolbox convention), except ``gd``
and except when ``step_abs`` is given: then ``alpha = step_abs`` in every row (the authors' code ran
Adam with the absolute rate 0.5, which with linf budgets of 0.025-0.2 jumps between vertices).
``init`` is ``zero``, ``random`` (uniform in the linf ball, projected) or ``sign``
(``eps * sign(noise)``, projected); ``restarts > 1`` adds random starts. Every iterate is
feasible (the exact projection of :class:`ConstraintSet` after every step), every iterate's
objective is measured, and the best iterate is returned, not the last; ``dx = 0`` is always a
candidate, so the answer is never worse than no attack.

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

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem, LearnedSelectionProblem, VictimSelectionProblem
from cmba_opt.formulations.sets import ConstraintSet
from cmba_opt.solvers.base import MAX_ITER, Solver

UPDATES = ("adam", "steepest", "gd")
INITS = ("zero", "random", "sign")


def _init(kind: str, cset: ConstraintSet, gen: torch.Generator) -> torch.Tensor:
    R, D = cset.lo.shape
    if kind == "zero":
        y = torch.zeros(R, D, dtype=torch.float64)
    else:
        u = torch.rand(R, D, generator=gen, dtype=torch.float64) * 2 - 1
        y = (torch.sign(u) if kind == "sign" else u) * cset.eps.unsqueeze(-1)
    return cset.project(y)


class _Direction:
    """The update rule ``D(g)`` with its state (Adam moments)."""

    def __init__(self, rule: str, norm, shape, betas=(0.9, 0.999)) -> None:
        self.rule, self.norm, self.b1, self.b2 = rule, norm, *betas
        self.m = torch.zeros(shape, dtype=torch.float64)
        self.v = torch.zeros(shape, dtype=torch.float64)
        self.k = 0

    def __call__(self, g: torch.Tensor) -> torch.Tensor:
        if self.rule == "gd":
            return g
        if self.rule == "steepest":
            if self.norm == "inf":
                return torch.sign(g)
            if self.norm == 1:  # the l1-steepest direction: the coordinate of largest |g|
                top = g.abs().argmax(dim=-1, keepdim=True)
                return torch.zeros_like(g).scatter_(-1, top, torch.sign(g.gather(-1, top)))
            return g / torch.linalg.vector_norm(g, dim=-1, keepdim=True).clamp_min(1e-30)
        self.k += 1
        self.m = self.b1 * self.m + (1 - self.b1) * g
        self.v = self.b2 * self.v + (1 - self.b2) * g * g
        m_hat = self.m / (1 - self.b1**self.k)
        v_hat = self.v / (1 - self.b2**self.k)
        return m_hat / (v_hat.sqrt() + 1e-12)


def descend(objective, cset: ConstraintSet, y: torch.Tensor, K: int, alpha, direction: _Direction, *,
            best: torch.Tensor | None = None, best_f: torch.Tensor | None = None,
            trace: list | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """``K`` projected steps ``y_{k+1} = proj_C(y_k - alpha * D(grad f(y_k)))`` from the feasible ``y``.

    ``objective`` maps float64 iterates ``(R, D)`` to ``(R,)`` values (it casts as its model needs;
    the gradient flows through the cast). Coordinates the set cannot move get no step. Every
    iterate's value is measured and the best iterate per row is returned with its value; ``best`` /
    ``best_f`` seed the incumbent (e.g. ``dx = 0``). ``trace``, a list, receives every iterate.
    """
    free = cset.hi > cset.lo  # coordinates that can move (victims, box not degenerate)
    if best is None or best_f is None:
        best, best_f = y.clone(), torch.full((y.shape[0],), math.inf, dtype=torch.float64)
    for k in range(K + 1):
        if trace is not None:
            trace.append(y.detach().clone())
        yk = y.detach().requires_grad_(k < K)
        f = objective(yk)
        fd = f.detach().double()
        better = fd < best_f
        best_f = torch.where(better, fd, best_f)
        best[better] = y[better]
        if k == K:
            break
        (g,) = torch.autograd.grad(f.sum(), yk)
        y = cset.project(y.detach() - alpha * direction(torch.where(free, g.double(), 0.0)))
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
    multi_step: ClassVar[bool] = True  # the objective is a torch function; its horizon is autograd's business
    options: ClassVar[dict[str, Any]] = {
        "steps": 30,
        "update": "adam",
        "step": 0.1,
        "step_abs": None,
        "lr": 1e-2,
        "init": "zero",
        "restarts": 1,
        "seed": 0,
        "theta": None,
        "theta_lr": 1e-3,
    }

    def _solve(self, problem: AttackProblem, initial, opts) -> dict[str, Any]:
        if opts["update"] not in UPDATES:
            raise CmbaError(f"pgd option update={opts['update']!r} is not one of {UPDATES}")
        if opts["init"] not in INITS:
            raise CmbaError(f"pgd option init={opts['init']!r} is not one of {INITS}")
        K, restarts = int(opts["steps"]), int(opts["restarts"])
        if K < 0 or restarts < 1:
            raise CmbaError(f"pgd needs steps >= 0 and restarts >= 1, got steps={K}, restarts={restarts}")
        gen = torch.Generator().manual_seed(int(opts["seed"]))
        if isinstance(problem, LearnedSelectionProblem):
            if restarts != 1:
                raise CmbaError("pgd on the learned-selection problem (7) takes no restarts (theta carries the state)")
            return self._learned(problem, initial, opts, gen)
        B, n = problem.batch, problem.task.n_agents
        if isinstance(problem, VictimSelectionProblem):
            subsets = problem.subsets()
        else:
            subsets = [None]
        # rows: (subset c, restart r, batch row b) -> flat index ((c * restarts) + r) * B + b
        C = len(subsets)
        rows = torch.arange(B).repeat(C * restarts)
        masks = []
        for sub in subsets:
            if sub is None:
                m = problem.cset.victims.numpy()
            else:
                m = np.zeros((B, n), dtype=bool)
                m[:, list(sub)] = True
            masks.extend([m] * restarts)
        mask = np.concatenate(masks, 0)
        cset = problem.cset.restrict(mask, rows)
        y0 = torch.zeros(C * restarts * B, problem.task.obs_dim, dtype=torch.float64)
        for j in range(C * restarts):
            block = torch.arange(j * B, (j + 1) * B)
            sub = cset.subset(block)
            if j % restarts == 0:  # the first start of each subset: the given point or `init`
                y0[block] = sub.project(torch.as_tensor(initial)) if initial is not None else _init(opts["init"], sub, gen)
            else:
                y0[block] = _init("random", sub, gen)
        direction = _Direction(opts["update"], cset.norm, y0.shape)
        best, best_f = descend(lambda y: problem.objective(y.to(torch.float32), rows), cset, y0, K,
                               self._alpha(opts, cset), direction)  # fmt: skip
        # dx = 0 is always feasible: never return a point worse than no attack (random or sign starts can be)
        with torch.no_grad():
            f_zero = problem.objective(torch.zeros(B, problem.task.obs_dim)).double()[rows]
        worse = f_zero < best_f
        best[worse], best_f[worse] = 0.0, f_zero[worse]
        # choose, per batch row, the best over subsets and restarts
        f = best_f.reshape(C * restarts, B)
        pick = f.argmin(0)
        dx = best.reshape(C * restarts, B, -1)[pick, torch.arange(B)]
        victims = mask.reshape(C * restarts, B, n)[pick.numpy(), np.arange(B)]
        extra = {}
        if C > 1:
            extra["subset_objective"] = f.reshape(C, restarts, B).amin(1).T.numpy()  # (B, C)
            extra["subsets"] = subsets
        return {
            "dx": dx.numpy(),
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
            if not float(opts["step_abs"]) > 0:
                raise CmbaError(f"pgd option step_abs must be > 0, got {opts['step_abs']!r}")
            return float(opts["step_abs"])
        return (opts["step"] * cset.eps).reshape(-1, 1)

    def _learned(self, problem: LearnedSelectionProblem, initial, opts, gen) -> dict[str, Any]:
        B, n, K = problem.batch, problem.task.n_agents, int(opts["steps"])
        cset = problem.cset
        W = _RowMLP(B, problem.task.state_dim, n, problem.w_hidden, gen)
        if opts["theta"] is not None:
            W.load_state_dict(opts["theta"])
        # the fused kernel: one pass over theta per step (B x 46K weights for Ant; 6x the default loop)
        theta_opt = torch.optim.Adam(W.parameters(), lr=float(opts["theta_lr"]), fused=True)
        s = torch.as_tensor(problem.state, dtype=torch.float32)
        y = _init(opts["init"], cset, gen) if initial is None else cset.project(torch.as_tensor(initial))
        alpha = self._alpha(opts, cset)
        direction = _Direction(opts["update"], cset.norm, y.shape)
        dims = torch.as_tensor(problem.task.obs_dims)
        free = cset.hi > cset.lo
        best_f = torch.full((B,), math.inf, dtype=torch.float64)
        best = torch.zeros_like(y)
        best_mask = np.zeros((B, n), dtype=bool)
        for k in range(K + 1):
            yt = y.to(torch.float32).requires_grad_(k < K)
            w = W(s)
            # the candidate answer at this iterate: dx on the top-n_a agents of W, zero elsewhere
            with torch.no_grad():
                top = torch.zeros(B, n, dtype=torch.bool)
                top.scatter_(1, w.topk(problem.n_victims, dim=1).indices, True)
                cand = torch.where(torch.repeat_interleave(top, dims, dim=1), y, torch.zeros_like(y))
                fc = problem.objective(cand.to(torch.float32)).double()
                better = fc < best_f
                best_f = torch.where(better, fc, best_f)
                best[better] = cand[better]
                best_mask[better.numpy()] = top[better].numpy()
            if k == K:
                break
            f = problem.weighted_objective(yt, w)
            theta_opt.zero_grad(set_to_none=True)
            f.sum().backward()
            g = torch.where(free, yt.grad.double(), 0.0)
            theta_opt.step()
            y = cset.project(y - alpha * direction(g))
        with torch.no_grad():  # dx = 0 on the top-n_a agents of the initial W is a candidate too
            f_zero = problem.objective(torch.zeros(B, problem.task.obs_dim)).double()
        zero = (f_zero < best_f).numpy()
        best[zero] = 0.0
        return {
            "dx": best.numpy(),
            "status": np.full(B, MAX_ITER, dtype=object),
            "iterations": np.full(B, K),
            "victims": best_mask,
            "extra": {"theta": {k: v.detach().clone() for k, v in W.state_dict().items()}, "weights": W(s).detach().numpy()},
        }
