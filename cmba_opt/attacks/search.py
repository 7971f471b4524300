"""Multi-start projected descent over the budget set, for attacks whose objective is a torch function
of ``dx`` per row (MAD, the critic attack); cMBA's problems go through the solver backends instead.

    min_{dx in C}  F(dx)      (C = C_t^p of the victims: the box and the lp ball)

``restarts`` starts per row, drawn from the cell's generator (so a row's answer does not depend on
the rows beside it): vertices ``eps * sign(u)`` and uniform points alternating, the first replaced
by ``dx = 0`` when ``zero_start``; each runs ``steps`` projected steps of
:func:`cmba_opt.solvers.pgd.descend` with the rule ``update`` and ``alpha = step * eps`` under
``schedule``. ``dx = 0`` with value ``F(0)`` seeds every start's incumbent, so the answer is never
worse than no attack, and the best iterate over all starts is returned.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from cmba_opt.attacks.base import Attack
from cmba_opt.errors import CmbaError
from cmba_opt.solvers.pgd import UPDATES, Direction, descend

SEARCH_KEYS = ("steps", "restarts", "update", "step", "schedule")


def check_search_options(name: str, defaults: dict[str, Any], options: dict[str, Any]) -> dict[str, Any]:
    """``defaults`` updated by ``options``, validated (attack ``name`` in the messages)."""
    unknown = set(options) - set(defaults)
    if unknown:
        raise CmbaError(f"{name} has no option {sorted(unknown)[0]!r}; its options are {', '.join(defaults)}")
    o = {**defaults, **options}
    if o["update"] not in UPDATES:
        raise CmbaError(f"{name} option update={o['update']!r} is not one of {UPDATES}")
    if int(o["steps"]) < 0 or int(o["restarts"]) < 1 or float(o["step"]) <= 0:
        raise CmbaError(f"{name} needs steps >= 0, restarts >= 1 and step > 0, got {o}")
    return o


def ball_descend(attack: Attack, obs: np.ndarray, mask: np.ndarray,
                 objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], f_zero: torch.Tensor,
                 rng: np.random.Generator, options: dict[str, Any], device: torch.device,
                 zero_start: bool = False) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The module docstring's search over ``attack``'s budget set at observations ``obs`` ``(B, D)``
    for the victim mask ``mask`` ``(B, n)``, on ``device``. ``objective(y, rows)`` gives ``F`` of
    iterates ``y`` of problem rows ``rows`` (indices in ``0..B-1``); ``f_zero`` ``(B,)`` is ``F(0)``.
    Returns ``(dx, F(dx))``, ``(B, D)`` and ``(B,)``."""
    S, (batch, D) = int(options["restarts"]), obs.shape
    dev = device
    # start j of row b is row j * B + b of the set
    cset = attack.constraint_set(np.tile(obs, (S, 1)), np.tile(mask, (S, 1))).to(dev)
    eps = cset.eps.reshape(S, batch, 1).cpu().numpy()
    u = rng.uniform(-1.0, 1.0, size=(S, batch, D))
    u[0::2] = np.sign(u[0::2])  # vertices and uniform points alternating
    if zero_start:
        u[0] = 0.0
    y0 = cset.project(torch.as_tensor((u * eps).reshape(S * batch, D), device=dev))
    base = torch.arange(batch, device=dev).repeat(S)
    zero = f_zero.double().to(dev).repeat(S)
    best, best_f = descend(lambda y, rows: objective(y, base if rows is None else base[rows]), cset, y0,
                           int(options["steps"]), (float(options["step"]) * cset.eps).reshape(-1, 1),
                           Direction(options["update"], cset.norm, y0.shape, device=dev), schedule=options["schedule"],
                           best=torch.zeros_like(y0), best_f=zero.clone())  # fmt: skip
    pick = best_f.reshape(S, batch).argmin(0)
    rows = torch.arange(batch, device=dev)
    return best.reshape(S, batch, D)[pick, rows], best_f.reshape(S, batch)[pick, rows]
