"""Teams trained outside the engine: one TorchScript file per agent, or a Python factory.

``load_agents`` (:mod:`cmba_opt.agents`) takes, besides ``random``, ``zoo`` and a cmba checkpoint:

- **TorchScript**: a directory holding ``agent_0.pt``, ``agent_1.pt``, ... (one file per agent, in
  the task's agent order), or a path pattern with ``{i}`` (``exports/hc/actor_{i}.pt``);
- **a factory**: ``package.module:function`` (importable from the Python path or the working
  directory), called as ``function(task)`` with the
  :class:`~cmba_opt.tasks.TaskSpec`, returning one torch module per agent (a list), or a dict
  ``{"actors": [...], "layout": {...}}``.

Each actor maps the agent's raw MaMuJoCo observation ``(B, d_i)`` (the order of
``env.observation_space(agent)``, no normalisation outside the module: a normaliser belongs inside
the module) to its action ``(B, m_i)`` in ``[-1, 1]``. The shapes are checked on load by
:class:`~cmba_opt.agents.Team`. A *layout* (written by :func:`export_torchscript` into each file
as ``cmba_layout.json``, or returned by a factory) states what the team was trained on, and is
checked field by field against the task: ``task``, ``agent_obsk``, ``agents``, ``obs_dims``,
``act_dims`` and ``observation`` (``"raw"``; anything else is refused); a parameter-shared team
(:class:`~cmba_opt.agents.actors.SharedActor`) declares ``parameter_sharing`` = ``{"obs_pad": P,
"agent_id": "one_hot", "n_agents": n}``, checked against the task's widths and agent count.

A factory may also return plain callables (numpy in, numpy out) for policies that are not torch
modules (:class:`CallableActor`). Gradient attacks (cMBA with every backend, MAD, and Lin et al.'s
attack, whose observation step descends the victim's policy) need actions that carry a gradient
back to the observation; a module that detaches, or a callable, gets the noise attacks and a
one-line error for the gradient ones (:attr:`Team.differentiable`).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cmba_opt.agents.team import Team
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

LAYOUT_FILE = "cmba_layout.json"
_FACTORY_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


def task_layout(task: TaskSpec) -> dict[str, Any]:
    """The observation layout of ``task`` the engine feeds each actor."""
    return {"task": task.name, "agent_obsk": task.agent_obsk, "agents": list(task.agents),
            "obs_dims": list(task.obs_dims), "act_dims": list(task.act_dims), "observation": "raw"}  # fmt: skip


def check_layout(layout: dict[str, Any], task: TaskSpec, source: str) -> None:
    """Refuse a team whose declared ``layout`` differs from ``task``'s in any field it states."""
    want = task_layout(task)
    for key, value in layout.items():
        if key == "agent":
            continue
        if key == "parameter_sharing":
            check_sharing(value, task, source)
            continue
        if key not in want:
            raise CmbaError(f"{source}: unknown layout field {key!r} (known: {', '.join(want)})")
        if value != want[key]:
            hint = "wrap the normaliser into each module" if key == "observation" else "load it for the task it was trained on"
            raise CmbaError(f"{source}: the team was trained with {key} = {value!r}, but {task.name} gives {want[key]!r}: {hint}")


def check_sharing(sharing: Any, task: TaskSpec, source: str) -> None:
    """A parameter-shared team's declared layout (:class:`~cmba_opt.agents.actors.SharedActor`):
    ``{"obs_pad": P, "agent_id": "one_hot", "n_agents": n}``, the padded width at least every agent's
    observation width and the id as long as the task's agent count."""
    if not isinstance(sharing, dict) or sharing.get("agent_id", "one_hot") != "one_hot":
        raise CmbaError(f"{source}: parameter_sharing must be {{'obs_pad': P, 'agent_id': 'one_hot', 'n_agents': n}}, "
                        f"got {sharing!r}")  # fmt: skip
    pad, n = sharing.get("obs_pad"), sharing.get("n_agents", task.n_agents)
    if not isinstance(pad, int) or pad < max(task.obs_dims):
        raise CmbaError(f"{source}: the shared network's padded observation width {pad!r} is smaller than "
                        f"{task.name}'s widest observation {max(task.obs_dims)}: it was trained for another task or obsk")  # fmt: skip
    if n != task.n_agents:
        raise CmbaError(f"{source}: the shared network's agent id has {n} entries, {task.name} has {task.n_agents} agents")


def _is_factory(spec: str) -> bool:
    return _FACTORY_RE.match(spec) is not None and "{i}" not in spec and not Path(spec).exists()


def _pattern(spec: str) -> str:
    """The ``{i}`` path pattern of a TorchScript team (a pattern, or a directory of ``agent_i.pt``)."""
    return spec if "{i}" in spec else str(Path(spec) / "agent_{i}.pt")


def with_cwd_on_path() -> None:
    """Put the working directory on ``sys.path``, so a user's module beside them imports (as ``python -m``)."""
    if os.getcwd() not in sys.path:  # a user's module beside them, as `python -m` would find it
        sys.path.insert(0, os.getcwd())


def is_outside_spec(spec: str) -> bool:
    """Whether ``spec`` names a TorchScript team or a factory (not a cmba checkpoint)."""
    p = Path(spec)
    return "{i}" in spec or (p.is_dir() and (p / "agent_0.pt").exists()) or _is_factory(spec)


def load_outside(spec: str, task: TaskSpec) -> Team:
    """The team of a TorchScript directory or pattern, or of a factory (see module docstring)."""
    if _is_factory(spec):
        return _load_factory(spec, task)
    pattern = _pattern(spec)
    actors = []
    for i in range(task.n_agents):
        path = Path(pattern.replace("{i}", str(i)))
        if not path.exists():
            raise CmbaError(f"no TorchScript file {path} for agent {i} of {task.name} ({task.n_agents} agents)")
        extra = {LAYOUT_FILE: ""}
        try:
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        except Exception as exc:
            raise CmbaError(f"{path} is not a readable TorchScript file ({type(exc).__name__}): export it with "
                            "torch.jit.script or torch.jit.trace and torch.jit.save") from None  # fmt: skip
        if extra[LAYOUT_FILE]:
            layout = json.loads(extra[LAYOUT_FILE])
            check_layout(layout, task, str(path))
            if layout.get("agent", i) != i:
                raise CmbaError(f"{path} holds the actor of agent {layout['agent']}, not of agent {i}")
        actors.append(module)
    return Team(task, actors, meta={"kind": "torchscript", "source": pattern})


def _load_factory(spec: str, task: TaskSpec) -> Team:
    mod_name, fn_name = spec.split(":")
    with_cwd_on_path()
    try:
        fn = getattr(importlib.import_module(mod_name), fn_name)
    except (ImportError, AttributeError) as exc:
        raise CmbaError(f"--agents {spec!r}: cannot import {fn_name} from {mod_name} ({exc}); "
                        "a factory is package.module:function on the Python path") from None  # fmt: skip
    out = fn(task)
    layout = None
    if isinstance(out, dict):
        layout, out = out.get("layout"), out.get("actors")
    if not isinstance(out, (list, tuple)) or not all(isinstance(a, nn.Module) or callable(a) for a in out):
        raise CmbaError(f"factory {spec} must return a list of torch modules or callables (one per agent) or "
                        "{'actors': [...], 'layout': {...}}")  # fmt: skip
    if layout is not None:
        check_layout(layout, task, f"factory {spec}")
    actors = [a if isinstance(a, nn.Module) else CallableActor(a) for a in out]
    return Team(task, actors, meta={"kind": "factory", "source": spec})


class CallableActor(nn.Module):
    """A policy that is not a torch module: ``fn(obs (B, d) numpy float32) -> actions (B, m)``, called
    on numpy arrays. It acts, but no gradient flows through it (:attr:`Team.differentiable` is
    False), so it gets the noise attacks and a one-line error for the gradient ones."""

    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import numpy as np

        out = np.asarray(self.fn(x.detach().cpu().numpy()), dtype=np.float32)
        return torch.as_tensor(out, device=x.device)


def outside_files(spec: str, task: TaskSpec) -> list[Path]:
    """The files an outside team is made of (what a results store's cell hashes): one TorchScript file
    per agent, or the source file of a factory's module."""
    if _is_factory(spec):
        with_cwd_on_path()
        found = importlib.util.find_spec(spec.split(":")[0])
        if found is None or not found.origin or not Path(found.origin).exists():
            raise CmbaError(f"factory {spec}: module {spec.split(':')[0]} is not on the Python path")
        return [Path(found.origin)]
    return [Path(_pattern(spec).replace("{i}", str(i))) for i in range(task.n_agents)]


def export_torchscript(team: Team, directory: str | Path) -> list[Path]:
    """Write ``agent_i.pt`` for each actor of ``team`` (``torch.jit.trace`` on a batch of the agent's
    observation width) with the task's layout."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (actor, d) in enumerate(zip(team.actors, team.task.obs_dims)):
        scripted = torch.jit.trace(actor, torch.zeros(2, d))
        path = out / f"agent_{i}.pt"
        torch.jit.save(scripted, str(path), _extra_files={LAYOUT_FILE: json.dumps({**task_layout(team.task), "agent": i})})
        paths.append(path)
    return paths
