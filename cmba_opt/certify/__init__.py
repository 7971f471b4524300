"""Certified lower bounds of the attack problems on the real networks (issue: certified bounds).

:mod:`~cmba_opt.certify.chain` writes the objective's network as one chain; :mod:`.bounds` propagates
interval and linear bounds and bounds the objective; :mod:`.bab` branches; :mod:`.milp` computes exact
action ranges; :mod:`.certify` combines them per row, for problems (1)/(2) and (5).
"""

from cmba_opt.certify.certify import METHODS, Certificate, certify_fixed, certify_selection, objective64

# the objective families the bounds certify (capabilities as data, as the solver backends declare theirs)
OBJECTIVES: frozenset[str] = frozenset({"target"})

__all__ = ["METHODS", "OBJECTIVES", "Certificate", "certify_fixed", "certify_selection", "objective64"]
