"""The constraint set C_t^p of the attack problems (paper eq. (2)) and its exact projection.

    C = { dx : ||dx||_p <= eps,  lo <= dx <= hi }      (per batch row)

with ``lo = l - o`` and ``hi = u - o`` the observation box moved to the perturbation, and the victim
mask folded into the box: a coordinate of a non-victim agent has ``lo = hi = 0``. The box is
widened to contain 0 (``lo <= 0 <= hi``) so the clean observation is always feasible even when it
lies outside the data-derived bounds (see :mod:`cmba_opt.tasks`).

**Budget.** ``budget="shared"`` (the default) bounds the norm of the whole perturbation of all
victims together, ``||(dx_1, ..., dx_n)||_p <= eps``: the paper's "total noise budget is fixed"
(Table 2). ``budget="per_agent"`` bounds each agent's block separately, ``||dx_i||_p <= eps``. For
p = inf the two coincide.

**Projection** ``proj_C(y) = argmin_{x in C} ||x - y||_2^2``, exact for each p:

- p = inf: the ball is a box, so ``proj = clip(y, max(lo, -eps), min(hi, eps))``.
- p = 2: KKT gives ``x(lam) = clip(y / (1 + lam), lo, hi)``; if ``||clip(y, lo, hi)||_2 <= eps`` then
  ``lam = 0``, else ``lam > 0`` solves ``||x(lam)||_2 = eps``, found by bisection on
  ``[0, ||y||_2 / eps]`` (``||x(lam)||`` is non-increasing in ``lam``).
- p = 1: ``x(lam) = clip(sign(y) max(|y| - lam, 0), lo, hi)`` (soft-thresholding, then the box,
  which is exact because the box contains 0), with ``lam`` found exactly by sorting: with
  ``a = |y|`` and ``c`` the box's room on the side of ``y`` (``hi`` where ``y >= 0``, else ``-lo``),
  ``g(lam) = ||x(lam)||_1 = sum_i clip(a_i - lam, 0, c_i)`` is piecewise linear and non-increasing,
  with slope ``-#{i : (a_i - c_i)_+ < lam < a_i}``; its 2D breakpoints ``(a_i - c_i)_+`` and
  ``a_i`` are sorted once, ``g`` at every breakpoint follows from a cumulative sum, and ``lam`` is
  the linear interpolation on the one segment where ``g`` crosses ``eps`` (O(D log D) per row,
  against the 64 full passes of a bisection: the l1 projection dominated the l1 solves' cost).

Columns that no row can move (``lo = hi = 0``: the agents outside the victim set) are left out of
the l1 and l2 computations; they are 0 in the result. Bisection runs in float64 for a fixed number
of halvings (enough to reach machine precision) and returns the feasible end of the bracket; the
sorted l1 solve is exact up to rounding. Either result exceeds the budget by rounding at most
(``FEAS_TOL`` is the check's tolerance). This is never box-then-ball and never radial rescaling.

The sorted solve moved no stored cell: its answers are within 1e-14 of the bisection's, which the
float32 observations the actors see absorb; on one computation path, 5 of Table 2's l1 cells (cMBA
on 1 and 4 fixed victims, learned selection, both projected noise baselines; 4 episodes x 1000
steps) gave bit-identical returns and objectives with either projection (``docs/solvers.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from cmba_opt.errors import CmbaError

Norm = Literal[1, 2, "inf"]
BISECTION_STEPS = 64
FEAS_TOL = 1e-9


def parse_norm(p: object) -> Norm:
    """Accept 1, 2, inf in the spellings users type (``1``, ``"2"``, ``"inf"``, ``np.inf``)."""
    if isinstance(p, str):
        s = p.strip().lower()
        if s in ("inf", "linf", "infinity"):
            return "inf"
        if s in ("1", "l1"):
            return 1
        if s in ("2", "l2"):
            return 2
    elif isinstance(p, (int, float, np.integer, np.floating)) and not isinstance(p, bool):
        if p == np.inf:
            return "inf"
        if p == 1:
            return 1
        if p == 2:
            return 2
    raise CmbaError(f"norm {p!r} is not supported: use 1, 2 or inf")


def check_eps(eps: object) -> float:
    try:
        e = float(eps)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise CmbaError(f"eps {eps!r} is not a number; give a budget eps >= 0") from None
    if not np.isfinite(e) or e < 0:
        raise CmbaError(f"eps must be a finite number >= 0, got {eps!r}")
    return e


def lp_norm(x: torch.Tensor, p: Norm) -> torch.Tensor:
    """Row-wise ``||x||_p`` over the last dimension."""
    if p == "inf":
        return x.abs().amax(dim=-1) if x.shape[-1] else x.new_zeros(x.shape[:-1])
    if p == 1:
        return x.abs().sum(dim=-1)
    return torch.linalg.vector_norm(x, dim=-1)


def argsort_rows(t: torch.Tensor) -> torch.Tensor:
    """Row-wise ascending argsort of a 2-d tensor; numpy's on the CPU (about 6x faster than ``torch.sort`` there)."""
    if t.device.type == "cpu":
        return torch.from_numpy(np.argsort(t.detach().numpy(), axis=-1))
    return torch.argsort(t, dim=-1)


def sort_rows(t: torch.Tensor) -> torch.Tensor:
    """Row-wise ascending sort of a 2-d tensor (the values, bit-equal to ``torch.sort``'s); numpy's on the CPU."""
    if t.device.type == "cpu":
        return torch.from_numpy(np.sort(t.detach().numpy(), axis=-1))
    return torch.sort(t, dim=-1).values


def _l1_threshold(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """The soft threshold ``lam >= 0`` with ``||clip(soft(y, lam), lo, hi)||_1 = eps``, exactly, by sorting the
    breakpoints of the piecewise linear norm (rows whose clipped ``y`` is inside the ball get a meaningless value)."""
    a = y.abs()
    room = torch.where(y >= 0, hi, -lo)
    t = torch.cat([torch.clamp(a - room, min=0.0), a], dim=-1)  # where each |x_i| starts / stops decreasing
    order = argsort_rows(t)
    t = t.gather(-1, order)
    turn = torch.cat([torch.full_like(a, -1.0), torch.ones_like(a)], dim=-1).gather(-1, order)
    slope = torch.cumsum(turn, dim=-1)  # slope of g on (t_k, t_k+1): minus the number of moving coordinates
    g0 = torch.minimum(a, room).sum(dim=-1, keepdim=True)
    g = torch.cat([g0, g0 + torch.cumsum(slope[:, :-1] * (t[:, 1:] - t[:, :-1]), dim=-1)], dim=-1)
    e = eps.unsqueeze(-1)
    k = torch.clamp((g > e).sum(dim=-1, keepdim=True) - 1, 0, t.shape[-1] - 2)  # g is non-increasing
    # the segment after the last breakpoint with g > eps ends at or below eps, so at least one coordinate moves
    lam = t.gather(-1, k) + (g.gather(-1, k) - e) / torch.clamp(-slope.gather(-1, k), min=1.0)
    return lam.squeeze(-1)


def bisect_projection(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, eps: torch.Tensor, p: Norm) -> torch.Tensor:
    """The projection onto ``{||x||_p <= eps} ∩ [lo, hi]`` for p = 1 or 2 by bisection on the multiplier ``lam``
    (the module docstring's ``x(lam)``), ``BISECTION_STEPS`` halvings, the feasible end of the bracket returned:
    the l2 projection, and for l1 the slower solve the sorted one replaced (its benchmark baseline and check).
    Rows whose clipped ``y`` is inside the ball are not special-cased (they come out within rounding of it)."""
    if p == 2:

        def x_of(lam: torch.Tensor) -> torch.Tensor:
            return torch.minimum(torch.maximum(y / (1.0 + lam.unsqueeze(-1)), lo), hi)

        lam_hi = torch.clamp(lp_norm(y, 2) / torch.clamp(eps, min=1e-300), min=0.0)
    elif p == 1:

        def x_of(lam: torch.Tensor) -> torch.Tensor:
            st = torch.sign(y) * torch.clamp(y.abs() - lam.unsqueeze(-1), min=0.0)
            return torch.minimum(torch.maximum(st, lo), hi)

        lam_hi = y.abs().amax(dim=-1)
    else:
        raise CmbaError(f"bisection projects onto l1 or l2 balls, not l{p}")
    lam_lo = torch.zeros_like(lam_hi)
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lam_lo + lam_hi)
        over = lp_norm(x_of(mid), p) > eps
        lam_lo = torch.where(over, mid, lam_lo)
        lam_hi = torch.where(over, lam_hi, mid)
    return x_of(lam_hi)


def _project_block(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, eps: torch.Tensor, p: Norm) -> torch.Tensor:
    """Exact projection of each row of ``y`` onto ``{||x||_p <= eps} ∩ [lo, hi]`` (``lo <= 0 <= hi``)."""
    e = eps.unsqueeze(-1)
    if p == "inf":
        return torch.minimum(torch.maximum(y, torch.maximum(lo, -e)), torch.minimum(hi, e))
    free = ((lo < 0) | (hi > 0)).any(dim=0)
    if not bool(free.all()):  # columns no row can move are 0; solve on the others
        x = torch.zeros_like(y)
        if bool(free.any()):
            x[:, free] = _project_block(y[:, free], lo[:, free], hi[:, free], eps, p)
        return x
    x0 = torch.minimum(torch.maximum(y, lo), hi)
    inside = lp_norm(x0, p) <= eps
    if bool(inside.all()):
        return x0
    if p == 1:
        lam = _l1_threshold(y, lo, hi, eps)
        x = torch.minimum(torch.maximum(torch.sign(y) * torch.clamp(y.abs() - lam.unsqueeze(-1), min=0.0), lo), hi)
    else:
        x = bisect_projection(y, lo, hi, eps, p)
    x = torch.where(inside.unsqueeze(-1), x0, x)
    # eps == 0 rows: the only feasible point is 0
    return torch.where((eps <= 0).unsqueeze(-1), torch.zeros_like(x), x)


@dataclass(frozen=True)
class ConstraintSet:
    """``{dx : ||dx||_p <= eps, lo <= dx <= hi}`` per batch row, with the victim mask in the box.

    ``lo``/``hi`` are ``(B, D)`` float64 tensors with ``lo <= 0 <= hi``; ``eps`` is ``(B,)``;
    ``groups`` gives each column's agent index (used by ``budget="per_agent"`` and the mask).
    """

    norm: Norm
    eps: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    groups: tuple[tuple[int, int], ...]
    victims: torch.Tensor  # (B, n) bool
    budget: Literal["shared", "per_agent"] = "shared"

    @staticmethod
    def build(
        obs: np.ndarray | torch.Tensor,
        obs_low: np.ndarray | torch.Tensor,
        obs_high: np.ndarray | torch.Tensor,
        eps: float | np.ndarray | torch.Tensor,
        norm: object,
        victims: np.ndarray | torch.Tensor,
        obs_dims: tuple[int, ...],
        budget: str = "shared",
    ) -> ConstraintSet:
        """The set for observations ``obs`` ``(B, D)``, bounds ``(D,)``, victim mask ``(B, n)``."""
        p = parse_norm(norm)
        if budget not in ("shared", "per_agent"):
            raise CmbaError(f"budget {budget!r} is not 'shared' or 'per_agent'")
        o = torch.as_tensor(np.asarray(obs) if not torch.is_tensor(obs) else obs, dtype=torch.float64)
        if o.ndim != 2 or o.shape[1] != sum(obs_dims):
            raise CmbaError(f"observations have shape {tuple(o.shape)}, expected (B, {sum(obs_dims)})")
        B = o.shape[0]
        lo_b = torch.as_tensor(np.asarray(obs_low), dtype=torch.float64).reshape(1, -1)
        hi_b = torch.as_tensor(np.asarray(obs_high), dtype=torch.float64).reshape(1, -1)
        if lo_b.shape[1] != o.shape[1] or hi_b.shape[1] != o.shape[1]:
            raise CmbaError(f"observation bounds have {lo_b.shape[1]} entries, expected {o.shape[1]}")
        e = torch.as_tensor(np.asarray(eps, dtype=np.float64) if not torch.is_tensor(eps) else eps, dtype=torch.float64)
        e = e.reshape(-1)
        if e.numel() == 1:
            e = e.expand(B).clone()
        if e.shape != (B,):
            raise CmbaError(f"eps must be a scalar or one value per batch row ({B}), got shape {tuple(e.shape)}")
        if not bool(torch.isfinite(e).all()) or bool((e < 0).any()):
            raise CmbaError(f"eps must be finite and >= 0, got min {float(e.min()):g}")
        v = torch.as_tensor(np.array(victims, dtype=bool) if not torch.is_tensor(victims) else victims, dtype=torch.bool)
        if v.ndim == 1:
            v = v.unsqueeze(0).expand(B, -1)
        if v.shape != (B, len(obs_dims)):
            raise CmbaError(f"victim mask has shape {tuple(v.shape)}, expected ({B}, {len(obs_dims)})")
        cols = torch.repeat_interleave(v, torch.as_tensor(obs_dims), dim=1)
        lo = torch.clamp(lo_b - o, max=0.0)
        hi = torch.clamp(hi_b - o, min=0.0)
        zero = torch.zeros_like(lo)
        lo, hi = torch.where(cols, lo, zero), torch.where(cols, hi, zero)
        starts = np.concatenate([[0], np.cumsum(obs_dims)])
        groups = tuple((int(a), int(b)) for a, b in zip(starts[:-1], starts[1:]))
        return ConstraintSet(p, e, lo, hi, groups, v.clone(), budget)  # type: ignore[arg-type]

    @property
    def batch(self) -> int:
        return int(self.lo.shape[0])

    def _blocks(self) -> list[tuple[int, int]]:
        return [(0, int(self.lo.shape[1]))] if self.budget == "shared" or self.norm == "inf" else list(self.groups)

    def project(self, y: torch.Tensor) -> torch.Tensor:
        """Exact Euclidean projection of every row of ``y`` ``(B, D)`` onto the set (float64)."""
        y64 = y.to(torch.float64)
        out = torch.empty_like(y64)
        for a, b in self._blocks():
            out[:, a:b] = _project_block(y64[:, a:b], self.lo[:, a:b], self.hi[:, a:b], self.eps, self.norm)
        return out.to(y.dtype) if y.dtype != torch.float64 else out

    def norms(self, x: torch.Tensor) -> torch.Tensor:
        """The budgeted norm(s): ``(B,)`` for a shared budget, ``(B, n)`` per agent."""
        x = x.to(torch.float64)
        if self.budget == "shared" or self.norm == "inf":
            return lp_norm(x, self.norm)
        return torch.stack([lp_norm(x[:, a:b], self.norm) for a, b in self.groups], dim=-1)

    def violation(self, x: torch.Tensor) -> torch.Tensor:
        """Row-wise max of the budget excess ``(||x||_p - eps)_+`` and box/mask excess (0 if feasible)."""
        x = x.to(torch.float64)
        n = self.norms(x)
        over = torch.clamp(n - (self.eps if n.ndim == 1 else self.eps.unsqueeze(-1)), min=0.0)
        if over.ndim == 2:
            over = over.amax(dim=-1)
        box = torch.clamp(torch.maximum(self.lo - x, x - self.hi), min=0.0)
        box = box.amax(dim=-1) if box.shape[-1] else torch.zeros_like(over)
        return torch.maximum(over, box)

    def is_feasible(self, x: torch.Tensor, tol: float = FEAS_TOL) -> torch.Tensor:
        return self.violation(x) <= tol * torch.clamp(self.eps, min=1.0)

    def restrict(self, victims: np.ndarray | torch.Tensor, rows: torch.Tensor | np.ndarray | None = None) -> ConstraintSet:
        """The set on batch rows ``rows`` (default all) with only the agents of ``victims`` ``(R, n)`` free.

        Agents outside this set's own mask stay fixed at 0 (a restriction never frees an agent).
        """
        base = self if rows is None else self.subset(rows)
        v = torch.as_tensor(np.array(victims, dtype=bool) if not torch.is_tensor(victims) else victims, dtype=torch.bool,
                            device=self.lo.device)  # fmt: skip
        if v.shape != base.victims.shape:
            raise CmbaError(f"victim mask has shape {tuple(v.shape)}, expected {tuple(base.victims.shape)}")
        v = v & base.victims
        dims = torch.as_tensor([b - a for a, b in self.groups], device=self.lo.device)
        cols = torch.repeat_interleave(v, dims, dim=1)
        zero = torch.zeros_like(base.lo)
        lo, hi = torch.where(cols, base.lo, zero), torch.where(cols, base.hi, zero)
        return ConstraintSet(self.norm, base.eps, lo, hi, self.groups, v, self.budget)

    def to(self, device: torch.device | str) -> ConstraintSet:
        """The same set with its tensors on ``device`` (itself when they are there already)."""
        if self.lo.device == torch.device(device):
            return self
        return ConstraintSet(self.norm, self.eps.to(device), self.lo.to(device), self.hi.to(device), self.groups,
                             self.victims.to(device), self.budget)  # fmt: skip

    def subset(self, rows: torch.Tensor | np.ndarray | slice) -> ConstraintSet:
        """The set restricted to some batch rows."""
        return ConstraintSet(
            self.norm, self.eps[rows], self.lo[rows], self.hi[rows], self.groups, self.victims[rows], self.budget
        )
