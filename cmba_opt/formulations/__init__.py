"""The attack problems as data: constraint sets, objectives and the problems (1)/(2), (5), (6)/(7)."""

from cmba_opt.formulations.sets import ConstraintSet, check_eps, lp_norm, parse_norm

__all__ = ["ConstraintSet", "check_eps", "lp_norm", "parse_norm"]
