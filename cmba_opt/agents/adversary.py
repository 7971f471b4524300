"""The adversarial policy of Lin et al. (2020) as data: the adversary of one agent's seat, its files, and
the adversary in the seat (paper Appendix B, Figure 11).

An adversary ``adv(o_I)`` acts in agent ``I``'s seat: it sees exactly what agent ``I`` sees and acts
in agent ``I``'s action space (tanh output, the project's :func:`~cmba_opt.agents.team.make_actor`).
It is trained by :mod:`cmba_opt.training.adversary` (``cmba train-adversary``) to minimise the team
reward while the other agents keep their frozen policies. The attack that uses it at budget ``eps``
is :class:`cmba_opt.attacks.adversarial_policy.AdversarialPolicyAttack`; :class:`AdversaryInSeat`
is the no-budget upper bound (the adversary's action replaces agent ``I``'s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmba_opt.agents.zoo import ZOO_DIR
from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, file_sha256, load_models, model_stem, save_models, weights_path
from cmba_opt.tasks import TaskSpec

STEM = "adversary"
KIND = "adversary"


@dataclass
class Adversary:
    """A trained adversarial policy for ``agent``'s seat: ``actor(o_agent) -> a`` in ``[-1, 1]^m``."""

    task: TaskSpec
    agent: int
    actor: MLP
    meta: dict[str, Any] = field(default_factory=dict)
    path: str | None = None  # the weights file it was loaded from
    sha256: str | None = None

    @torch.no_grad()
    def act(self, obs_agent: torch.Tensor) -> torch.Tensor:
        """``adv(o_I)`` for a batch ``(B, d_I)`` (float32, like the team's actors)."""
        return self.actor(obs_agent.to(torch.float32))

    def describe(self) -> dict[str, Any]:
        return {"agent": self.agent, "path": self.path, "sha256": self.sha256, "steps": self.meta.get("steps")}


def save_adversary(
    actor: MLP, path: str | Path, task: TaskSpec, agent: int, meta: dict[str, Any] | None = None
) -> Path:
    """``<stem>.safetensors`` (the actor) + ``<stem>.json`` (task, agent, shapes, ``meta``)."""
    info = {
        **(meta or {}),
        "kind": KIND,
        "task": task.name,
        "agent_obsk": task.agent_obsk,
        "agent": int(agent),
        "obs_dim": int(task.obs_dims[agent]),
        "act_dim": int(task.act_dims[agent]),
    }
    return save_models(path, {"actor": actor}, info)


def adversary_path(spec: str | Path, task: TaskSpec) -> Path:
    """The stem (no suffix) an adversary spec resolves to: ``zoo`` or a path (with or without suffix)."""
    if str(spec) == "zoo":
        return ZOO_DIR / task.name / STEM
    p = Path(spec)
    return model_stem(p)


def load_adversary(spec: str | Path, task: TaskSpec, agent: int | None = None) -> Adversary:
    """Load ``zoo`` (``cmba_opt/zoo/<task>/adversary``) or a checkpoint path; checks task and seat.

    Raises :class:`CmbaError` when the files are missing, were made for another task, or (when
    ``agent`` is given) for another agent's seat.
    """
    stem = adversary_path(spec, task)
    if not weights_path(stem).exists():
        where = f"the zoo has no adversarial policy for {task.name}" if str(spec) == "zoo" else f"no adversary {stem}"
        raise CmbaError(
            f"{where} ({weights_path(stem)} is missing); train one with "
            f"`cmba train-adversary --task {task.name} --agent I --steps N --out DIR` and ship it with --ship"
        )
    models, meta = load_models(stem, expect={"kind": KIND, "task": task.name, "agent_obsk": task.agent_obsk})
    seat = int(meta["agent"])
    if agent is not None and seat != int(agent):
        raise CmbaError(
            f"adversary {weights_path(stem)} was trained for agent {seat}'s seat of {task.name}, not agent {agent}"
        )
    actor = models.get("actor")
    if actor is None or actor.in_dim != task.obs_dims[seat] or actor.out_dim != task.act_dims[seat]:
        raise CmbaError(f"adversary {weights_path(stem)} does not fit agent {seat} of {task.name}")
    actor.requires_grad_(False)
    return Adversary(task, seat, actor, meta, str(weights_path(stem)), file_sha256(weights_path(stem)))


class AdversaryInSeat:
    """The team with agent ``I``'s action replaced by the adversary's, ``adv(o_I)`` (no budget).

    Team-like (``task``, ``act_numpy``, differentiable ``__call__``), so
    ``cmba_opt.evaluation.evaluate(task, AdversaryInSeat(team, adv))`` measures the team return
    with the adversary in the seat: the bound a budgeted observation attack steers toward.
    """

    def __init__(self, team, adversary: Adversary) -> None:
        if (team.task.name, team.task.agent_obsk) != (adversary.task.name, adversary.task.agent_obsk):
            raise CmbaError(f"the team is for {team.task.name} but the adversary for {adversary.task.name}")
        self.team, self.adversary, self.task = team, adversary, team.task
        self.agent = adversary.agent

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.team(obs)
        sl, asl = self.task.obs_slices[self.agent], self.task.act_slices[self.agent]
        return torch.cat([a[..., : asl.start], self.adversary.actor(obs[..., sl]), a[..., asl.stop :]], dim=-1)

    @torch.no_grad()
    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        return self(torch.as_tensor(obs, dtype=torch.float32)).numpy()


# ---------------------------------------------------------------------------- the learner
