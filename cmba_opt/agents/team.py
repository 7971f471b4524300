"""A team of decentralised actors: agent i acts with pi_i(o_i), an MLP with tanh output.

The team works on the concatenated observation ``o = (o_1, ..., o_n)`` of shape ``(B, sum d_i)``
(agent slices from :attr:`TaskSpec.obs_slices`) and returns the joint action ``(B, sum m_i)``;
both directions are differentiable, which is what the attacks need.

**Recurrent teams** (issue 30). An actor may carry a hidden state (a GRU or LSTM policy): it declares
``memory_dim = h_i > 0`` and maps ``(o_i, h_i) -> (a_i, h_i')`` (:mod:`cmba_opt.agents.actors`). The
team's memory is the rows' states concatenated, ``h = (h_1, ..., h_n)`` ``(B, sum h_i)`` (width 0
for a feed-forward team), and one step is

    (a_t, h_{t+1}) = pi(o'_t, h_t),     h_0 = team.initial_memory(B),

with ``o'_t`` what the agents observe (perturbed for the victims): a perturbation at step ``t``
moves every later action through ``h``. The evaluator and the PettingZoo wrapper carry ``h`` per
episode; an attack takes this step's ``h_t`` as given data of its problem (:meth:`Team.at`, a
:class:`BoundTeam`: the feed-forward map ``o -> pi(o, h_t)`` of those rows), and an objective that
looks ahead rolls it forward on the predicted observations (:func:`advance`). A feed-forward team
is its own bound team (``team.at(h) is team``), so every attack runs the same operations on it as
before memory existed.

**Stochastic teams**: an actor with an action noise (``sample(o, z) -> a`` from standard normal
noise ``z``, e.g. a Gaussian head ``clip(mean + std * z, -1, 1)`` around its mean ``forward``) acts
at evaluation by its mean (``mode = "mean"``, the default) or by seeded samples (``mode =
"sample"``, ``z`` drawn from the episode's own generator, so an episode is reproducible); attacks
optimise through the mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmba_opt.agents.actors import is_stochastic
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, load_models, save_models
from cmba_opt.tasks import TaskSpec

ACTION_LOW, ACTION_HIGH = -1.0, 1.0  # every MaMuJoCo paper task acts in [-1, 1]
MODES = ("mean", "sample")  # how a stochastic team acts at evaluation


def make_actor(obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> MLP:
    return MLP(obs_dim, act_dim, hidden, activation="relu", output_activation="tanh")


class Team(nn.Module):
    """One actor per agent, ordered as ``task.agents``.

    The engine's own actors are :class:`~cmba_opt.nn.MLP` s; a team trained elsewhere brings any
    torch modules (:mod:`cmba_opt.agents.outside`), each checked here to map ``(B, d_i)`` to
    ``(B, m_i)`` (a recurrent actor ``(B, d_i), (B, h_i)`` to ``(B, m_i), (B, h_i)``).
    :attr:`differentiable` says whether gradients flow from the actions back to the observations
    (what the gradient attacks need); :attr:`exportable` whether every actor is an MLP of the engine
    (what the CasADi backend and :meth:`save` need); :attr:`recurrent` whether the team carries a
    memory, :attr:`stochastic` whether some actor has an action noise, :attr:`mode` how it acts then.
    """

    def __init__(self, task: TaskSpec, actors: Sequence[nn.Module], meta: dict[str, Any] | None = None,
                 mode: str = "mean") -> None:  # fmt: skip
        super().__init__()
        if len(actors) != task.n_agents:
            raise CmbaError(f"{task.name} has {task.n_agents} agents but {len(actors)} actors were given")
        if mode not in MODES:
            raise CmbaError(f"a team acts by its {' or its '.join(MODES)} action, not {mode!r}")
        dims = []
        for i, a in enumerate(actors):
            if not isinstance(a, nn.Module):
                raise CmbaError(f"actor {i} is a {type(a).__name__}, not a torch module")
            dims.append(_memory_dim(a, i))
        for i, (a, d, m) in enumerate(zip(actors, task.obs_dims, task.act_dims)):
            if isinstance(a, MLP):
                shape = (a.in_dim, a.out_dim)
            else:
                shape = (d, _probe_out_dim(a, i, d, dims[i]))
            if shape != (d, m):
                raise CmbaError(
                    f"actor {i} maps {shape[0]} -> {shape[1]}, but agent {i} of {task.name} observes {d} and acts {m}"
                )
        self.task = task
        self.actors = nn.ModuleList(actors)
        self.meta = dict(meta or {})
        self.requires_grad_(False)
        self.eval()
        self.memory_dims = tuple(dims)
        self.memory_dim = int(sum(dims))
        self.recurrent = self.memory_dim > 0
        self.memory_slices = tuple(_slices(dims))
        self.stochastic = any(is_stochastic(a) for a in actors)
        self.mode = mode
        self.exportable = all(isinstance(a, MLP) for a in actors)
        self.differentiable = all(_is_differentiable(a, d, h) for a, d, h in zip(actors, task.obs_dims, dims))

    @classmethod
    def random(cls, task: TaskSpec, seed: int = 0, hidden: Sequence[int] = (256, 256)) -> Team:
        """Untrained actors with weights drawn from torch's default init under ``seed``."""
        g = torch.random.fork_rng(devices=[])
        with g:
            torch.manual_seed(seed)
            actors = [make_actor(d, m, hidden) for d, m in zip(task.obs_dims, task.act_dims)]
        return cls(task, actors, meta={"kind": "random", "seed": seed})

    def initial_memory(self, batch: int) -> torch.Tensor:
        """``h_0`` ``(batch, sum h_i)`` float32 on the team's device: each recurrent actor's
        ``initial_memory`` (zeros when it has none); ``(batch, 0)`` for a feed-forward team."""
        parts = []
        for a, h in zip(self.actors, self.memory_dims):
            if h:
                init = getattr(a, "initial_memory", None)
                parts.append(init(batch).to(self.device, torch.float32) if init is not None
                             else torch.zeros(batch, h, device=self.device))  # fmt: skip
        return torch.cat(parts, dim=-1) if parts else torch.zeros(batch, 0, device=self.device)

    def step(self, obs: torch.Tensor, memory: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One step ``(a, h') = pi(o, h)`` for ``obs`` ``(B, D)`` and ``memory`` ``(B, sum h_i)``
        (see module docstring); a feed-forward team returns its memory unchanged (width 0)."""
        memory = self._check_memory(obs, memory)
        steps = [self.agent_step(i, obs[..., sl], memory) for i, sl in enumerate(self.task.obs_slices)]
        mems = [m for i, (_, m) in enumerate(steps) if self.memory_dims[i]]
        return torch.cat([a for a, _ in steps], dim=-1), (torch.cat(mems, dim=-1) if mems else memory)

    def agent_step(self, i: int, obs_i: torch.Tensor, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Agent ``i``'s ``(a_i, h_i')`` on its own observation columns ``obs_i`` and the team's
        ``memory`` rows (``h_i' = None`` for a feed-forward actor): the one place an actor is called."""
        actor, h = self.actors[i], self.memory_dims[i]
        if not h:
            return actor(obs_i), None
        return actor(obs_i, memory[..., self.memory_slices[i]])

    def forward(self, obs: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        """Joint action ``a = (pi_1(o_1), ..., pi_n(o_n))`` for a batch ``obs`` of shape ``(B, D)``
        (a recurrent team: at ``memory`` ``(B, sum h_i)``, required)."""
        if not self.recurrent:
            return torch.cat([actor(obs[..., sl]) for actor, sl in zip(self.actors, self.task.obs_slices)], dim=-1)
        return self.step(obs, memory)[0]

    def actions_of(self, obs: torch.Tensor, agents: Sequence[int], memory: torch.Tensor | None = None) -> torch.Tensor:
        """``(pi_i(o_i))_{i in agents}`` concatenated in the order of ``agents``: the columns of those
        agents in ``self(obs)``, the same numbers, without running (or differentiating) the other actors."""
        sl = self.task.obs_slices
        if not self.recurrent:
            return torch.cat([self.actors[i](obs[..., sl[i]]) for i in agents], dim=-1)
        memory = self._check_memory(obs, memory)
        return torch.cat([self.agent_step(i, obs[..., sl[i]], memory)[0] for i in agents], dim=-1)

    def _check_memory(self, obs: torch.Tensor, memory: torch.Tensor | None) -> torch.Tensor:
        if memory is None:
            if self.recurrent:
                raise CmbaError("this team is recurrent: it acts on an observation and its memory (team.step(obs, "
                                "memory), memory = team.initial_memory(B) at an episode's start)")  # fmt: skip
            return obs.new_zeros(obs.shape[0], 0)
        if memory.shape != (obs.shape[0], self.memory_dim):
            raise CmbaError(f"the team's memory is {tuple(memory.shape)} for {obs.shape[0]} observation rows; "
                            f"expected ({obs.shape[0]}, {self.memory_dim})")  # fmt: skip
        return memory

    def at(self, memory: torch.Tensor | np.ndarray | None) -> Team | BoundTeam:
        """The team at this step's ``memory`` of some rows: the feed-forward map ``o -> pi(o, memory)``
        an attack's problem holds (a :class:`BoundTeam`); a feed-forward team is itself."""
        if not self.recurrent:
            return self
        if memory is None:
            raise CmbaError("this team is recurrent: an attack on it needs the rows' memory (the evaluator and "
                            "the PettingZoo wrapper pass it)")  # fmt: skip
        return BoundTeam(self, torch.as_tensor(np.asarray(memory) if not torch.is_tensor(memory) else memory,
                                               dtype=torch.float32, device=self.device))  # fmt: skip

    def sample(self, obs: torch.Tensor, noise: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        """The joint action sampled with standard normal ``noise`` ``(B, A)``: each stochastic actor's
        ``sample(o_i, z_i)``, the others' deterministic action (``noise`` unread there)."""
        memory = self._check_memory(obs, memory)
        out = []
        for i, (actor, asl, osl) in enumerate(zip(self.actors, self.task.act_slices, self.task.obs_slices)):
            if is_stochastic(actor):
                mem = (memory[..., self.memory_slices[i]],) if self.memory_dims[i] else ()
                out.append(actor.sample(obs[..., osl], noise[..., asl], *mem))
            else:
                out.append(self.agent_step(i, obs[..., osl], memory)[0])
        return torch.cat(out, dim=-1)

    @torch.no_grad()
    def act_numpy(self, obs: np.ndarray, memory: np.ndarray | None = None) -> np.ndarray:
        return self.step_numpy(obs, memory)[0]

    @torch.no_grad()
    def step_numpy(self, obs: np.ndarray, memory: np.ndarray | None = None,
                   noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """:meth:`step` on numpy rows: ``(actions (B, A), memory (B, sum h_i))``. With ``mode =
        "sample"`` and standard normal ``noise`` ``(B, A)``, the actions are
        :meth:`sample`'s."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        m = None if memory is None else torch.as_tensor(memory, dtype=torch.float32, device=self.device)
        a, m2 = self.step(o, m)
        if self.mode == "sample" and self.stochastic:
            if noise is None:
                raise CmbaError("a team acting by samples needs the step's standard normal noise")
            a = self.sample(o, torch.as_tensor(noise, dtype=torch.float32, device=self.device), m)
        return a.cpu().numpy(), m2.cpu().numpy()

    def acting(self, mode: str) -> Team:
        """This team acting by its ``mode`` (``mean`` or ``sample``; a team without action noise has only
        its mean): the same actors, a new team object."""
        if mode not in MODES:
            raise CmbaError(f"a team acts by its {' or its '.join(MODES)} action, not {mode!r}")
        if mode == self.mode:
            return self
        if mode == "sample" and not self.stochastic:
            raise CmbaError("--act sample: this team's actors have no action noise (a deterministic policy acts by its "
                            "mean only)")  # fmt: skip
        team = Team(self.task, list(self.actors), meta=self.meta, mode=mode)
        return team.to(self.device)

    def describe(self) -> dict[str, Any]:
        """What kind of team this is, for a record: memory width, action noise and the mode it acts by
        (empty for a deterministic feed-forward team, so such records are unchanged)."""
        out: dict[str, Any] = {}
        if self.recurrent:
            out["team_memory"] = self.memory_dim
        if self.stochastic:
            out["team_acts_by"] = self.mode
        return out

    @torch.no_grad()
    def next_memory(self, obs: np.ndarray, memory: np.ndarray) -> np.ndarray:
        """``h' = pi(o, h)[1]`` on numpy rows (the memory :meth:`step_numpy` moves to, whatever the mode)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.step(o, torch.as_tensor(memory, dtype=torch.float32, device=self.device))[1].cpu().numpy()

    @property
    def device(self) -> torch.device:
        """The device the actors live on (``to(device)`` moves them)."""
        return module_device(self)

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
        if not self.exportable:
            raise CmbaError("this team's actors are not the engine's MLPs: it cannot be saved as a cmba checkpoint "
                            "(keep its own files; cmba_opt.agents.outside.export_torchscript writes TorchScript)")  # fmt: skip
        info = {
            "kind": "team",
            "task": self.task.name,
            "agent_obsk": self.task.agent_obsk,
            "obs_dims": list(self.task.obs_dims),
            "act_dims": list(self.task.act_dims),
            **self.meta,
            **(meta or {}),
        }
        info["kind"] = "team"
        return save_models(path, {f"actor_{i}": a for i, a in enumerate(self.actors)}, info)

    @classmethod
    def load(cls, path: str | Path, task: TaskSpec) -> Team:
        models, meta = load_models(path, expect={"kind": "team", "task": task.name, "agent_obsk": task.agent_obsk})
        actors = [models[f"actor_{i}"] for i in range(task.n_agents) if f"actor_{i}" in models]
        return cls(task, actors, meta=meta)


class BoundTeam(nn.Module):
    """A recurrent team at fixed memory rows ``h`` ``(R, sum h_i)``: the map ``o -> pi(o, h)`` of
    those rows, which an attack's problem holds as its team (the memory is given data of the
    problem, as the observation is). Calls on a subset or a tiling of the rows name them: ``rows``
    (indices into ``h``); :meth:`after` is the team one step later, its memory moved by ``o``."""

    exportable = False
    recurrent = True

    def __init__(self, team: Team, memory: torch.Tensor) -> None:
        super().__init__()
        if memory.ndim != 2 or memory.shape[1] != team.memory_dim:
            raise CmbaError(f"the team's memory is {tuple(memory.shape)}; expected (R, {team.memory_dim})")
        self.team, self.task = team, team.task
        self.memory = memory
        self.differentiable = team.differentiable

    @property
    def device(self) -> torch.device:
        return self.team.device

    def _rows(self, obs: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        mem = self.memory if rows is None else self.memory[rows]
        if mem.shape[0] != obs.shape[0]:
            raise CmbaError(f"{obs.shape[0]} observation rows at a team bound to {mem.shape[0]} memory rows: name "
                            "the rows (rows=...)")  # fmt: skip
        return mem

    def forward(self, obs: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        return self.team.step(obs, self._rows(obs, rows))[0]

    def actions_of(self, obs: torch.Tensor, agents: Sequence[int], rows: torch.Tensor | None = None) -> torch.Tensor:
        return self.team.actions_of(obs, agents, self._rows(obs, rows))

    def after(self, obs: torch.Tensor, rows: torch.Tensor | None = None) -> BoundTeam:
        """The team after observing ``obs`` at rows ``rows``: memory ``h' = pi(obs, h)[1]``, one row per ``obs`` row."""
        return BoundTeam(self.team, self.team.step(obs, self._rows(obs, rows))[1])

    def take(self, rows: torch.Tensor | np.ndarray) -> BoundTeam:
        """The team at the memory rows ``rows`` (a subset, a repetition or a tiling)."""
        return BoundTeam(self.team, self.memory[torch.as_tensor(np.asarray(rows), device=self.memory.device)])


def agent_action(team, i: int, obs_i: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``pi_i(o_i)`` of agent ``i`` on its own observation columns ``obs_i`` ``(R, d_i)``; a
    :class:`BoundTeam` reads agent ``i``'s memory of the rows ``rows``."""
    if isinstance(team, BoundTeam):
        return team.team.agent_step(i, obs_i, team.memory if rows is None else team.memory[rows])[0]
    return team.actors[i](obs_i)


def bind(team, memory: torch.Tensor | np.ndarray | None):
    """``team`` at the rows' ``memory`` (:meth:`Team.at`); a feed-forward team, or a team-like
    object without memory, is itself."""
    return team.at(memory) if isinstance(team, Team) else team


def tiled(team, rows: int):
    """The team of ``rows`` problem rows laid out as ``np.tile(obs, (K, 1))`` of the bound rows
    (``rows = K R``): a bound team's memory tiled the same way, any other team itself."""
    if not isinstance(team, BoundTeam) or rows == team.memory.shape[0]:
        return team
    R = team.memory.shape[0]
    if rows % R:
        raise CmbaError(f"{rows} problem rows are not a tiling of the team's {R} memory rows")
    return team.take(np.tile(np.arange(R), rows // R))


def policy(team, obs: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``team(obs)`` of the problem rows ``rows``: a :class:`BoundTeam` reads those rows' memory."""
    return team(obs, rows=rows) if isinstance(team, BoundTeam) else team(obs)


def advance(team, obs: torch.Tensor, rows: torch.Tensor | None = None):
    """The team one step later, having observed ``obs`` (rows ``rows``): a bound recurrent team's memory
    moves (:meth:`BoundTeam.after`, rows laid out as ``obs``'s); any other team is itself."""
    return team.after(obs, rows) if isinstance(team, BoundTeam) else team


def rows_of(team, rows: torch.Tensor | np.ndarray):
    """The team of the problem rows ``rows`` (a tiling ``np.tile(obs, (K, 1))`` is ``rows =
    arange(B).repeat(K)``): a bound team's memory rows taken, any other team itself."""
    return team.take(rows) if isinstance(team, BoundTeam) else team


def actions_of(team, obs: torch.Tensor, agents: Sequence[int], rows: torch.Tensor | None = None) -> torch.Tensor:
    """The columns of ``agents`` (in that order) of the joint action ``team(obs)``: a :class:`Team`
    runs only those actors (:meth:`Team.actions_of`); any other team-like object (a ``task`` and a
    differentiable call, e.g. :class:`~cmba_opt.agents.adversary.AdversaryInSeat`) runs whole and is
    sliced. A :class:`BoundTeam` reads the memory of the rows ``rows``."""
    if isinstance(team, BoundTeam):
        return team.actions_of(obs, agents, rows)
    if isinstance(team, Team):
        return team.actions_of(obs, agents)
    sl = team.task.act_slices
    return team(obs)[..., [c for i in agents for c in range(sl[i].start, sl[i].stop)]]


def _slices(dims: Sequence[int]) -> list[slice]:
    out, a = [], 0
    for d in dims:
        out.append(slice(a, a + d))
        a += d
    return out


def _memory_dim(actor: nn.Module, i: int) -> int:
    """The width ``h_i`` of a recurrent actor's memory (its ``memory_dim``), 0 for a feed-forward one."""
    h = getattr(actor, "memory_dim", 0)
    if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 0:
        raise CmbaError(f"actor {i} declares memory_dim = {h!r}; a recurrent actor's memory width is an integer > 0")
    return int(h)


def _probe_out_dim(actor: nn.Module, i: int, d: int, h: int = 0) -> int:
    """The action width of ``actor`` on a batch of two zero observations of width ``d`` (and zero
    memory of width ``h`` for a recurrent actor, which must return ``(action, memory)``)."""
    try:
        with torch.no_grad():
            out = actor(torch.zeros(2, d), torch.zeros(2, h)) if h else actor(torch.zeros(2, d))
    except Exception as exc:  # a foreign module: any failure on the task's shape is a layout mismatch
        raise CmbaError(f"actor {i} fails on a (2, {d}) observation batch, the layout of agent {i} "
                        f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip
    if h:
        if not (isinstance(out, tuple) and len(out) == 2 and all(torch.is_tensor(x) for x in out)):
            raise CmbaError(f"actor {i} declares a memory (memory_dim {h}) but does not return (action, memory)")
        out, mem = out
        if tuple(mem.shape) != (2, h):
            raise CmbaError(f"actor {i} returns a memory {tuple(mem.shape)} for a (2, {h}) memory; expected (2, {h})")
    if not torch.is_tensor(out) or out.ndim != 2 or out.shape[0] != 2:
        got = tuple(out.shape) if torch.is_tensor(out) else type(out).__name__
        raise CmbaError(f"actor {i} returns {got} for a (2, {d}) observation batch; expected (2, m) actions")
    return int(out.shape[1])


def _is_differentiable(actor: nn.Module, d: int, h: int = 0) -> bool:
    """Whether the action of ``actor`` carries a gradient back to its observation (a torch graph)."""
    x = torch.zeros(1, d, requires_grad=True)
    try:
        with torch.enable_grad():
            out = actor(x, torch.zeros(1, h))[0] if h else actor(x)
    except Exception:
        return False
    return torch.is_tensor(out) and out.requires_grad
