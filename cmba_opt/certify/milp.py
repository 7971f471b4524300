"""Exact ranges of a ReLU network's outputs over a box by mixed-integer linear programming.

For a :class:`~cmba_opt.certify.chain.Chain` of affine maps and ReLUs (the victims' actors up to
their tanh) with pre-activation bounds ``l <= z <= u`` over the box (from
:func:`~cmba_opt.certify.bounds.linear_bounds`), every neuron ``h = relu(z)`` is

- stable inactive (``u <= 0``): ``h = 0``; stable active (``l >= 0``): ``h = z``;
- unstable: ``h >= 0, h >= z, h <= u delta, h <= z - l (1 - delta)``, ``delta in {0, 1}``
  (the big-M form with the tightened bounds as M; exact for ``delta`` binary),

and ``min / max_x c . g(x)`` over the box is a MILP, solved by HiGHS (``scipy.optimize.milp``) under a
time limit. Its dual bound is a valid bound at any time, so the range returned is sound even when a
solve stops early; it is widened by the solver's feasibility tolerance (1e-6 relative).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.optimize import Bounds, LinearConstraint, milp

from cmba_opt.certify.chain import Activation, Affine, Chain, InputSet
from cmba_opt.errors import CmbaError
from cmba_opt.quiet import quiet_c_stream

SLACK = 1e-6


def _model(chain: Chain, row: int, lo: np.ndarray, hi: np.ndarray, pre: list):
    """Variables ``[x, h_1, delta_1, ..., h_L, delta_L]``: the sparse constraint matrix with its row
    bounds, the variable bounds, integrality, the last hidden layer's indices and the output map."""
    if any(isinstance(op, Activation) and op.kind != "relu" for op in chain.ops):
        raise CmbaError("the MILP range needs a ReLU chain (the actors before their tanh)")
    d = lo.size
    var_lo, var_hi, integ = [lo], [hi], [np.zeros(d)]
    blocks_r, blocks_c, blocks_v, row_lo, row_hi = [], [], [], [], []
    nrow, n = 0, d
    prev = np.arange(d)
    acts = iter(pre)
    for k in range(0, len(chain.ops) - 1, 2):
        aff: Affine = chain.ops[k]
        W, b = aff.weight.numpy(), aff.bias[row].numpy()
        l_, u_ = (t[row].numpy() for t in next(acts))
        width = W.shape[0]
        h = np.arange(n, n + width)
        act = l_ >= 0
        uns = (l_ < 0) & (u_ > 0)
        nu = int(uns.sum())
        dl = np.arange(n + width, n + width + nu)  # the unstable neurons' binaries
        n += width + nu
        var_lo += [np.zeros(width), np.zeros(nu)]
        var_hi += [np.maximum(u_, 0.0) * (act | uns), np.ones(nu)]
        integ += [np.zeros(width), np.ones(nu)]

        def add(neurons, extra_cols, extra_vals, lo_b, hi_b, with_w=True, W=W, prev=prev):
            nonlocal nrow
            r = np.arange(nrow, nrow + neurons.size)
            if with_w:
                Wn = W[neurons]
                rr, cc = np.nonzero(Wn)
                blocks_r.append(r[rr])
                blocks_c.append(prev[cc])
                blocks_v.append(Wn[rr, cc])
            for cols, vals in zip(extra_cols, extra_vals):
                blocks_r.append(r)
                blocks_c.append(cols)
                blocks_v.append(vals)
            row_lo.append(lo_b)
            row_hi.append(hi_b)
            nrow += neurons.size

        ia, iu = np.flatnonzero(act), np.flatnonzero(uns)
        add(ia, [h[ia]], [-np.ones(ia.size)], -b[ia], -b[ia])  # h = W x + b
        add(iu, [h[iu]], [-np.ones(nu)], np.full(nu, -np.inf), -b[iu])  # h >= W x + b
        add(iu, [h[iu], dl], [-np.ones(nu), l_[iu]], l_[iu] - b[iu], np.full(nu, np.inf))  # h <= Wx+b-l(1-d)
        add(iu, [h[iu], dl], [np.ones(nu), -u_[iu]], np.full(nu, -np.inf), np.zeros(nu), with_w=False)  # h <= u d
        prev = h
    A = sp.csr_matrix((np.concatenate(blocks_v), (np.concatenate(blocks_r), np.concatenate(blocks_c))),
                      shape=(nrow, n))  # fmt: skip
    last: Affine = chain.ops[-1]
    return (A, np.concatenate(row_lo), np.concatenate(row_hi), np.concatenate(var_lo), np.concatenate(var_hi),
            np.concatenate(integ), prev, last.weight.numpy(), last.bias[row].numpy())  # fmt: skip


def output_range(chain: Chain, iset: InputSet, pre: list, time_limit: float = 10.0,
                 fallback: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:  # fmt: skip
    """Valid ``(lower, upper)`` ``(B, m)`` of the chain's outputs over the box (see module docstring),
    and counts: MILPs solved to optimality, stopped at the limit with a dual bound, stopped without
    one (their bound is ``fallback``'s, e.g. the linear bounds; without it that is an error), and the
    binaries per row."""
    if iset.norm != "inf":
        raise CmbaError("the MILP range is implemented for the linf box")
    B, m = iset.batch, chain.out_dim
    lower = torch.empty(B, m, dtype=torch.float64)
    upper = torch.empty(B, m, dtype=torch.float64)
    stats = {"optimal": 0, "time_limit": 0, "no_bound": 0, "binaries": []}
    for r in range(B):
        A, rl, rh, vl, vh, integ, last_h, W, b = _model(chain, r, iset.lo[r].numpy(), iset.hi[r].numpy(), pre)
        stats["binaries"].append(int(integ.sum()))
        cons = [LinearConstraint(A, rl, rh)] if A.shape[0] else []
        for j in range(m):
            for sign in (1.0, -1.0):
                c = np.zeros(A.shape[1])
                c[last_h] = sign * W[j]
                with quiet_c_stream("stdout"):  # HiGHS prints internal messages to fd 1
                    res = milp(c, integrality=integ, bounds=Bounds(vl, vh), constraints=cons,
                               options={"time_limit": time_limit, "mip_rel_gap": 1e-4})  # fmt: skip
                if res.status == 0:
                    stats["optimal"] += 1
                    bound = res.mip_dual_bound if res.mip_dual_bound is not None else res.fun
                    bound = min(bound, res.fun)
                elif res.mip_dual_bound is not None and np.isfinite(res.mip_dual_bound):
                    stats["time_limit"] += 1
                    bound = res.mip_dual_bound
                elif fallback is not None:
                    stats["no_bound"] += 1
                    (lower if sign > 0 else upper)[r, j] = fallback[0 if sign > 0 else 1][r, j]
                    continue
                else:
                    raise CmbaError(f"the MILP of row {r} gave no bound ({res.message}); give it more time")
                bound = bound - SLACK * (1 + abs(bound))  # a bound of sign * (W h) from below
                if sign > 0:
                    lower[r, j] = bound + b[j]
                else:
                    upper[r, j] = -bound + b[j]
    return lower, upper, stats
