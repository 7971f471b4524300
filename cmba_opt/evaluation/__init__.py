"""The one MuJoCo evaluator."""

from cmba_opt.evaluation.evaluator import AttackContractError, EvalResult, evaluate, evaluate_many

__all__ = ["AttackContractError", "EvalResult", "evaluate", "evaluate_many"]
