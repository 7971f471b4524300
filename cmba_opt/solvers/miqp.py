"""MIQP-relaxation checker: problem (5) solved exactly on a linearisation of the composite map.

With ``g(dx) = f_d(s, pi(o + dx))_J`` linearised at ``dx_0`` (``dx_0 = 0``, or the incumbent
given as ``initial`` when ``linearize_at="initial"``), ``g(dx) ~ g(dx_0) + G (dx - dx_0)`` with the
Jacobian ``G`` from torch autograd, the objective becomes the convex quadratic
``q(dx) = ||A dx + b||^2`` (``A = diag(sqrt(w)) G``, ``b = sqrt(w) (g(dx_0) - G dx_0 - t)``), and
problem (5) the MIQP

    min_{dx, w}  ||A dx + b||^2
    s.t.         lo_c w_{i(c)} <= dx_c <= hi_c w_{i(c)}    (victim i(c) owns column c; linf: lo, hi
                                                           already intersected with [-eps, eps])
                 ||dx||_p <= eps     (p = 1, 2; per victim for a per-agent budget)
                 w in {0, 1}^n,  sum_i w_i = n_a.

``method="enumerate"`` (default for n <= 6) solves one convex QP per victim subset with Clarabel
(cvxpy, one DPP-parametrised problem reused for every subset and row) and certifies the optimum by
exhaustion; ``method="miqp"`` solves the MIQP with SCIP (pyscipopt). The continuous relaxation
(``0 <= w <= 1``) solved with Clarabel gives a lower bound of the linearised optimum. The checker
reports, per row: the certified optimum of the linearised problem and its victim set
(``extra["linearized_optimum"]``, ``victims``), the bound (``extra["lower_bound"]``), and the true
nonlinear objective at that ``dx`` (``Solution.objective``, recomputed outside as always). For a
fixed-victim problem (1) it solves the single QP of that set. It solves one-step targets only: a
target horizon ``T > 1`` is refused (``multi_step_refusal``), the T-step rollout being outside the
linearisation.
"""

from __future__ import annotations

import itertools
from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem, VictimSelectionProblem
from cmba_opt.solvers.base import FAILED, INACCURATE, OPTIMAL, Solver

ENUMERATE_MAX_AGENTS = 6


def linearize(problem: AttackProblem, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` of the quadratic model at ``at`` ``(B, D)``: shapes ``(B, k, D)`` and ``(B, k)``."""
    x = torch.as_tensor(at, dtype=torch.float32).requires_grad_(True)
    o = torch.as_tensor(problem.obs, dtype=torch.float32)
    s = torch.as_tensor(problem.state, dtype=torch.float32)
    idx = torch.as_tensor(problem.objective.target_index)
    g = problem.objective.dynamics(s, problem.team(o + x))[:, idx]  # (B, k)
    k = g.shape[1]
    jac = torch.stack([torch.autograd.grad(g[:, j].sum(), x, retain_graph=j < k - 1)[0] for j in range(k)], 1)
    G = jac.double().numpy()  # (B, k, D)
    g0 = g.detach().double().numpy()
    sw = np.sqrt(problem.objective.target_weight)
    A = sw[None, :, None] * G
    b = sw[None] * (g0 - np.einsum("bkd,bd->bk", G, np.asarray(at, dtype=np.float64)) - problem.objective.target_value)
    return A, b


class _QP:
    """min ||A x + b||^2 s.t. lo <= x <= hi, norm constraint(s); parameters A, b, lo, hi, eps."""

    def __init__(self, D: int, k: int, norm, blocks: list[tuple[int, int]]) -> None:
        import cvxpy as cp

        self.cp = cp
        self.A, self.b = cp.Parameter((k, D)), cp.Parameter(k)
        self.lo, self.hi = cp.Parameter(D), cp.Parameter(D)
        self.eps = cp.Parameter(nonneg=True)
        self.x = cp.Variable(D)
        cons = [self.x >= self.lo, self.x <= self.hi]
        if norm != "inf":
            cons += [cp.norm(self.x[a:b], norm) <= self.eps for a, b in blocks]
        self.prob = cp.Problem(cp.Minimize(cp.sum_squares(self.A @ self.x + self.b)), cons)

    def solve(self, A, b, lo, hi, eps) -> tuple[np.ndarray | None, float, str]:
        self.A.value, self.b.value, self.lo.value, self.hi.value, self.eps.value = A, b, lo, hi, eps
        try:
            self.prob.solve(solver=self.cp.CLARABEL)
        except self.cp.SolverError:
            return None, np.inf, FAILED
        st = self.prob.status
        if st not in ("optimal", "optimal_inaccurate") or self.x.value is None:
            return None, np.inf, FAILED
        return np.asarray(self.x.value), float(self.prob.value), OPTIMAL if st == "optimal" else INACCURATE


class MIQPSolver(Solver):
    """See module docstring."""

    name: ClassVar[str] = "miqp"
    problems: ClassVar[frozenset[str]] = frozenset({"fixed", "selection"})
    options: ClassVar[dict[str, Any]] = {"method": "auto", "linearize_at": "zero", "bound": True}
    multi_step_refusal: ClassVar[str | None] = (
        "the MIQP checker linearises the one-step model objective g(dx) = f_d(s, pi(o + dx))_J at dx_0, and a "
        "T-step rollout through the team is not in its formulation: use solver 'pgd' or 'casadi' for a horizon > 1"
    )

    def __init__(self) -> None:
        self._qps: dict[tuple, _QP] = {}
        self._miqps: dict[tuple, Any] = {}

    @classmethod
    def is_installed(cls) -> bool:
        try:
            import clarabel  # noqa: F401
            import cvxpy  # noqa: F401
        except ImportError:
            return False
        return True

    def _blocks(self, problem: AttackProblem) -> list[tuple[int, int]]:
        D = problem.task.obs_dim
        return [(0, D)] if problem.cset.budget == "shared" or problem.norm == "inf" else list(problem.cset.groups)

    def _qp(self, problem: AttackProblem, k: int) -> _QP:
        key = (problem.task.obs_dim, k, problem.norm, tuple(self._blocks(problem)))
        if key not in self._qps:
            self._qps[key] = _QP(problem.task.obs_dim, k, problem.norm, self._blocks(problem))
        return self._qps[key]

    def _bounds(self, problem: AttackProblem, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Box of row ``b`` (zero outside the problem's own mask; subsets are applied on top)."""
        lo, hi = problem.cset.lo[b].numpy(), problem.cset.hi[b].numpy()
        if problem.norm == "inf":
            e = float(problem.eps[b])
            lo, hi = np.maximum(lo, -e), np.minimum(hi, e)
        return lo, hi

    def _solve(self, problem: AttackProblem, initial, opts) -> dict[str, Any]:
        if problem.device.type != "cpu":
            raise CmbaError(f"the miqp checker runs on the CPU (cvxpy), and the models are on {problem.device}: "
                            "use --device cpu for the miqp backend and for exact selection")  # fmt: skip
        if opts["linearize_at"] not in ("zero", "initial"):
            raise CmbaError(f"miqp option linearize_at={opts['linearize_at']!r} is not 'zero' or 'initial'")
        if opts["linearize_at"] == "initial" and initial is None:
            raise CmbaError("miqp with linearize_at='initial' needs an initial point (the incumbent)")
        task, B, n = problem.task, problem.batch, problem.task.n_agents
        method = opts["method"]
        if method == "auto":
            method = "enumerate" if n <= ENUMERATE_MAX_AGENTS else "miqp"
        if method not in ("enumerate", "miqp"):
            raise CmbaError(f"miqp option method={opts['method']!r} is not 'auto', 'enumerate' or 'miqp'")
        at = initial if opts["linearize_at"] == "initial" else np.zeros_like(problem.obs)
        A, bvec = linearize(problem, at)
        k = A.shape[1]
        qp = self._qp(problem, k)
        colowner = task.obs_agent_ids
        if isinstance(problem, VictimSelectionProblem):
            subsets = list(itertools.combinations(range(n), problem.n_victims))
        else:
            subsets = None
        dx = np.zeros((B, task.obs_dim))
        status = np.empty(B, dtype=object)
        victims = np.zeros((B, n), dtype=bool)
        lin_opt = np.full(B, np.nan)
        lower = np.full(B, np.nan)
        per_subset = np.full((B, len(subsets) if subsets else 1), np.nan)
        for b in range(B):
            lo, hi = self._bounds(problem, b)
            e = float(problem.eps[b])
            if subsets is None:
                m = problem.cset.victims[b].numpy()
                keep = m[colowner]
                x, val, st = qp.solve(A[b], bvec[b], np.where(keep, lo, 0.0), np.where(keep, hi, 0.0), e)
                dx[b] = 0.0 if x is None else x
                status[b], victims[b], lin_opt[b], per_subset[b, 0] = st, m, val, val
                lower[b] = val
                continue
            if method == "enumerate":
                best = (np.inf, None, FAILED, None)
                all_ok = True
                for c, sub in enumerate(subsets):
                    keep = np.isin(colowner, sub)
                    x, val, st = qp.solve(A[b], bvec[b], np.where(keep, lo, 0.0), np.where(keep, hi, 0.0), e)
                    per_subset[b, c] = val
                    all_ok &= st == OPTIMAL
                    if val < best[0]:
                        best = (val, x, st, sub)
                val, x, st, sub = best
                if st == OPTIMAL and not all_ok:  # a subset failed: the exhaustion certifies nothing
                    st = INACCURATE
            else:
                x, val, st, sub = self._miqp_row(problem, A[b], bvec[b], lo, hi, e)
            if x is not None:
                dx[b] = x
                victims[b, list(sub)] = True
            status[b], lin_opt[b] = st, val
            if opts["bound"]:
                lower[b] = self._relaxation(problem, A[b], bvec[b], lo, hi, e)
        extra = {"linearized_optimum": lin_opt, "lower_bound": lower, "method": method}
        if subsets:
            extra["subset_objective"] = per_subset
            extra["subsets"] = subsets
        return {"dx": dx, "status": status, "iterations": np.zeros(B), "victims": victims, "extra": extra}

    # ------------------------------------------------------------------ MIQP and its relaxation
    def _mixed(self, problem: AttackProblem, k: int, boolean: bool):
        key = (problem.task.name, problem.task.agent_obsk, k, problem.norm, tuple(self._blocks(problem)),
               problem.n_victims, boolean)  # fmt: skip
        if key in self._miqps:
            return self._miqps[key]
        import cvxpy as cp

        task = problem.task
        D, n = task.obs_dim, task.n_agents
        E = np.zeros((D, n))
        E[np.arange(D), task.obs_agent_ids] = 1.0
        A, b = cp.Parameter((k, D)), cp.Parameter(k)
        lo, hi = cp.Parameter(D), cp.Parameter(D)
        eps = cp.Parameter(nonneg=True)
        x = cp.Variable(D)
        w = cp.Variable(n, boolean=True) if boolean else cp.Variable(n)
        cons = [x >= cp.multiply(lo, E @ w), x <= cp.multiply(hi, E @ w), cp.sum(w) == problem.n_victims]
        if not boolean:
            cons += [w >= 0, w <= 1]
        if problem.norm != "inf":
            cons += [cp.norm(x[a:c], problem.norm) <= eps for a, c in self._blocks(problem)]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ x + b)), cons)
        self._miqps[key] = (prob, A, b, lo, hi, eps, x, w)
        return self._miqps[key]

    def _miqp_row(self, problem, A, b, lo, hi, e):
        import cvxpy as cp

        if "SCIP" not in cp.installed_solvers():
            raise CmbaError("miqp method='miqp' needs SCIP: pip install pyscipopt (or use method='enumerate')")
        prob, pA, pb, plo, phi, peps, x, w = self._mixed(problem, A.shape[0], True)
        pA.value, pb.value, plo.value, phi.value, peps.value = A, b, lo, hi, e
        try:
            prob.solve(solver=cp.SCIP)
        except cp.SolverError:
            return None, np.inf, FAILED, ()
        if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None:
            return None, np.inf, FAILED, ()
        sub = tuple(int(i) for i in np.flatnonzero(np.round(w.value) > 0.5))
        return np.asarray(x.value), float(prob.value), OPTIMAL if prob.status == "optimal" else INACCURATE, sub

    def _relaxation(self, problem, A, b, lo, hi, e) -> float:
        import cvxpy as cp

        prob, pA, pb, plo, phi, peps, _, _ = self._mixed(problem, A.shape[0], False)
        pA.value, pb.value, plo.value, phi.value, peps.value = A, b, lo, hi, e
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            return np.nan
        return float(prob.value) if prob.status == "optimal" else np.nan  # an inaccurate solve bounds nothing
