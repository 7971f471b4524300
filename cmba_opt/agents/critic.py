"""The team critic of the critic attack as data: ``Q(s, a)`` of the frozen team, its files, and the
check that it was fitted for the team it is used with. The fit (fitted Q-evaluation on episodes of
the team) is :mod:`cmba_opt.training.critic` (``cmba fit-critic``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, file_sha256, load_models, save_models, weights_path
from cmba_opt.tasks import TaskSpec


def team_fingerprint(team, task: TaskSpec) -> np.ndarray:
    """The team's joint actions on 8 fixed probe observations (standard normal, seed 0): what a critic
    records of the team it values, so that it is not used for another team."""
    probe = np.random.default_rng(0).normal(size=(8, task.obs_dim))
    with torch.no_grad():
        dev = next(iter(team.parameters()), torch.zeros(0)).device
        o = torch.as_tensor(probe, dtype=torch.float32, device=dev)
        if getattr(team, "recurrent", False):  # at the memory an episode starts with
            return team(o, team.initial_memory(8)).double().cpu().numpy()
        return team(o).double().cpu().numpy()


def check_critic_team(critic: Critic, team) -> None:
    """Refuse a critic fitted for another team (its recorded :func:`team_fingerprint` differs)."""
    want = critic.meta.get("team_fingerprint")
    got = team_fingerprint(team, critic.task)
    if want is None or np.asarray(want).shape != got.shape or not np.allclose(got, want, atol=1e-4):
        raise CmbaError(f"critic {critic.path} was fitted for another team than this one (its actions differ on the "
                        f"probe observations): fit one with `cmba fit-critic --task {critic.task.name} --agents SPEC "
                        "--out PATH` and pass --critic PATH")  # fmt: skip


class Critic:
    """A fitted team critic ``Q(s, a)`` with where it came from (``path``, ``sha256``, ``meta``)."""

    def __init__(self, q: MLP, task: TaskSpec, path: str, sha256: str, meta: dict[str, Any]) -> None:
        self.q, self.task, self.path, self.sha256, self.meta = q, task, path, sha256, meta

    def __call__(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` per row, ``(R,)``."""
        return self.q(torch.cat([state, action], -1))[:, 0]

    def to(self, device) -> Critic:
        self.q = self.q.to(device)
        return self

    def to_casadi(self, s, a):
        """``Q(s, a)`` on CasADi column vectors (``MX``/``SX``), the same function as :meth:`__call__`."""
        import casadi as ca

        return self.q.to_casadi(ca.vertcat(s, a))[0]


def save_critic(path: str | Path, q: MLP, task: TaskSpec, meta: dict[str, Any]) -> Path:
    return save_models(path, {"q": q}, {**meta, "kind": "critic", "task": task.name})


def load_critic(spec: str, task: TaskSpec) -> Critic:
    """``zoo`` (``cmba_opt/zoo/<task>/critic``) or a checkpoint path made by ``cmba fit-critic``."""
    from cmba_opt.agents.zoo import zoo_path

    if spec == "zoo":
        try:
            path = zoo_path(task, "critic")
        except CmbaError:
            raise CmbaError(f"the zoo has no critic for {task.name}: fit one with `cmba fit-critic --task "
                            f"{task.name} --out PATH` and pass --critic PATH") from None  # fmt: skip
    else:
        path = Path(spec)
        if not weights_path(path).exists():
            raise CmbaError(f"--critic {spec!r} is neither 'zoo' nor an existing checkpoint (.safetensors + .json)")
    models, meta = load_models(path, expect={"kind": "critic", "task": task.name})
    q = models["q"]
    if q.in_dim != task.state_dim + task.act_dim or q.out_dim != 1:
        raise CmbaError(f"critic {path} maps {q.in_dim} inputs to {q.out_dim}; {task.name} needs state + joint "
                        f"action = {task.state_dim + task.act_dim} inputs and 1 output")  # fmt: skip
    q.requires_grad_(False)
    q.eval()
    return Critic(q, task, str(spec if spec == "zoo" else path), file_sha256(weights_path(path)), meta)
