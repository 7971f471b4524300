"""Teams trained with the maintained PyTorch MARL stacks, loaded as the engine's :class:`Team` (issue 30).

``--agents torchrl:PATH``: a TorchRL policy saved TorchRL's way, ``torch.save(policy, PATH)`` (a
``TensorDictModule`` such as a ``ProbabilisticActor``), that reads ``(group, "observation")`` and
writes ``(group, "action")`` for the groups of ``torchrl.envs.PettingZooWrapper`` on the task's
MaMuJoCo environment. A ``cmba_layout.json`` beside it states the task (``task``, ``agent_obsk``)
and the ``group_map`` (``{group: [agent names in the group's order]}``); without it the wrapper's
default is assumed (one group ``agent`` of every agent in the task's order). Agent ``i`` of group
``g`` at position ``j`` acts with the policy's action ``j`` of ``g`` under TorchRL's deterministic
exploration (the distribution's mode: what TorchRL's own evaluation runs), the group's other
observations zero; the load checks that the policy is decentralised (agent ``j``'s action does not
move when the others' observations do) and refuses it otherwise, since the evaluator feeds each
agent its own, possibly perturbed, observation.

``--agents skrl:PATH``: a multi-agent skrl checkpoint saved skrl's way, ``agent.save(PATH)`` (IPPO,
MAPPO: per agent name the state dicts of ``policy`` and, when it was trained with one, its
``observation_preprocessor``, a ``RunningStandardScaler``). skrl stores weights, not architectures,
so the ``cmba_layout.json`` beside it names the policy class (``model``: ``package.module:Class``,
built as ``Class(observation_space, action_space, device, **model_kwargs)``, a skrl
``GaussianMixin`` or ``DeterministicMixin`` model) besides the task. Agent ``i`` acts with
``policy.act({"observations": scaler(o_i)})``'s ``mean_actions`` (skrl's evaluation rule without
``stochastic_evaluation``), the scaler folded into the agent's module; a Gaussian policy samples
``mean + exp(log_std) z`` in ``mode = "sample"``.

Both kinds of module are differentiable (torch operations), so every attack runs on them. The
libraries are optional extras (``pip install torchrl`` / ``pip install skrl``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cmba_opt.agents.outside import LAYOUT_FILE, check_layout
from cmba_opt.agents.team import Team
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

LIBRARIES = ("torchrl", "skrl")


def _need(module: str, extra: str):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        raise CmbaError(f"--agents {extra}:PATH needs the {extra} package: pip install {extra}") from None


class TorchRLAgent(nn.Module):
    """Agent at position ``index`` of ``group`` (of ``size`` agents, observation width ``obs_dim``)
    through the TorchRL ``policy``: ``a = policy({(group, "observation"): x})[(group, "action")][:, index]``
    with ``x[:, index] = o`` and the group's other rows zero, under deterministic exploration.

    A recurrent policy (``states``: its group state keys with their per-agent shapes, e.g.
    ``{"recurrent_state": (1, 64)}`` of :class:`~cmba_opt.agents.torchrl_modules.GroupGRU` or TorchRL's
    ``GRUModule``/``LSTMModule``) makes a recurrent actor, ``(o, h) -> (a, h')``, whose memory is
    ``[is_init, state_1, state_2, ...]`` flattened: ``is_init`` is 1 at an episode's start (what
    TorchRL's ``InitTracker`` writes at a reset) and 0 after, the states start at zero (what its
    ``TensorDictPrimer`` writes) and ``h'`` holds the policy's ``("next", group, key)``."""

    def __init__(self, policy: nn.Module, group: str, index: int, size: int, obs_dim: int,
                 states: dict[str, tuple[int, ...]] | None = None, init_keys: tuple = ()) -> None:  # fmt: skip
        super().__init__()
        self.policy, self.group, self.index, self.size, self.obs_dim = policy, group, int(index), int(size), int(obs_dim)
        self.states = {k: tuple(int(d) for d in v) for k, v in (states or {}).items()}
        self.init_keys = tuple(init_keys)
        self.widths = [math.prod(v) for v in self.states.values()]
        self.memory_dim = 1 + sum(self.widths) if self.states else 0

    def initial_memory(self, batch: int) -> torch.Tensor:
        h = torch.zeros(batch, self.memory_dim)
        h[:, 0] = 1.0
        return h

    def _inputs(self, obs: torch.Tensor, memory: torch.Tensor | None):
        from tensordict import TensorDict

        B, rows = obs.shape[0], torch.tensor([self.index], device=obs.device)
        x = obs.new_zeros(B, self.size, self.obs_dim).index_copy(1, rows, obs[:, None])
        td = TensorDict({(self.group, "observation"): x}, batch_size=[B])
        if memory is not None:
            init = memory[:, :1] > 0.5
            for key in self.init_keys:  # a root flag (B, 1) or the group's (B, size, 1)
                td.set(key, init if len(key) == 1 else init[:, None].expand(B, self.size, 1))
            at = 1
            for (key, shape), w in zip(self.states.items(), self.widths):
                h = memory[:, at:at + w].reshape(B, 1, *shape)
                td.set((self.group, key), obs.new_zeros(B, self.size, *shape).index_copy(1, rows, h))
                at += w
        return td

    def forward(self, obs: torch.Tensor, memory: torch.Tensor | None = None):
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(self._inputs(obs, memory if self.states else None))
        action = out.get((self.group, "action"))[:, self.index]
        if not self.states:
            return action
        nxt = [out.get(("next", self.group, k))[:, self.index].reshape(obs.shape[0], -1) for k in self.states]
        return action, torch.cat([obs.new_zeros(obs.shape[0], 1), *nxt], dim=1)


def load_torchrl(path: str, task: TaskSpec) -> Team:
    """The team of a saved TorchRL policy (module docstring)."""
    _need("torchrl", "torchrl")
    p = Path(path)
    if not p.is_file():
        raise CmbaError(f"--agents torchrl:{path}: no such file (a policy saved with torch.save(policy, PATH))")
    try:
        policy = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CmbaError(f"--agents torchrl:{path} is not a loadable torch.save file ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip
    in_keys = [tuple(k) if isinstance(k, tuple) else (k,) for k in getattr(policy, "in_keys", [])]
    out_keys = [tuple(k) if isinstance(k, tuple) else (k,) for k in getattr(policy, "out_keys", [])]
    if not in_keys:
        raise CmbaError(f"--agents torchrl:{path} holds a {type(policy).__name__}, not a TensorDict policy (in_keys)")
    layout = _layout(p)
    group_map: dict[str, list[str]] = layout.pop("group_map", None) or {"agent": list(task.agents)}
    check_layout(layout, task, str(p))
    states, init_keys = _recurrent_keys(in_keys, out_keys, group_map, path)
    if states:
        states = _state_shapes(policy, group_map, task, states, init_keys, path)
    where: dict[str, tuple[str, int, int]] = {}
    for g, names in group_map.items():
        if (g, "action") not in out_keys:
            raise CmbaError(f"torchrl:{path}: the policy writes {out_keys}, not the action of group {g!r}")
        for j, name in enumerate(names):
            where[name] = (g, j, len(names))
    missing = [a for a in task.agents if a not in where]
    if missing:
        raise CmbaError(f"torchrl:{path}: the group map {group_map} has no agent {missing[0]} of {task.name}")
    policy.eval()
    for m in policy.modules():  # the engine reads actions only: no log-probability per call (20% of a call)
        if hasattr(m, "return_log_prob"):
            m.return_log_prob = False
    actors = [TorchRLAgent(policy, *where[a], d, states.get(where[a][0]), init_keys) for a, d in zip(task.agents, task.obs_dims)]
    for i, actor in enumerate(actors):
        _check_decentralised(actor, i, path)
    return Team(task, actors, meta={"kind": "torchrl", "source": str(p), "group_map": group_map})


def _recurrent_keys(in_keys, out_keys, group_map, path: str):
    """The policy's recurrent state keys per group (an input ``(g, k)`` whose ``("next", g, k)`` it
    writes) and its episode-start flags (inputs ending in ``is_init``); refuses any other input."""
    states: dict[str, list[str]] = {}
    init_keys, other = [], []
    for k in in_keys:
        if len(k) == 2 and k[1] == "observation" and k[0] in group_map:
            continue
        if k[-1] == "is_init":
            init_keys.append(k)
        elif len(k) == 2 and k[0] in group_map and ("next", *k) in out_keys:
            states.setdefault(k[0], []).append(k[1])
        else:
            other.append(k)
    if other:
        raise CmbaError(f"torchrl:{path}: the policy reads {other[0]}, neither its groups' observations, a recurrent state "
                        "(g, key) whose (\"next\", g, key) it writes, nor an is_init flag")  # fmt: skip
    if states and not init_keys:
        raise CmbaError(f"torchrl:{path}: the policy carries a recurrent state {next(iter(states.items()))} but reads no "
                        "is_init flag (TorchRL's InitTracker), so its episode start is not defined")  # fmt: skip
    return states, tuple(init_keys)


def _state_shapes(policy, group_map, task: TaskSpec, states, init_keys, path: str) -> dict[str, dict[str, tuple]]:
    """Each group's recurrent state shapes per agent, read from one step of the policy at an episode's
    start (states absent, ``is_init`` true: TorchRL's recurrent modules start from zeros then)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict({}, batch_size=[1])
    for g, names in group_map.items():
        d = task.obs_dims[task.agents.index(names[0])]
        td.set((g, "observation"), torch.zeros(1, len(names), d))
    for key in init_keys:
        g = key[0] if len(key) == 2 else None
        td.set(key, torch.ones(1, *((len(group_map[g]),) if g else ()), 1, dtype=torch.bool))
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = policy(td)
        return {g: {k: tuple(out.get(("next", g, k)).shape[2:]) for k in keys} for g, keys in states.items()}
    except Exception as exc:
        raise CmbaError(f"torchrl:{path}: one step of the recurrent policy from an episode's start (no state, is_init "
                        f"true) failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip


def action_agreement(team: Team, traces) -> float:
    """``max |a_cmba(o) - a_lib(o)|`` of a loaded library ``team`` over the library's own evaluation
    trajectories ``traces`` = ``[(observations (T, D), actions (T, A)), ...]`` (a recurrent team's
    memory carried along each trajectory from its start): the same policy differs by float32
    rounding only (the batch shapes differ); returns over long episodes drift apart from such
    roundings, as any two float paths through a chaotic simulation do."""
    import numpy as np

    worst = 0.0
    for o, a in traces:
        o = np.asarray(o, np.float32)
        if team.recurrent:
            memory, mine = team.initial_memory(1).cpu().numpy(), []
            for t in range(len(o)):
                act, memory = team.step_numpy(o[t : t + 1], memory)
                mine.append(act[0])
            mine = np.stack(mine)
        else:
            mine = team.act_numpy(o)
        worst = max(worst, float(np.abs(mine - a).max()))
    return worst


def is_library_spec(spec: str) -> bool:
    """Whether ``spec`` names a library's saved team (``torchrl:PATH`` or ``skrl:PATH``)."""
    return spec.split(":", 1)[0] in LIBRARIES and ":" in spec


def library_files(spec: str) -> list[Path]:
    """The files a library team is made of (what a results store's cell hashes): the saved policy or
    checkpoint, its ``cmba_layout.json`` and, for skrl, the source of the policy class."""
    import importlib.util

    from cmba_opt.agents.outside import with_cwd_on_path

    path = Path(spec.split(":", 1)[1])
    files = [path] + ([path.with_name(LAYOUT_FILE)] if path.with_name(LAYOUT_FILE).exists() else [])
    model = _layout(path).get("model") if path.exists() else None
    if model and ":" in str(model):
        with_cwd_on_path()
        found = importlib.util.find_spec(str(model).split(":")[0])
        if found is not None and found.origin and Path(found.origin).exists():
            files.append(Path(found.origin))
    missing = [f for f in files if not f.exists()]
    if missing:
        raise CmbaError(f"--agents {spec}: {missing[0]} does not exist")
    return files


def _layout(policy_path: Path) -> dict[str, Any]:
    f = policy_path.with_name(LAYOUT_FILE)
    return json.loads(f.read_text()) if f.exists() else {}


def _check_decentralised(actor: TorchRLAgent, i: int, path: str) -> None:
    """Refuse a policy whose action (or next state) of ``actor``'s agent moves with its group's other
    observations or states."""
    if actor.size == 1:
        return
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    g = torch.Generator().manual_seed(0)
    memory = None
    if actor.states:
        memory = torch.randn(4, actor.memory_dim, generator=g)
        memory[:, 0] = 0.0  # mid-episode: the states are read
    x = actor._inputs(torch.randn(4, actor.obs_dim, generator=g), memory)
    y = x.clone()
    others = [j for j in range(actor.size) if j != actor.index]
    for key in [(actor.group, "observation")] + [(actor.group, k) for k in actor.states]:
        v = y.get(key).clone()
        v[:, others] = torch.randn(v[:, others].shape, generator=g)
        y.set(key, v)
    outs = [(actor.group, "action")] + [("next", actor.group, k) for k in actor.states]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = actor.policy(x), actor.policy(y)
    if not all(torch.allclose(a.get(k)[:, actor.index], b.get(k)[:, actor.index], atol=1e-6) for k in outs):
        raise CmbaError(f"torchrl:{path}: agent {i}'s action moves with the other agents' observations (a centralised "
                        "policy): the engine attacks decentralised teams, each agent acting on its own observation")  # fmt: skip


class SkrlAgent(nn.Module):
    """One agent of a skrl checkpoint: ``a = policy.act({"observations": scaler(o)})[1]["mean_actions"]``
    (``scaler`` the identity when the agent was trained without one)."""

    def __init__(self, policy: nn.Module, scaler: nn.Module | None) -> None:
        super().__init__()
        from skrl.models.torch import GaussianMixin

        self.policy, self.scaler = policy, scaler
        self.stochastic = isinstance(policy, GaussianMixin)  # a mean and a log_std; else deterministic

    def _inputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        # the scaler runs under no_grad by default: the attacks need its gradient
        return {"observations": obs if self.scaler is None else self.scaler(obs, no_grad=False)}

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(self._inputs(obs), role="policy")[1].get("mean_actions")

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """skrl's Gaussian sample ``mean + exp(log_std) z`` with the given standard normal ``z``."""
        _, out = self.policy.act(self._inputs(obs), role="policy")
        a = out["mean_actions"] + out["log_std"].exp() * noise
        if getattr(self.policy, "_g_clip_actions", False):  # GaussianMixin(clip_actions=True), as skrl's act clips
            a = torch.clamp(a, min=self.policy._g_min_actions, max=self.policy._g_max_actions)
        return a


def load_skrl(path: str, task: TaskSpec) -> Team:
    """The team of a skrl multi-agent checkpoint (module docstring)."""
    _need("skrl", "skrl")
    import importlib

    from cmba_opt.agents.outside import with_cwd_on_path

    p = Path(path)
    if not p.is_file():
        raise CmbaError(f"--agents skrl:{path}: no such file (a checkpoint written by agent.save(PATH))")
    layout = _layout(p)
    model, kwargs = layout.pop("model", None), layout.pop("model_kwargs", {}) or {}
    layout.pop("mean_actions", None)
    if not model or ":" not in str(model):
        raise CmbaError(f"skrl:{path}: skrl saves weights, not models: {LAYOUT_FILE} beside it must name the policy "
                        "class, \"model\": \"package.module:Class\" (and \"model_kwargs\")")  # fmt: skip
    check_layout(layout, task, str(p))
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CmbaError(f"--agents skrl:{path} is not a loadable checkpoint ({type(exc).__name__})") from None
    missing = [a for a in task.agents if not (isinstance(ckpt, dict) and isinstance(ckpt.get(a), dict)
                                              and "policy" in ckpt[a])]  # fmt: skip
    if missing:
        raise CmbaError(f"skrl:{path} has no policy of agent {missing[0]} of {task.name} (a multi-agent checkpoint "
                        "holds {agent: {'policy': ...}})")  # fmt: skip
    mod_name, cls_name = str(model).split(":")
    with_cwd_on_path()
    try:
        cls = getattr(importlib.import_module(mod_name), cls_name)
    except (ImportError, AttributeError) as exc:
        raise CmbaError(f"skrl:{path}: cannot import the policy class {model} ({exc})") from None
    from skrl.resources.preprocessors.torch import RunningStandardScaler

    env = task.make_env()
    try:
        spaces = {a: (env.observation_space(a), env.action_space(a)) for a in task.agents}
    finally:
        env.close()
    actors = []
    for a in task.agents:
        policy = cls(spaces[a][0], spaces[a][1], "cpu", **kwargs)
        try:
            policy.load_state_dict(ckpt[a]["policy"])
        except RuntimeError as exc:
            raise CmbaError(f"skrl:{path}: agent {a}'s policy weights do not fit {model}({kwargs}): "
                            f"{str(exc).splitlines()[0]}") from None  # fmt: skip
        scaler = None
        if "observation_preprocessor" in ckpt[a]:
            scaler = RunningStandardScaler(size=spaces[a][0], device="cpu")
            scaler.load_state_dict(ckpt[a]["observation_preprocessor"])
            scaler.eval()
        policy.eval()
        actors.append(SkrlAgent(policy, scaler))
    return Team(task, actors, meta={"kind": "skrl", "source": str(p), "model": model})
