"""The one MuJoCo evaluator, and the same perturbation inside a user's PettingZoo loop."""

from cmba_opt.evaluation.evaluator import (
    AttackContractError,
    EvalResult,
    attack_generator,
    episode_seeds,
    evaluate,
    evaluate_many,
)
from cmba_opt.evaluation.wrapper import AttackWrapper

__all__ = ["AttackContractError", "AttackWrapper", "EvalResult", "attack_generator", "episode_seeds", "evaluate",
           "evaluate_many"]
