"""The shipped zoo: trained artifacts per task under ``cmba_opt/zoo/<task>/``.

``agents.safetensors`` (+ ``agents.json``) holds the MADDPG team; other artifacts (dynamics
models, adversarial policies) live beside it under their own stems.
"""

from __future__ import annotations

from pathlib import Path

from cmba_opt.errors import CmbaError
from cmba_opt.nn import weights_path
from cmba_opt.tasks import TaskSpec

ZOO_DIR = Path(__file__).resolve().parent.parent / "zoo"


def zoo_path(task: TaskSpec, stem: str) -> Path:
    """Path (without suffix) of artifact ``stem`` of ``task`` in the zoo; errors if it is not shipped."""
    path = ZOO_DIR / task.name / stem
    if not weights_path(path).exists():
        if stem.startswith("agents-"):  # a named team (--agents zoo:NAME): say which teams there are
            spec = f"zoo:{stem[len('agents-'):]}"
            here = ["zoo"] + sorted(f"zoo:{p.stem[len('agents-'):]}" for p in (ZOO_DIR / task.name).glob("agents-*.safetensors"))
            elsewhere = sorted(p.parent.name for p in ZOO_DIR.glob(f"*/{stem}.safetensors"))
            raise CmbaError(
                f"the zoo has no team {spec!r} for {task.name} (its teams for {task.name}: {', '.join(here)}; "
                f"{spec!r} is shipped for: {', '.join(elsewhere) or 'no task'}); use one of them, --agents random "
                "or a checkpoint path"
            )
        shipped = sorted(p.name for p in ZOO_DIR.glob("*") if p.is_dir()) if ZOO_DIR.exists() else []
        raise CmbaError(
            f"the zoo has no {stem!r} for {task.name} (tasks with artifacts: {', '.join(shipped) or 'none'}); "
            f"use --agents random or a checkpoint path"
        )
    return path
