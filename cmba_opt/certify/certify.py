"""Certified lower bounds of problems (1)/(2) and (5) on the real networks, per row.

For a fixed victim set (problem (1)/(2)), with ``f(dx)`` the objective, ``ub`` the float64 value at
the best feasible point found (an upper bound of the optimum) and ``f0 = f(0)``, each method gives a
valid lower bound ``LB <= min_{dx in C} f(dx)``:

- ``interval``: interval bounds through the whole chain (:func:`~cmba_opt.certify.bounds.interval_bounds`);
- ``linear``: CROWN-style linear bounds of the whole chain and the dual objective bound;
- ``split`` (relu actors with a tanh output, as the engine's; skipped otherwise): the set's image under the victims' actors is enclosed in a box of their tanh outputs
  ``t`` (linear bounds of the actors), then ``min_t`` over that box of ``f`` as a function of the
  victims' actions is bounded by branch and bound (:mod:`cmba_opt.certify.bab`). The box contains
  every action the set can produce, so ``min_t <= min_dx`` and the bound is valid; branching is over
  ``m`` action dimensions (1-3 per victim on the paper tasks) instead of the 8-42 observation values.
- ``milp`` (after ``split``, on the rows it left open, linf only): the box of the actions is made
  exact per coordinate by MILPs over the actors (:mod:`cmba_opt.certify.milp`), then the branch and
  bound runs again on the smaller box.

The row's bound is the largest of them, its certified gap ``(ub - LB) / max(f0 - LB, tiny)``.
For problem (5), every victim set ``S`` of size ``n_a`` gets its interval ``[LB_S, ub_S]``; the
optimum lies in ``[min_S LB_S, min_S ub_S]``, and a set ``S*`` is certified optimal when
``ub_{S*} <= LB_S`` for every other ``S``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from cmba_opt.certify.bab import branch_and_bound, certified_gap
from cmba_opt.certify.bounds import interval_bounds, interval_objective_bound, linear_bounds, objective_lower_bound
from cmba_opt.certify.chain import Activation, Chain, InputSet, composite_chain, split_at_actions, victim_cols
from cmba_opt.certify.milp import output_range
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem, VictimSelectionProblem

METHODS = ("interval", "linear", "split", "milp")


@dataclass
class Certificate:
    """Per row: ``lower_bound`` (the best valid bound), ``method`` (which gave it), ``upper_bound``
    (float64 objective at the best point given), ``f0``, ``certified_gap``; per method its bounds
    and seconds for the whole batch."""

    lower_bound: np.ndarray
    upper_bound: np.ndarray
    f0: np.ndarray
    method: np.ndarray
    certified_gap: np.ndarray
    bounds: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    converged: np.ndarray | None = None
    leaves: np.ndarray | None = None
    milp: dict | None = None
    unstable: dict[str, np.ndarray] | None = None  # per relu layer of the whole chain: unstable neurons per row


def _objective64(chain: Chain, x: torch.Tensor, t: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (w * (chain.forward(x) - t) ** 2).sum(-1)


def _victim_x(problem: AttackProblem, victims: tuple[int, ...], dx: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(dx, dtype=np.float64)[:, victim_cols(problem, victims)])


def objective64(problem: AttackProblem, victims: tuple[int, ...], dx: np.ndarray) -> np.ndarray:
    """The objective at ``dx`` in float64 on the chain (the function the bounds are about)."""
    chain, _ = composite_chain(problem, victims)
    t, w = _targets(problem)
    return _objective64(chain, _victim_x(problem, victims, dx), t, w).numpy()


def _targets(problem: AttackProblem) -> tuple[torch.Tensor, torch.Tensor]:
    keep = problem.objective.target_weight > 0
    return (torch.as_tensor(problem.objective.target_value[:, keep], dtype=torch.float64),
            torch.as_tensor(problem.objective.target_weight[keep], dtype=torch.float64))  # fmt: skip


def certify_fixed(problem: AttackProblem, victims: tuple[int, ...], best_dx: np.ndarray, *,
                  methods: tuple[str, ...] = METHODS, time_limit: float = 60.0, tol: float = 1e-3,
                  max_leaves: int = 4096, milp_time_limit: float = 5.0) -> Certificate:  # fmt: skip
    """Bounds of problem (1)/(2) with victim set ``victims`` on every row (see module docstring);
    ``best_dx`` ``(B, D)``: the best feasible point known per row (its value is the upper bound).
    ``time_limit``: seconds of branch and bound per pass for the whole batch (``split`` gets a
    quarter of it when ``milp`` follows); ``milp_time_limit``: seconds per MILP."""
    bad = sorted(set(methods) - set(METHODS))
    if bad:
        raise CmbaError(f"certification method {bad[0]!r} is not one of {', '.join(METHODS)}")
    if not problem.cset.is_feasible(torch.as_tensor(best_dx, dtype=torch.float64, device=problem.cset.lo.device),
                                    tol=1e-6).all():  # fmt: skip
        raise CmbaError("the best point given is not feasible for the problem: its value is no upper bound")
    chain, iset = composite_chain(problem, victims)
    t, w = _targets(problem)
    ub = _objective64(chain, _victim_x(problem, victims, best_dx), t, w)
    f0 = _objective64(chain, torch.zeros_like(iset.lo), t, w)
    ub = torch.minimum(ub, f0)
    bounds, seconds = {}, {}
    conv = leaves = milp_stats = unstable = None
    with torch.no_grad():
        if "interval" in methods:
            t0 = time.perf_counter()
            lo, hi, _ = interval_bounds(chain, iset)
            bounds["interval"] = interval_objective_bound(lo, hi, t, w)
            seconds["interval"] = time.perf_counter() - t0
    if "linear" in methods:
        t0 = time.perf_counter()
        lb = linear_bounds(chain, iset)
        bounds["linear"] = objective_lower_bound(lb, iset, t, w)[0]
        seconds["linear"] = time.perf_counter() - t0
        kinds = [op.kind for op in chain.ops if isinstance(op, Activation)]
        cut = kinds.index("tanh") if "tanh" in kinds else len(kinds)
        unstable, n_layer = {}, {"actor": 0, "model": 0}
        for i, (k, (lo_, up_)) in enumerate(zip(kinds, lb.pre)):
            if k == "relu":  # layers named actor.1, actor.2 (the victims' actors), model.1, ... (f_d)
                part = "actor" if i < cut else "model"
                n_layer[part] += 1
                unstable[f"{part}.{n_layer[part]}"] = ((lo_ < 0) & (up_ > 0)).sum(-1).numpy()
    parts = split_at_actions(chain) if "split" in methods else None
    if parts is not None:
        t0 = time.perf_counter()
        actor, model = parts
        a = linear_bounds(actor, iset)
        tset = InputSet(torch.tanh(a.lower), torch.tanh(a.upper), torch.full((iset.batch,), np.inf), "inf",
                        ((0, actor.out_dim),))  # fmt: skip
        known = torch.stack(list(bounds.values())).amax(0) if bounds else None
        # with the MILP pass to follow, the first pass gets a quarter of the time: it settles the easy rows
        first = time_limit / 4 if "milp" in methods and iset.norm == "inf" else time_limit
        res = branch_and_bound(model, tset, t, w, ub, f0, tol=tol, time_limit=first, max_leaves=max_leaves,
                               initial=known)  # fmt: skip
        bounds["split"] = res["lower_bound"]
        conv, leaves = res["converged"].numpy(), res["leaves"].numpy()
        seconds["split"] = time.perf_counter() - t0
        if "milp" in methods and iset.norm == "inf" and not conv.all():
            t0 = time.perf_counter()
            open_rows = torch.as_tensor(np.flatnonzero(~conv))
            sub = iset.rows(open_rows)
            a_lo, a_hi, mstats = output_range(actor.rows(open_rows), sub, [(lo_[open_rows], up_[open_rows]) for lo_, up_ in a.pre],
                                              time_limit=milp_time_limit,
                                              fallback=(a.lower[open_rows], a.upper[open_rows]))  # fmt: skip
            a_lo, a_hi = torch.maximum(a_lo, a.lower[open_rows]), torch.minimum(a_hi, a.upper[open_rows])
            tsub = InputSet(torch.tanh(a_lo), torch.tanh(a_hi), torch.full((open_rows.numel(),), np.inf), "inf",
                            ((0, actor.out_dim),))  # fmt: skip
            res = branch_and_bound(model.rows(open_rows), tsub, t[open_rows], w, ub[open_rows], f0[open_rows], tol=tol,
                                   time_limit=time_limit, max_leaves=max_leaves,
                                   initial=bounds["split"][open_rows])  # fmt: skip
            bounds["milp"] = bounds["split"].clone()
            bounds["milp"][open_rows] = res["lower_bound"]
            conv[open_rows.numpy()] = res["converged"].numpy()
            leaves[open_rows.numpy()] += res["leaves"].numpy()
            seconds["milp"] = time.perf_counter() - t0
            milp_stats = mstats
    if not bounds:
        raise CmbaError("no certification method given")
    names = list(bounds)
    stack = torch.stack([bounds[n] for n in names])
    lbest, which = stack.max(0)
    lbest = torch.minimum(lbest, ub)  # the optimum is at most ub; a bound above it is rounding
    return Certificate(
        lower_bound=lbest.numpy(), upper_bound=ub.numpy(), f0=f0.numpy(),
        method=np.asarray(names)[which.numpy()], certified_gap=certified_gap(ub, lbest, f0).numpy(),
        bounds={n: b.detach().numpy() for n, b in bounds.items()}, seconds=seconds, converged=conv, leaves=leaves,
        milp=milp_stats, unstable=unstable,
    )  # fmt: skip


def check_certifiable(problem: AttackProblem) -> None:
    """Raise the one-line reason why ``problem`` cannot be bounded (a team or model that is not the
    engine's MLPs, a horizon), before anything is computed for it."""
    victims = tuple(int(i) for i in np.flatnonzero(problem.cset.victims[0].cpu().numpy()))
    composite_chain(problem, victims[:1] or (0,))


def certify_selection(problem: VictimSelectionProblem, best_dx_per_set: dict[tuple[int, ...], np.ndarray],
                      **kwargs) -> dict:  # fmt: skip
    """Problem (5): a :class:`Certificate` per victim set (``best_dx_per_set[S]`` its best point), the
    certified interval of the optimum per row, and the set certified optimal where one is."""
    sets = problem.subsets()
    missing = [S for S in sets if S not in best_dx_per_set]
    if missing:
        raise CmbaError(f"no best point given for victim set {missing[0]}")
    certs = {S: certify_fixed(problem.restricted(S), S, best_dx_per_set[S], **kwargs) for S in sets}
    lb = np.stack([certs[S].lower_bound for S in sets])  # (n_sets, B)
    ub = np.stack([certs[S].upper_bound for S in sets])
    best = ub.argmin(0)
    others_lb = np.where(np.eye(len(sets), dtype=bool)[best].T, np.inf, lb).min(0)
    certified = ub[best, np.arange(problem.batch)] <= others_lb
    return {"sets": sets, "certificates": certs, "lower_bound": lb.min(0), "upper_bound": ub.min(0),
            "best_set": best, "best_set_certified": certified}  # fmt: skip
