"""CasADi NLP backend: the attack problem with the policy and dynamics MLPs exported into CasADi.

For one batch row with victim columns ``V`` (``x = dx_V``, every other coordinate 0), with the
target distance over the target's horizon ``T`` (``T = 1``: problem (1)/(2)) as the objective::

    min_x   sum_{k=1..T} sum_{j in J} w_j (s_hat_k(x)_j - t_j)^2
    s_hat_1(x) = f_d(s, a(x)),   a(x)_i = pi_i(o_i + x_i) for victims i,  a_i = pi_i(o_i) (a parameter) otherwise
    s_hat_{k+1}(x) = f_d(s_hat_k, (pi_1(s_hat_k[I_1]), ..., pi_n(s_hat_k[I_n])))     (k = 1..T-1)
    lo_V <= x <= hi_V,   and   ||x||_inf <= eps  (as bounds)
                         or    ||x||_2^2 <= eps^2
                         or    -u <= x <= u, sum(u) <= eps, u >= 0   (l1 through auxiliary variables)

(per-agent budgets give one norm constraint per victim). The other objectives of
:mod:`cmba_opt.formulations.objectives` enter the same NLP as expressions of ``a(x)``: the action
deviation ``-sum_{i in V} ||a_i(x) - a_i(0)||^2``, the team value ``Q(s, a(x))`` (the fitted
critic's MLP), the action match ``sum_{i in V} ||a_i(x) - a*_i||^2`` (``a*`` a parameter), and
weighted sums of them; every network must export (``to_casadi``), or the solve is refused in one line. ``I_i`` are agent ``i``'s observation
columns of the global state (``TaskSpec.obs_index``), so ``o(s) = s[I_1 ++ ... ++ I_n]`` is the
``o(s)`` of :meth:`AttackProblem.objective`: the perturbation acts on step ``t``'s action only, and
the T - 1 later steps are the unperturbed team acting on the model's predicted observations. The
rollout is unrolled inside the NLP (the actors and ``f_d`` of the later steps are CasADi
``Function`` s called ``T - 1`` times, so the graph grows linearly in ``T`` and the first step is
the one-step NLP's expression unchanged). The objective is evaluated in float64 here
(:meth:`CasadiSolver.nlp_objective`) and in float32 by :meth:`AttackProblem.value`: on the zoo
models at ``T = 3`` they agree to a relative 1e-6 (``tests/test_horizon.py`` asserts 1e-4), and
every answer is re-scored by ``value`` anyway.

The MLPs enter as CasADi ``MX`` expressions of their own weights (:meth:`cmba_opt.nn.MLP.to_casadi`):
derivatives are exact algorithmic derivatives, no finite differences. Each NLP is built once per
structure (task, models, victim set, norm, budget, target indices, horizon) and reused:
observations, states, the other agents' actions and the target enter as parameters, bounds and
eps as solve-time bounds.

``method="ipopt"`` (default) or ``"sqpmethod"`` (CasADi's SQP with the ``qrqp`` QP solver), both
with a limited-memory Hessian by default (the exact Hessian through a 3 x 1000 network is about
0.5 s per evaluation). Native statuses are mapped to the shared set. Problem (5) is solved by
enumerating the victim subsets (one NLP structure each) and keeping the best. ``initial``
``(B, D)`` is the start ``x0`` of every row (clipped into the box; when not given, zero, or for a
maximised objective such as MAD's, stationary at 0, the point ``eps 1 / ||1||_p`` of the ball); a given
nonzero start inside the norm ball is also a candidate, returned when the NLP's answer scores worse
(``extra["kept_start"]``), so a start can only help. The cMBA attack passes the previous step's
answer there under its receding-horizon warm start.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import ActionDeviation, ActionMatch, TargetDistance, TeamValue, WeightedSum
from cmba_opt.formulations.problems import AttackProblem, VictimSelectionProblem
from cmba_opt.solvers.base import FAILED, INACCURATE, MAX_ITER, SOLVED, Solver

_IPOPT_STATUS = {
    "Solve_Succeeded": SOLVED,
    "Solved_To_Acceptable_Level": INACCURATE,
    "Maximum_Iterations_Exceeded": MAX_ITER,
    "Maximum_CpuTime_Exceeded": MAX_ITER,
}


def _in_ball(x: np.ndarray, norm: object, eps: float, blocks: list[tuple[int, int]]) -> bool:
    """Whether ``x`` meets the norm constraint(s) of the NLP (the box is met by clipping)."""
    if norm == "inf":
        return True
    p = 1 if norm == 1 else 2
    return all(np.linalg.norm(x[b0:b1], p) <= eps * (1 + 1e-12) for b0, b1 in blocks)


class CasadiSolver(Solver):
    """See module docstring."""

    name: ClassVar[str] = "casadi"
    problems: ClassVar[frozenset[str]] = frozenset({"fixed", "selection"})
    # every objective whose networks export to CasADi (the engine's MLPs: actors, f_d, the fitted critic)
    objectives: ClassVar[frozenset[str]] = frozenset({"target", "deviation", "value", "action-match"})
    multi_step: ClassVar[bool] = True  # the T-step rollout is unrolled inside the NLP
    needs_exportable: ClassVar[bool] = True  # the actors become CasADi expressions
    options: ClassVar[dict[str, Any]] = {"method": "ipopt", "max_iter": 50, "tol": 1e-6, "hessian": "limited-memory"}

    def __init__(self) -> None:
        self._cache: dict[tuple, Any] = {}

    @classmethod
    def is_installed(cls) -> bool:
        try:
            import casadi  # noqa: F401
        except ImportError:
            return False
        return True

    # ------------------------------------------------------------------ building
    @staticmethod
    def _structure(objective) -> tuple:
        """What the NLP of ``objective`` is built from (its models by identity, its index sets), for the cache."""
        if isinstance(objective, WeightedSum):
            return ("sum", tuple((float(w), CasadiSolver._structure(f)) for w, f in objective.terms))
        if isinstance(objective, TargetDistance):
            return ("target", id(objective.dynamics), tuple(objective.target_index.tolist()),
                    objective.target_weight.tobytes(), objective.horizon)  # fmt: skip
        if isinstance(objective, TeamValue):
            return ("value", id(objective.critic), objective.agents)
        return (objective.name, objective.agents)

    @staticmethod
    def _models(objective) -> list:
        """The models an objective's NLP holds (kept alive beside the cache entry, so ids stay unique)."""
        if isinstance(objective, WeightedSum):
            return [m for _, f in objective.terms for m in CasadiSolver._models(f)]
        return [getattr(objective, k) for k in ("dynamics", "critic") if hasattr(objective, k)]

    @staticmethod
    def _row_data(objective, b: int) -> np.ndarray:
        """Row ``b``'s values of the objective's own parameters (the target state, the target action)."""
        if isinstance(objective, WeightedSum):
            parts = [CasadiSolver._row_data(f, b) for _, f in objective.terms]
            return np.concatenate(parts) if parts else np.zeros(0)
        if isinstance(objective, TargetDistance):
            return objective.target_value[b]
        if isinstance(objective, ActionMatch):
            return objective.action[b].detach().cpu().double().numpy()
        return np.zeros(0)

    @staticmethod
    def _expression(problem: AttackProblem, objective, a, a_clean, s):
        """``(f, params)``: the objective as a CasADi expression of the joint action ``a(x)`` (the
        victims' actors on ``o + x``, the others' clean actions ``a_clean``) and the state ``s``, with
        the symbols of its own per-row parameters (in the order of :meth:`_row_data`)."""
        import casadi as ca

        task = problem.task
        if isinstance(objective, WeightedSum):
            f, params = 0, []
            for w, term in objective.terms:
                fk, pk = CasadiSolver._expression(problem, term, a, a_clean, s)
                f, params = f + float(w) * fk, params + pk
            return f, params
        if isinstance(objective, (ActionDeviation, ActionMatch)):
            cols = [c for i in objective.agents for c in range(task.act_slices[i].start, task.act_slices[i].stop)]
            if isinstance(objective, ActionDeviation):
                return -ca.sumsqr(ca.vertcat(*[a[c] - a_clean[c] for c in cols])), []
            t = ca.MX.sym("a_target", len(cols))
            return ca.sumsqr(ca.vertcat(*[a[c] for c in cols]) - t), [t]
        if isinstance(objective, TeamValue):
            if not hasattr(objective.critic, "to_casadi"):
                raise CmbaError("the casadi backend writes the critic as a CasADi expression and this critic has no "
                                "to_casadi (a fitted cmba critic has): use the pgd backend")  # fmt: skip
            return objective.critic.to_casadi(s, a), []
        # the target distance over the horizon T
        dyn = objective.dynamics
        if not hasattr(dyn, "to_casadi"):
            raise CmbaError("the casadi backend writes f_d as a CasADi expression and this dynamics model has no "
                            "to_casadi: use the pgd backend")  # fmt: skip
        k = len(objective.target_index)
        t = ca.MX.sym("t", k)
        idx = [int(j) for j in objective.target_index]
        w = objective.target_weight

        def distance(sh):
            d = 0
            for j in range(k):
                d = d + float(w[j]) * (sh[idx[j]] - t[j]) ** 2
            return d

        s_hat = dyn.to_casadi(s, a)
        obj = distance(s_hat)
        if objective.horizon > 1:  # the later steps: the clean team on o(s_hat), then f_d
            sv, av = ca.MX.sym("s_k", task.state_dim), ca.MX.sym("a_k", task.act_dim)
            step = ca.Function("f_d", [sv, av], [dyn.to_casadi(sv, av)])
            actors = []
            for i in range(task.n_agents):
                ov = ca.MX.sym(f"o_{i}", task.obs_dims[i])
                actors.append((ca.Function(f"pi_{i}", [ov], [problem.team.actors[i].to_casadi(ov)]),
                               [int(c) for c in task.obs_index[i]]))  # fmt: skip
            for _ in range(objective.horizon - 1):
                a_k = ca.vertcat(*[pi(ca.vertcat(*[s_hat[c] for c in cols_i])) for pi, cols_i in actors])
                s_hat = step(s_hat, a_k)
                obj = obj + distance(s_hat)
        return obj, [t]

    def _build(self, problem: AttackProblem, victims: tuple[int, ...], opts: dict[str, Any]):
        structure = self._structure(problem.objective)
        key = (
            id(problem.team), structure, problem.task.name, problem.task.agent_obsk, victims, problem.norm,
            problem.cset.budget, opts["method"], opts["max_iter"], opts["tol"], opts["hessian"],
        )  # fmt: skip
        models = [problem.team, *self._models(problem.objective)]
        hit = self._cache.get(key)
        if hit is not None and all(m is h for m, h in zip(models, hit[-1])):
            return hit[:-1]  # the entry keeps the models alive, so their ids cannot be reused by other objects
        import casadi as ca

        task = problem.task
        sl = task.obs_slices
        dims = [task.obs_dims[i] for i in victims]
        nv = int(sum(dims))
        x = ca.MX.sym("x", nv)
        o_v = ca.MX.sym("o_v", nv)
        s = ca.MX.sym("s", task.state_dim)
        a_clean = ca.MX.sym("a", task.act_dim)
        parts, off = [], 0
        offsets = {}
        for i, d in zip(victims, dims):
            offsets[i] = (off, off + d)
            off += d
        for i in range(task.n_agents):
            asl = task.act_slices[i]
            if i in offsets:
                a0, a1 = offsets[i]
                parts.append(problem.team.actors[i].to_casadi(o_v[a0:a1] + x[a0:a1]))
            else:
                parts.append(a_clean[asl.start : asl.stop])
        a = ca.vertcat(*parts)
        obj, own = self._expression(problem, problem.objective, a, a_clean, s)
        blocks = [(0, nv)] if problem.cset.budget == "shared" else [offsets[i] for i in victims]
        g, z = [], x
        if problem.norm == 1:
            u = ca.MX.sym("u", nv)
            z = ca.vertcat(x, u)
            g = [x - u, -x - u] + [ca.sum1(u[b0:b1]) for b0, b1 in blocks]
        elif problem.norm == 2:
            g = [ca.sumsqr(x[b0:b1]) for b0, b1 in blocks]
        p = ca.vertcat(o_v, s, a_clean, *own)
        nlp = {"x": z, "p": p, "f": obj}
        if g:
            nlp["g"] = ca.vertcat(*g)
        if opts["method"] == "ipopt":
            sopts = {
                "print_time": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": int(opts["max_iter"]),
                "ipopt.tol": float(opts["tol"]),
                "ipopt.hessian_approximation": opts["hessian"],
                "ipopt.bound_relax_factor": 0.0,  # IPOPT relaxes bounds by 1e-8 by default: keep dx in the box
            }
        elif opts["method"] == "sqpmethod":
            sopts = {
                "qpsol": "qrqp",
                "hessian_approximation": opts["hessian"],
                "max_iter": int(opts["max_iter"]),
                "tol_du": float(opts["tol"]),
                "tol_pr": float(opts["tol"]),
                "print_header": False,
                "print_iteration": False,
                "print_time": False,
                "print_status": False,
                "error_on_fail": False,
                "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            }
        else:
            raise CmbaError(f"casadi option method={opts['method']!r} is not 'ipopt' or 'sqpmethod'")
        if opts["hessian"] not in ("limited-memory", "exact"):
            raise CmbaError(f"casadi option hessian={opts['hessian']!r} is not 'limited-memory' or 'exact'")
        solver = ca.nlpsol(f"cmba_{len(self._cache)}", opts["method"], nlp, sopts)
        cols = np.concatenate([np.arange(sl[i].start, sl[i].stop) for i in victims])
        objective = ca.Function("objective", [x, p], [obj])  # the NLP's own objective, for checks
        built = (solver, cols, nv, blocks, objective)
        self._cache[key] = (*built, tuple(models))
        return built

    def nlp_objective(self, problem: AttackProblem, dx: np.ndarray, **options: Any) -> np.ndarray:
        """The NLP's own objective (float64 CasADi, the module docstring's ``sum_k d(s_hat_k(x), t)``)
        at ``dx`` ``(B, D)`` of a fixed-victim problem, row by row; ``dx`` outside the victims' columns
        is ignored. :meth:`AttackProblem.value` is the same function in float32 torch."""
        if isinstance(problem, VictimSelectionProblem):
            raise CmbaError("nlp_objective takes a fixed-victim problem: restrict the selection problem to a set first")
        dx = np.asarray(dx, dtype=np.float64)
        if dx.shape != problem.obs.shape:
            raise CmbaError(f"dx has shape {dx.shape}, expected {problem.obs.shape}")
        opts = {**self.options, **options}
        masks = problem.cset.victims.cpu().numpy()
        n = problem.task.n_agents
        with torch.no_grad():
            a_clean = problem.team(torch.as_tensor(problem.obs, dtype=torch.float32)).double().numpy()
        out = np.empty(problem.batch)
        for pattern in {tuple(np.flatnonzero(m)) for m in masks}:
            _, cols, _, _, objective = self._build(problem, pattern, opts)
            for b in np.flatnonzero((masks == np.isin(np.arange(n), pattern)).all(1)):
                p = np.concatenate([problem.obs[b, cols], problem.state[b], a_clean[b], self._row_data(problem.objective, b)])
                out[b] = float(objective(dx[b, cols], p))
        return out

    # ------------------------------------------------------------------ solving
    def _solve_rows(self, problem: AttackProblem, rows: np.ndarray, victims: tuple[int, ...], initial, opts):
        solver, cols, nv, blocks, objective = self._build(problem, victims, opts)
        nblocks = len(blocks)
        with torch.no_grad():
            a_clean = problem.team(torch.as_tensor(problem.obs[rows], dtype=torch.float32)).double().numpy()
        lo_all, hi_all = problem.cset.lo.numpy(), problem.cset.hi.numpy()
        eps = problem.eps
        dx = np.zeros((len(rows), problem.task.obs_dim))
        status = np.empty(len(rows), dtype=object)
        iters = np.zeros(len(rows), dtype=np.int64)
        kept = np.zeros(len(rows), dtype=bool)
        for r, b in enumerate(rows):
            e = float(eps[b])
            lo, hi = lo_all[b, cols], hi_all[b, cols]
            if problem.norm == "inf":
                lo, hi = np.maximum(lo, -e), np.minimum(hi, e)
            if initial is not None:
                x0 = np.clip(initial[b, cols], lo, hi)
            elif problem.objective.maximise:  # f = -D is stationary at 0 (a maximum of f): start off it
                x0 = np.clip(np.full(nv, e / {1: nv, 2: np.sqrt(nv), "inf": 1.0}[problem.norm]), lo, hi)
            else:
                x0 = np.zeros(nv)
            p = np.concatenate([problem.obs[b, cols], problem.state[b], a_clean[r], self._row_data(problem.objective, b)])
            args: dict[str, Any] = {"p": p}
            if problem.norm == 1:
                args.update(
                    x0=np.concatenate([x0, np.abs(x0)]),
                    lbx=np.concatenate([lo, np.zeros(nv)]),
                    ubx=np.concatenate([hi, np.full(nv, e)]),
                    lbg=np.concatenate([np.full(2 * nv, -np.inf), np.full(nblocks, -np.inf)]),
                    ubg=np.concatenate([np.zeros(2 * nv), np.full(nblocks, e)]),
                )
            elif problem.norm == 2:
                args.update(x0=x0, lbx=lo, ubx=hi, lbg=np.full(nblocks, -np.inf), ubg=np.full(nblocks, e * e))
            else:
                args.update(x0=x0, lbx=lo, ubx=hi)
            try:
                res = solver(**args)
                st = solver.stats()
                x = np.asarray(res["x"]).reshape(-1)[:nv]
                dx[r, cols] = x
                if initial is not None and np.any(x0) and _in_ball(x0, problem.norm, e, blocks):
                    # a given start is a candidate too: never return a point worse than it
                    f_x = float(objective(x, p)) if np.all(np.isfinite(x)) else np.inf
                    if float(objective(x0, p)) < f_x:
                        dx[r, cols], kept[r] = x0, True
                if opts["method"] == "ipopt":
                    status[r] = _IPOPT_STATUS.get(st.get("return_status", ""), FAILED)
                else:
                    ok = st.get("success", False)
                    status[r] = SOLVED if ok else (MAX_ITER if "Maximum" in str(st.get("return_status")) else FAILED)
                iters[r] = int(st.get("iter_count", 0))
            except RuntimeError:
                status[r] = FAILED
        return dx, status, iters, kept

    def _solve(self, problem: AttackProblem, initial, opts) -> dict[str, Any]:
        if problem.device.type != "cpu":
            raise CmbaError(f"the casadi backend runs on the CPU, and the models are on {problem.device}: use --device cpu")
        if not getattr(problem.team, "exportable", True):
            raise CmbaError("the casadi backend writes the actors as CasADi expressions and needs the engine's MLP "
                            "actors; this team's are other torch modules: use the pgd backend")  # fmt: skip
        B, n = problem.batch, problem.task.n_agents
        if isinstance(problem, VictimSelectionProblem):
            subsets = problem.subsets()
            cands = []
            for sub in subsets:
                dx, st, it, _ = self._solve_rows(problem, np.arange(B), sub, initial, opts)
                mask = np.zeros((B, n), dtype=bool)
                mask[:, list(sub)] = True
                ok = np.all(np.isfinite(dx), axis=1) & (st != FAILED)
                dx = np.where(ok[:, None], dx, 0.0)
                # compare the subsets on feasible points: IPOPT may stop slightly outside the norm ball
                dx = problem.cset.restrict(mask).project(torch.from_numpy(dx)).numpy()
                f = problem.value(dx)
                cands.append((np.where(ok & np.isfinite(f), f, np.inf), dx, st, it, sub))
            f = np.stack([c[0] for c in cands])  # (C, B)
            pick = f.argmin(0)
            dx = np.stack([cands[c][1][b] for b, c in enumerate(pick)])
            status = np.array([cands[c][2][b] for b, c in enumerate(pick)], dtype=object)
            iters = np.array([sum(cc[3][b] for cc in cands) for b in range(B)])
            victims = np.zeros((B, n), dtype=bool)
            for b, c in enumerate(pick):
                victims[b, list(subsets[c])] = True
            extra = {"subset_objective": f.T, "subsets": subsets}
            return {"dx": dx, "status": status, "iterations": iters, "victims": victims, "extra": extra}
        masks = problem.cset.victims.numpy()
        dx = np.zeros((B, problem.task.obs_dim))
        status = np.empty(B, dtype=object)
        iters = np.zeros(B, dtype=np.int64)
        kept = np.zeros(B, dtype=bool)
        for pattern in {tuple(np.flatnonzero(m)) for m in masks}:
            rows = np.flatnonzero((masks == np.isin(np.arange(n), pattern)).all(1))
            d, st, it, kp = self._solve_rows(problem, rows, pattern, initial, opts)
            dx[rows], status[rows], iters[rows], kept[rows] = d, st, it, kp
        extra = {} if initial is None else {"kept_start": kept}  # rows whose given start beat the NLP's answer
        return {"dx": dx, "status": status, "iterations": iters, "extra": extra}
