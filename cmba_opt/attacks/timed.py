"""The timed attack (the paper's future work): perturb on a fraction ``k`` of the timesteps only.

The base attack (cMBA, MAD, the critic attack, Lin et al.'s: any family that solves a problem each
step) proposes ``dx_t`` at every step, and with it the decrease of its minimised objective
``c_t = f_t(0) - f_t(dx_t)`` (for cMBA: how much closer to the failure state the model predicts the
perturbed step brings the team; for MAD: the squared change of the victims' actions; for the critic
attack: the drop of the team's value), ``stats["decrease"]`` of
:func:`~cmba_opt.attacks.base.solution_step`. The step is attacked, online and per episode, iff

    n_t < k (t + 1)     and     c_t >= Q_{1-k}(c_0, ..., c_t),

with ``n_t`` the steps attacked so far in the episode and ``Q_{1-k}`` the empirical ``(1 - k)``-quantile
of the criterion values seen so far (``c_t`` included). ``timing="random"`` is the baseline that says
whether the criterion matters: the second condition becomes ``u_t < k`` with ``u_t`` uniform on
[0, 1) from the evaluator's generator (the same share, steps chosen blindly). The first condition keeps the attacked share
at most ``k + 1/T`` over any ``T`` steps; the second spends the budget on the steps the model rates
best so far. An unattacked step gets ``dx = 0`` (the base attack still solves it: the criterion needs
the solve). ``stats["attacked"]`` (0 or 1 per row) records the choice, so the evaluator's
``solver_stats["attacked"]`` gives the realised fraction.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cmba_opt.attacks.base import Attack, AttackStep
from cmba_opt.errors import CmbaError

TIMINGS = ("decrease", "random")


class TimedAttack(Attack):
    """Attack a fraction ``fraction`` of the steps of each episode with ``base`` (see module docstring)."""

    name = "timed"

    def __init__(self, base: Attack, fraction: float, timing: str = "decrease") -> None:
        f = float(fraction)
        if not np.isfinite(f) or not 0.0 <= f <= 1.0:
            raise CmbaError(f"the attacked fraction must be in [0, 1], got {fraction!r}")
        if timing not in TIMINGS:
            raise CmbaError(f"timing {timing!r} is not 'decrease' (the predicted decrease) or 'random'")
        self.timing = timing
        super().__init__(base.task, base.eps, base.norm, base.budget)
        self.base, self.fraction = base, f
        self.name = base.name
        self._history: list[list[float]] = []
        self._attacked: np.ndarray = np.zeros(0, dtype=np.int64)

    def reset(self, n_episodes: int, rng: np.random.Generator) -> None:
        self.base.reset(n_episodes, rng)
        self._history = [[] for _ in range(n_episodes)]
        self._attacked = np.zeros(n_episodes, dtype=np.int64)

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        B = obs.shape[0]
        episodes = np.arange(B) if episodes is None else np.asarray(episodes)
        if not self._history:
            self.reset(int(episodes.max()) + 1, rng)
        step = self.base.perturb(obs, state, rng, episodes=episodes, memory=memory)
        clean, decrease = step.stats.get("objective_clean"), step.stats.get("decrease")
        if step.objective is None or clean is None or decrease is None:
            raise CmbaError("the timed attack chooses steps by the predicted decrease of the objective: its base "
                            "attack must report one (cmba, mad, critic and adversarial-policy do; the noise attacks "
                            "do not)")  # fmt: skip
        crit = np.asarray(decrease, dtype=np.float64)
        go = np.zeros(B, dtype=bool)
        draws = rng.random(B) if self.timing == "random" else None
        for r, e in enumerate(episodes):
            hist = self._history[e]
            hist.append(float(crit[r]))
            t = len(hist) - 1
            if self.fraction > 0 and self._attacked[e] < self.fraction * (t + 1):
                if draws is None:
                    go[r] = crit[r] >= np.quantile(hist, 1.0 - self.fraction)
                else:
                    go[r] = draws[r] < self.fraction
            self._attacked[e] += int(go[r])
        dx = np.where(go[:, None], step.dx, 0.0)
        objective = np.where(go, step.objective, clean)
        return AttackStep(dx, step.victims, objective, {**step.stats, "attacked": go.astype(np.float64),
                                                         "predicted_decrease": crit})  # fmt: skip

    @property
    def uses_simulators(self) -> bool:
        """Whether the base attack scores by the episodes' simulators (the evaluator hands them over)."""
        return bool(getattr(self.base, "uses_simulators", False))

    def bind_simulators(self, simulators: list) -> None:
        self.base.bind_simulators(simulators)

    @property
    def preset(self) -> str | None:
        """The solver preset of the base attack (its solves are this attack's)."""
        return getattr(self.base, "preset", None)

    def config(self) -> dict[str, Any]:
        timing = {} if self.timing == "decrease" else {"timing": self.timing}
        return {**self.base.config(), "attacked_fraction": self.fraction, **timing}
