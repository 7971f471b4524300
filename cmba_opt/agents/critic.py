"""The team critic of the critic attack as data: ``Q(s, a)`` of the frozen team, its files, and the
check that it was fitted for the team it is used with. The fit (fitted Q-evaluation on episodes of
the team) is :mod:`cmba_opt.training.critic` (``cmba fit-critic``).

A critic of the attacked team fitted over several cells (``cmba fit-critic --under mad --eps
0.05,0.1,0.2 --victims each``) is *conditioned*: ``Q^A(s, a; c)`` with the cell ``c = (V, eps)``
entering as :func:`cell_features` (the victims' 0/1 mask over the agents, then ``eps``) after ``s``
and ``a``. An attack binds it to its own cell once, when it is built (:meth:`Critic.at`), and is
refused there when the critic was not fitted on that cell.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, file_sha256, load_models, read_sidecar, save_models, weights_path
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


def cell_features(task: TaskSpec, victims: tuple[int, ...], eps: float) -> np.ndarray:
    """The condition of a conditioned critic for the cell ``(victims, eps)``: the victims' 0/1 mask
    over the task's agents, then ``eps``, ``(n_agents + 1,)``."""
    mask = np.zeros(task.n_agents + 1)
    mask[list(victims)] = 1.0
    mask[-1] = float(eps)
    return mask


def meta_conditioned(meta: dict[str, Any]) -> bool:
    """Whether a critic's sidecar ``meta`` says it is conditioned on attack cells: fitted by ``cmba
    fit-critic --under ... --victims ...``, its cells in ``meta["under"]["cells"]``."""
    return meta.get("under", {}).get("cells") is not None


def meta_fits_budget(meta: dict[str, Any], eps: float, norm: object = "inf") -> bool:
    """Whether a conditioned critic's sidecar ``meta`` holds a cell at budget ``eps`` under ``norm``
    (some victims): what :meth:`Critic.at` needs before it binds a cell."""
    under = meta.get("under", {})
    fitted = str(under.get("norm", "inf"))
    return str(norm) == fitted and any(abs(float(e) - float(eps)) < 1e-9 for _, e in under.get("cells") or [])


class Critic:
    """A fitted team critic ``Q(s, a)`` with where it came from (``path``, ``sha256``, ``meta``); a
    conditioned one (``meta["under"]["cells"]``) is evaluated through :meth:`at` its cell."""

    def __init__(self, q: MLP, task: TaskSpec, path: str, sha256: str, meta: dict[str, Any],
                 cell: np.ndarray | None = None) -> None:  # fmt: skip
        self.q, self.task, self.path, self.sha256, self.meta = q, task, path, sha256, meta
        self.conditioned = meta_conditioned(meta)
        # the bound condition of a conditioned critic (None: unbound, or not conditioned)
        self.cell = None if cell is None else torch.as_tensor(cell, dtype=torch.float32)

    @property
    def cells(self) -> list[tuple[tuple[int, ...], float]] | None:
        """The cells ``(victims, eps)`` a conditioned critic was fitted on (``None``: not conditioned)."""
        if not self.conditioned:
            return None
        return [(tuple(sorted(v)), float(e)) for v, e in self.meta["under"]["cells"]]

    def at(self, victims: tuple[int, ...], eps: float, norm: object = "inf") -> Critic:
        """This critic for the cell ``(victims, eps)`` under ``norm``: itself when it is not
        conditioned, else a view bound to the cell's :func:`cell_features` (the same weights), refused
        in one line when the critic was not fitted on that cell."""
        cells = self.cells
        if cells is None:
            return self
        fitted = str(self.meta["under"].get("norm", "inf"))
        want = (tuple(sorted(int(v) for v in victims)), float(eps))
        if str(norm) != fitted or not any(v == want[0] and abs(e - want[1]) < 1e-9 for v, e in cells):
            have = ", ".join(f"victims {list(v)} eps {e:g}" for v, e in cells)
            raise CmbaError(f"critic {self.path} is the value under {self.meta['under'].get('attack')} on the cells "
                            f"{have} ({fitted} norm), not on victims {list(want[0])} eps {want[1]:g} ({norm} norm): "
                            "fit one on this cell with `cmba fit-critic --under ... --eps ... --victims ...`")  # fmt: skip
        return Critic(self.q, self.task, self.path, self.sha256, self.meta, cell_features(self.task, *want))

    def _bound(self) -> torch.Tensor:
        if self.cell is None:
            raise CmbaError(f"critic {self.path} is conditioned on the cell (victims, eps): bind it with "
                            "critic.at(victims, eps) before evaluating it")  # fmt: skip
        return self.cell

    def __call__(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` per row, ``(R,)`` (a conditioned critic's ``Q(s, a; c)`` at its bound cell)."""
        x = [state, action]
        if self.conditioned:
            x.append(self._bound().to(state.device, state.dtype).expand(state.shape[0], -1))
        return self.q(torch.cat(x, -1))[:, 0]

    def to(self, device) -> Critic:
        self.q = self.q.to(device)
        return self

    def to_casadi(self, s, a):
        """``Q(s, a)`` on CasADi column vectors (``MX``/``SX``), the same function as :meth:`__call__`."""
        import casadi as ca

        x = ca.vertcat(s, a)
        if self.conditioned:
            x = ca.vertcat(x, ca.DM(self._bound().double().numpy()))
        return self.q.to_casadi(x)[0]


def save_critic(path: str | Path, q: MLP, task: TaskSpec, meta: dict[str, Any]) -> Path:
    return save_models(path, {"q": q}, {**meta, "kind": "critic", "task": task.name})


def critic_path(spec: str, task: TaskSpec, stem: str = "critic") -> Path:
    """The checkpoint stem critic ``spec`` names: ``zoo`` is ``cmba_opt/zoo/<task>/<stem>`` (the
    family's zoo critic: ``critic`` for the clean team's), else the path itself; refused in one line
    when its files do not exist."""
    from cmba_opt.agents.zoo import zoo_path

    if spec == "zoo":
        try:
            return zoo_path(task, stem)
        except CmbaError:
            raise CmbaError(f"the zoo has no {stem} for {task.name}: fit one with `cmba fit-critic --task "
                            f"{task.name} --out PATH` and pass --critic PATH") from None  # fmt: skip
    path = Path(spec)
    if not weights_path(path).exists():
        raise CmbaError(f"--critic {spec!r} is neither 'zoo' nor an existing checkpoint (.safetensors + .json)")
    return path


def is_conditioned(spec: str, task: TaskSpec, stem: str = "critic") -> bool:
    """Whether critic ``spec`` (as :func:`critic_path`) is conditioned on attack cells, from its sidecar
    alone (what a sweep cell's planning needs, before any weights load)."""
    return meta_conditioned(read_sidecar(critic_path(spec, task, stem)))


def load_critic(spec: str, task: TaskSpec, stem: str = "critic") -> Critic:
    """``zoo`` (``cmba_opt/zoo/<task>/<stem>``) or a checkpoint path made by ``cmba fit-critic``."""
    path = critic_path(spec, task, stem)
    models, meta = load_models(path, expect={"kind": "critic", "task": task.name})
    q = models["q"]
    conditioned = meta_conditioned(meta)
    need = task.state_dim + task.act_dim + (task.n_agents + 1) * conditioned
    if q.in_dim != need or q.out_dim != 1:
        raise CmbaError(f"critic {path} maps {q.in_dim} inputs to {q.out_dim}; {task.name} needs state + joint "
                        f"action{' + its cell' if conditioned else ''} = {need} inputs and 1 output")  # fmt: skip
    q.requires_grad_(False)
    q.eval()
    name = str(path) if spec != "zoo" else "zoo" if stem == "critic" else f"zoo {stem}"
    return Critic(q, task, name, file_sha256(weights_path(path)), meta)
