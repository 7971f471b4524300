"""Sound bounds of a :class:`~cmba_opt.certify.chain.Chain` over an input set, and from them a lower
bound of the attack objective ``d(x) = sum_j w_j (g_j(x) - t_j)^2`` (problem (1)/(2)).

**Interval bounds** (IBP): ``[l, u]`` pushed through each affine map by the signs of the weights and
through each monotone activation elementwise.

**Linear relaxations** (DeepPoly / CROWN): every activation ``y = phi(z)`` with pre-activation
bounds ``l <= z <= u`` is enclosed by two lines, ``al z + bl <= phi(z) <= au z + bu`` on ``[l, u]``:

- relu: stable neurons are exact (``u <= 0``: 0; ``l >= 0``: ``z``); an unstable one gets the chord
  ``u (z - l) / (u - l)`` above and ``a z`` below, ``a = 1`` if ``u > -l`` else 0 (CROWN's choice).
- tanh: the chord slope ``k = (tanh u - tanh l) / (u - l)`` on both sides, offsets the exact extremes
  of ``tanh z - k z`` over ``[l, u]`` (at the ends or where ``tanh' z = k``, i.e.
  ``tanh z = +-sqrt(1 - k)``); on a convex or concave piece one side is the chord itself.

Intermediate pre-activation bounds come from a forward pass of linear bounds in terms of the input
(``A_l x + c_l <= z <= A_u x + c_u``, cheap because the victims' observation is small), intersected
with IBP. The outputs get a backward (CROWN) pass that picks each relaxation by the sign of its
coefficient, giving ``a_l,j x + c_l,j <= g_j(x) <= a_u,j x + c_u,j`` on the set.

**Objective bound.** With those, ``min_x d(x) >= min_{x in X, y} sum_j w_j (y_j - t_j)^2`` s.t.
``a_l x + c_l <= y <= a_u x + c_u`` and ``lower <= y <= upper`` (the output interval), a convex QP.
Dualising the linear constraints with multipliers ``mu_l, mu_u >= 0`` gives the closed form
(``nu = mu_u - mu_l``, ``g = A_l^T mu_l - A_u^T mu_u``, ``y* = clip(t - nu / (2 w), lower, upper)``)

    q(mu) = sum_j (w_j (y*_j - t_j)^2 + nu_j y*_j) + mu_l . c_l - mu_u . c_u + min_{x in X} g . x,

and every ``mu >= 0`` gives a valid lower bound (weak duality), so the bound is sound whatever the
ascent reaches; it starts at the multipliers of the interval bound (so it is never looser) and
ascends by projected Adam with a step decaying from 0.1 to 0.001 (in units of the multipliers' scale); the result is at least the interval bound of the output interval. All arithmetic is float64 on the float32 weights: the bound holds for the
exact function of those weights; the attack evaluates it in float32 (relative error ~1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cmba_opt.certify.chain import Affine, Chain, InputSet

DUAL_STEPS = 150


@dataclass(frozen=True)
class LinearBounds:
    """``A_l x + c_l <= g(x) <= A_u x + c_u`` on the set; ``A`` ``(B, k, d)``, ``c`` ``(B, k)``; with
    the concrete output interval ``[lower, upper]`` and the pre-activation bounds of every
    activation (``pre``: one ``(l, u)`` pair per :class:`Activation`)."""

    A_l: torch.Tensor
    c_l: torch.Tensor
    A_u: torch.Tensor
    c_u: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    pre: tuple[tuple[torch.Tensor, torch.Tensor], ...]


def _act(kind: str, z: torch.Tensor) -> torch.Tensor:
    return torch.relu(z) if kind == "relu" else torch.tanh(z)


def interval_bounds(chain: Chain, iset: InputSet) -> tuple[torch.Tensor, torch.Tensor, list]:
    """IBP: the output interval and each activation's pre-activation interval."""
    lo, hi = iset.lo.to(torch.float64), iset.hi.to(torch.float64)
    pre = []
    for op in chain.ops:
        if isinstance(op, Affine):
            Wp, Wn = torch.clamp(op.weight, min=0), torch.clamp(op.weight, max=0)
            lo, hi = lo @ Wp.T + hi @ Wn.T + op.bias, hi @ Wp.T + lo @ Wn.T + op.bias
        else:
            pre.append((lo, hi))
            lo, hi = _act(op.kind, lo), _act(op.kind, hi)
    return lo, hi, pre


def relaxation(kind: str, l: torch.Tensor, u: torch.Tensor):  # noqa: E741 (l, u: the bounds)
    """``(al, bl, au, bu)`` with ``al z + bl <= phi(z) <= au z + bu`` for ``l <= z <= u`` (see module
    docstring); slopes are >= 0 since both activations are monotone."""
    if kind == "relu":
        unstable = (l < 0) & (u > 0)
        active = l >= 0
        width = torch.where(unstable, u - l, torch.ones_like(u))
        au = torch.where(unstable, u / width, active.to(u.dtype))
        bu = torch.where(unstable, -u * l / width, torch.zeros_like(u))
        al = torch.where(unstable, (u > -l).to(u.dtype), active.to(u.dtype))
        return al, torch.zeros_like(u), au, bu
    tl, tu = torch.tanh(l), torch.tanh(u)
    width = u - l
    thin = width < 1e-9
    k = torch.where(thin, torch.zeros_like(u), (tu - tl) / torch.where(thin, torch.ones_like(width), width))
    k = torch.clamp(k, 0.0, 1.0)
    h_l, h_u = tl - k * l, tu - k * u
    lo_h, hi_h = torch.minimum(h_l, h_u), torch.maximum(h_l, h_u)
    r = torch.sqrt(torch.clamp(1.0 - k, min=0.0))
    for sign in (1.0, -1.0):  # stationary points of tanh(z) - k z: tanh z = +-sqrt(1 - k)
        zs = torch.atanh(torch.clamp(sign * r, -1 + 1e-15, 1 - 1e-15))
        inside = (zs > l) & (zs < u) & ~thin
        hz = sign * r - k * zs
        lo_h = torch.where(inside, torch.minimum(lo_h, hz), lo_h)
        hi_h = torch.where(inside, torch.maximum(hi_h, hz), hi_h)
    # thin intervals: tanh is monotone, so [tanh l, tanh u] with slope 0 is exact enough and sound
    return k, lo_h, k, hi_h


def _left(W: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """``W @ A[n]`` for every ``n``: ``W`` ``(o, i)``, ``A`` ``(N, i, d)`` -> ``(N, o, d)`` as one GEMM
    (a broadcast batched matmul with a small ``d`` runs N tiny products, tens of times slower)."""
    N, i, d = A.shape
    return (W @ A.transpose(0, 1).reshape(i, N * d)).reshape(-1, N, d).transpose(0, 1)


def _right(L: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """``L[n] @ W`` for every ``n``: ``L`` ``(N, k, o)``, ``W`` ``(o, i)`` -> ``(N, k, i)`` as one GEMM."""
    N, k, o = L.shape
    return (L.reshape(N * k, o) @ W).reshape(N, k, -1)


def _forward(chain: Chain, iset: InputSet, backward_width: int = 0):
    """Forward linear bounds of every pre-activation, intersected with IBP; a pre-activation layer of
    at most ``backward_width`` neurons is also bounded by a backward pass (full CROWN), which picks
    each earlier relaxation by the sign of its coefficient and is usually much tighter."""
    B, d = iset.lo.shape
    eye = torch.eye(d, dtype=torch.float64).expand(B, d, d)
    Al = Au = eye
    cl = cu = torch.zeros(B, d, dtype=torch.float64)
    lo, hi = iset.lo.to(torch.float64), iset.hi.to(torch.float64)
    pre, relax = [], []
    for i, op in enumerate(chain.ops):
        if isinstance(op, Affine):
            Wp, Wn = torch.clamp(op.weight, min=0), torch.clamp(op.weight, max=0)
            Al, Au = _left(Wp, Al) + _left(Wn, Au), _left(Wp, Au) + _left(Wn, Al)
            cl, cu = cl @ Wp.T + cu @ Wn.T + op.bias, cu @ Wp.T + cl @ Wn.T + op.bias
            lo, hi = lo @ Wp.T + hi @ Wn.T + op.bias, hi @ Wp.T + lo @ Wn.T + op.bias
            lo = torch.maximum(lo, iset.min_linear(Al, cl))
            hi = torch.minimum(hi, -iset.min_linear(-Au, -cu))
            if relax and op.weight.shape[0] <= backward_width:
                W = op.weight.expand(B, -1, -1)
                A_b, c_b = _backward(chain.ops[:i], relax, W, op.bias.clone())
                lo = torch.maximum(lo, iset.min_linear(A_b, c_b))
                A_b, c_b = _backward(chain.ops[:i], relax, -W, -op.bias)
                hi = torch.minimum(hi, -iset.min_linear(A_b, c_b))
        else:
            pre.append((lo, hi))
            al, bl, au, bu = relaxation(op.kind, lo, hi)
            relax.append((al, bl, au, bu))
            Al, cl = al.unsqueeze(-1) * Al, al * cl + bl
            Au, cu = au.unsqueeze(-1) * Au, au * cu + bu
            lo, hi = _act(op.kind, lo), _act(op.kind, hi)
    return pre, relax, (Al, cl, Au, cu, lo, hi)


def _backward(ops: tuple, relax: list, Lam: torch.Tensor, const: torch.Tensor):
    """Back-substitute ``Lam h + const`` (``Lam`` ``(B, k, n)`` on the output ``h`` of ``ops``, the ops
    before some affine map, whose activations relax ``relax``) to a lower bound ``A x + c``."""
    acts = iter(reversed(relax))
    for op in reversed(ops):
        if isinstance(op, Affine):
            const = const + (Lam * op.bias.unsqueeze(1)).sum(-1)
            Lam = _right(Lam, op.weight)
        else:
            al, bl, au, bu = next(acts)
            Lp, Ln = torch.clamp(Lam, min=0), torch.clamp(Lam, max=0)
            const = const + (Lp * bl.unsqueeze(1)).sum(-1) + (Ln * bu.unsqueeze(1)).sum(-1)
            Lam = Lp * al.unsqueeze(1) + Ln * au.unsqueeze(1)
    return Lam, const


def linear_bounds(chain: Chain, iset: InputSet, backward_width: int = 0) -> LinearBounds:
    """Forward intermediate bounds (backward too for layers of at most ``backward_width`` neurons),
    backward (CROWN) output bounds; see module docstring."""
    pre, relax, (_, _, _, _, lo_f, hi_f) = _forward(chain, iset, backward_width)
    last = chain.ops[-1]
    B = iset.batch
    W = last.weight.expand(B, -1, -1)
    A_l, c_l = _backward(chain.ops[:-1], relax, W, last.bias.clone())
    A_u, c_u = _backward(chain.ops[:-1], relax, -W, -last.bias)
    A_u, c_u = -A_u, -c_u
    # the output interval: the best of the backward bounds and the forward pass's (its last op is this affine)
    lower = torch.maximum(iset.min_linear(A_l, c_l), lo_f)
    upper = torch.minimum(-iset.min_linear(-A_u, -c_u), hi_f)
    return LinearBounds(A_l, c_l, A_u, c_u, lower, upper, tuple(pre))


def interval_objective_bound(
    lower: torch.Tensor, upper: torch.Tensor, t: torch.Tensor, w: torch.Tensor
) -> torch.Tensor:
    """``sum_j w_j dist(t_j, [lower_j, upper_j])^2``: the objective's lower bound from output intervals."""
    gap = torch.clamp(lower - t, min=0) + torch.clamp(t - upper, min=0)
    return (w * gap**2).sum(-1)


def dual_value(mu_l, mu_u, lb: LinearBounds, iset: InputSet, t, w) -> tuple[torch.Tensor, torch.Tensor]:
    """``q(mu)`` of the module docstring, ``(B,)``, and the input coefficient ``g`` ``(B, d)``. The
    inner minimum over ``y`` also keeps ``y`` in the output interval ``[lower, upper]`` (a valid
    constraint too): ``y* = clip(t - nu / (2 w), lower, upper)``."""
    nu = mu_u - mu_l
    g = (mu_l.unsqueeze(-1) * lb.A_l).sum(1) - (mu_u.unsqueeze(-1) * lb.A_u).sum(1)
    y = torch.minimum(torch.maximum(t - nu / (2 * w), lb.lower), torch.maximum(lb.upper, lb.lower))
    q = (w * (y - t) ** 2 + nu * y).sum(-1) + (mu_l * lb.c_l).sum(-1) - (mu_u * lb.c_u).sum(-1)
    q = q + iset.min_linear(g.unsqueeze(1), torch.zeros_like(q).unsqueeze(1)).squeeze(1)
    return q, g


def objective_lower_bound(lb: LinearBounds, iset: InputSet, t: torch.Tensor, w: torch.Tensor,
                          steps: int = DUAL_STEPS) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """A valid lower bound of ``min_x sum_j w_j (g_j(x) - t_j)^2`` over the set, ``(B,)``, by the dual
    of the module docstring, and the input coefficient ``g`` at the best multipliers (the bound's
    sensitivity to each input coordinate, used to choose splits). ``t`` ``(B, k)``, ``w`` ``(k,)``
    with ``w > 0`` (coordinates of weight 0 do not enter the objective: drop them first)."""
    t = t.to(torch.float64)
    w = w.to(torch.float64).expand_as(t)
    # the interval bound's multipliers: mu_l = 2 w (lower - t)_+, mu_u = 2 w (t - upper)_+
    mu_l0 = 2 * w * torch.clamp(lb.lower - t, min=0)
    mu_u0 = 2 * w * torch.clamp(t - lb.upper, min=0)
    best, g_best = dual_value(mu_l0, mu_u0, lb, iset, t, w)
    # the output interval may be tighter than the linear functions' (it also holds the forward pass's)
    best = torch.maximum(best, interval_objective_bound(lb.lower, lb.upper, t, w))
    scale = (mu_l0 + mu_u0).amax(-1, keepdim=True).clamp_min(1e-3) + 2 * w * (lb.upper - lb.lower).abs()
    raw = torch.stack([mu_l0, mu_u0]).div(scale).clone().requires_grad_(True)
    with torch.enable_grad():  # the ascent differentiates q, also when called under no_grad
        opt = torch.optim.Adam([raw], lr=0.1)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.01 ** (k / max(steps, 1)))  # 0.1 -> 0.001
        for _ in range(steps):
            q, g = dual_value(raw[0] * scale, raw[1] * scale, lb, iset, t, w)
            with torch.no_grad():
                better = q > best
                best = torch.where(better, q, best)
                g_best = torch.where(better.unsqueeze(-1), g, g_best)
            opt.zero_grad()
            (-q.sum()).backward()
            opt.step()
            with torch.no_grad():
                raw.clamp_(min=0)  # the projection onto mu >= 0 (a clamp in the graph would freeze mu at 0)
            sched.step()
    return best.detach(), g_best.detach()
