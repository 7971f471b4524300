"""Branch and bound over an input box: a certified lower bound of ``min_x sum_j w_j (g_j(x) - t_j)^2``.

Each leaf is a sub-box of one row's box. A leaf's bound is the objective bound of the linear
relaxation on it (:func:`~cmba_opt.certify.bounds.linear_bounds`, then the dual of
:func:`~cmba_opt.certify.bounds.objective_lower_bound`); a leaf is split in two along the coordinate
with the largest ``width_i * |g_i|`` (``g`` the dual's input coefficient, the bound's sensitivity),
always the leaves with the lowest bound first. With ``ub`` a row's best known objective (a feasible
point's value), a leaf whose bound reaches ``ub`` cannot hold a better point and is dropped, and the
row's certified bound is

    LB = min(ub, min over its remaining leaves of the leaf bound)

which is valid: the minimiser lies in a remaining leaf (LB <= its bound <= min) or in a dropped one
(min >= that leaf's bound >= ub >= LB). A row stops when ``(ub - LB) <= tol * max(f0 - LB, tiny)``
(its certified gap, :func:`certified_gap`) or the budget ends.
"""

from __future__ import annotations

import time

import torch

from cmba_opt.certify.bounds import linear_bounds, objective_lower_bound
from cmba_opt.certify.chain import Chain, InputSet

MAX_LEAVES = 4096


def certified_gap(ub: torch.Tensor, lb: torch.Tensor, f0: torch.Tensor) -> torch.Tensor:
    """``(f_best - LB) / max(f0 - LB, tiny)``: 0 when the best point is certified optimal, 1 when the
    bound proves nothing beyond ``f0``."""
    tiny = 1e-6 * f0.abs() + 1e-12  # the float32 floor of a decrease, as in cmba gap
    return torch.clamp(ub - lb, min=0) / torch.clamp(f0 - lb, min=0).clamp_min(tiny)


def leaf_bounds(chain: Chain, iset: InputSet, t: torch.Tensor, w: torch.Tensor, dual_steps: int):
    lb = linear_bounds(chain, iset)
    return objective_lower_bound(lb, iset, t, w, steps=dual_steps)


def branch_and_bound(chain: Chain, iset: InputSet, t: torch.Tensor, w: torch.Tensor, ub: torch.Tensor,
                     f0: torch.Tensor, *, tol: float = 1e-3, time_limit: float = 30.0, max_leaves: int = MAX_LEAVES,
                     dual_steps: int = 20, initial: torch.Tensor | None = None) -> dict:  # fmt: skip
    """Certified lower bounds ``(B,)`` of every row (see module docstring), with the leaves each row
    used and whether it reached ``tol``. ``initial``: bounds already known (kept if higher)."""
    B = iset.batch
    start = time.perf_counter()
    rows = torch.arange(B)
    lo, hi = iset.lo.clone(), iset.hi.clone()
    val, g = leaf_bounds(chain, iset, t, w, dual_steps)
    best = torch.minimum(val, ub) if initial is None else torch.maximum(torch.minimum(val, ub), initial)
    leaves_used = torch.ones(B, dtype=torch.long)
    while True:
        # drop leaves that cannot beat ub; the row bound is min(ub, min remaining leaf bound)
        keep = val < ub[rows]
        rows, lo, hi, val, g = rows[keep], lo[keep], hi[keep], val[keep], g[keep]
        row_lb = ub.clone().scatter_reduce(0, rows, val, reduce="amin", include_self=True)
        best = torch.maximum(best, row_lb)
        open_rows = certified_gap(ub, best, f0) > tol
        active = open_rows[rows]
        if not bool(active.any()) or time.perf_counter() - start > time_limit:
            break
        # split the lowest-bound leaves of open rows, as many as the leaf budget allows
        idx = torch.nonzero(active).squeeze(1)
        room = max_leaves - rows.numel()
        if room <= 0:
            break
        if idx.numel() > room:
            idx = idx[torch.argsort(val[idx])[:room]]
        score = (hi[idx] - lo[idx]) * (g[idx].abs() + 1e-12 * (hi[idx] - lo[idx]).amax(-1, keepdim=True))
        dim = score.argmax(-1)
        mid = 0.5 * (lo[idx, dim] + hi[idx, dim])
        lo_a, hi_a = lo[idx].clone(), hi[idx].clone()
        hi_a[torch.arange(idx.numel()), dim] = mid
        lo_b, hi_b = lo[idx].clone(), hi[idx].clone()
        lo_b[torch.arange(idx.numel()), dim] = mid
        c_rows = torch.cat([rows[idx], rows[idx]])
        c_lo, c_hi = torch.cat([lo_a, lo_b]), torch.cat([hi_a, hi_b])
        sub = iset.rows(c_rows).with_box(c_lo, c_hi)
        c_val, c_g = leaf_bounds(chain.rows(c_rows), sub, t[c_rows], w, dual_steps)
        c_val = torch.maximum(c_val, val[idx].repeat(2))  # a child's bound is never below its parent's
        rest = torch.ones(rows.numel(), dtype=torch.bool)
        rest[idx] = False
        rows = torch.cat([rows[rest], c_rows])
        lo, hi = torch.cat([lo[rest], c_lo]), torch.cat([hi[rest], c_hi])
        val, g = torch.cat([val[rest], c_val]), torch.cat([g[rest], c_g])
        leaves_used += torch.bincount(rows[-c_rows.numel() :], minlength=B) // 2
    return {"lower_bound": best, "leaves": leaves_used, "converged": certified_gap(ub, best, f0) <= tol,
            "seconds": time.perf_counter() - start}  # fmt: skip
