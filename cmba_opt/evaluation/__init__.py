"""The one MuJoCo evaluator."""

from cmba_opt.evaluation.evaluator import AttackContractError, EvalResult, evaluate

__all__ = ["AttackContractError", "EvalResult", "evaluate"]
