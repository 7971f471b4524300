"""c-MARL agents: decentralised actors, the shipped zoo, and loading by name."""

from __future__ import annotations

from pathlib import Path

from cmba_opt.agents.outside import export_torchscript, is_outside_spec, load_outside
from cmba_opt.agents.team import Team, make_actor
from cmba_opt.agents.zoo import ZOO_DIR, zoo_path
from cmba_opt.device import resolve_device
from cmba_opt.errors import CmbaError
from cmba_opt.nn import sidecar_path, weights_path
from cmba_opt.tasks import TaskSpec

__all__ = ["Team", "make_actor", "load_agents", "export_torchscript", "ZOO_DIR", "zoo_path"]


def load_agents(spec: str, task: TaskSpec, seed: int = 0, device: str | None = None) -> Team:
    """The team of ``spec`` (see :func:`_load`) on ``device`` (default cpu: not moved)."""
    team = _load(spec, task, seed)
    return team if device in (None, "cpu") else team.to(resolve_device(device))


def _load(spec: str, task: TaskSpec, seed: int) -> Team:
    """``random`` (untrained actors, weights from ``seed``), ``zoo`` (shipped), a checkpoint path, or a
    team trained elsewhere: a TorchScript directory or ``{i}`` pattern, or a factory
    ``package.module:function`` (:mod:`cmba_opt.agents.outside`), or a library's saved policy,
    ``torchrl:PATH`` or ``skrl:PATH`` (:mod:`cmba_opt.agents.libraries`)."""
    if spec == "random":
        return Team.random(task, seed=seed)
    if spec == "zoo":
        return Team.load(zoo_path(task, "agents"), task)
    if spec.startswith("torchrl:"):  # a policy trained with TorchRL (cmba_opt.agents.libraries)
        from cmba_opt.agents.libraries import load_torchrl

        return load_torchrl(spec[len("torchrl:"):], task)
    if spec.startswith("skrl:"):  # a checkpoint of skrl's IPPO or MAPPO (cmba_opt.agents.libraries)
        from cmba_opt.agents.libraries import load_skrl

        return load_skrl(spec[len("skrl:"):], task)
    if spec.startswith("zoo:"):  # another team the zoo ships for the task, e.g. zoo:hardened (cmba harden --ship)
        return Team.load(zoo_path(task, f"agents-{spec[4:]}"), task)
    if is_outside_spec(spec):
        return load_outside(spec, task)
    path = Path(spec)
    if not weights_path(path).exists() and not sidecar_path(path).exists():
        raise CmbaError(
            f"--agents {spec!r} is neither 'random', 'zoo', an existing checkpoint (.safetensors + .json), "
            "a TorchScript directory (agent_0.pt, ...) or pattern ({i}), nor a factory package.module:function"
        )
    return Team.load(path, task)
