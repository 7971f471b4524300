"""Solver backends, listed once in preference order, and lookup by name."""

from __future__ import annotations

from cmba_opt.errors import CmbaError
from cmba_opt.solvers.base import STATUSES, Solution, Solver
from cmba_opt.solvers.casadi_nlp import CasadiSolver
from cmba_opt.solvers.miqp import MIQPSolver
from cmba_opt.solvers.pgd import PGDSolver

SOLVERS: tuple[type[Solver], ...] = (PGDSolver, CasadiSolver, MIQPSolver)

__all__ = ["SOLVERS", "STATUSES", "Solution", "Solver", "get_solver", "solver_names"]


def solver_names() -> list[str]:
    return [s.name for s in SOLVERS]


def get_solver(name: str) -> Solver:
    """An instance of the backend called ``name``."""
    for cls in SOLVERS:
        if cls.name == name:
            if not cls.is_installed():
                raise CmbaError(f"solver {name!r} is not installed (its Python package is missing)")
            return cls()
    raise CmbaError(f"unknown solver {name!r}: choose one of {', '.join(solver_names())}")
