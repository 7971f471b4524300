"""Resumable stages of one long computation: each stage's arrays are saved when it ends, so a run
that is killed and started again with the same arguments goes on from the last finished stage.

A run keeps its partial work in a directory (``OUT.partial`` beside the file it will write) with
``key.json``, the run's arguments. Started again with the same key, a stage already saved is read
back (bit for bit, ``.npz``) instead of computed; started with another key the run is refused in one
line before any work (that directory holds another computation's work, which it would lose). The
directory is removed once the run's result is written.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError

__all__ = ["Stages", "partial_dir", "stage_arrays"]


def partial_dir(out: str | Path) -> Path:
    """The directory of a run's partial work for the result ``out`` (a checkpoint stem)."""
    return Path(f"{out}.partial")


class Stages:
    """The partial work of the run keyed by ``key`` (JSON-serialisable) under ``root``: refused in
    one line when ``root`` holds the work of a run with another key."""

    def __init__(self, root: str | Path, key: dict[str, Any], *, what: str = "run") -> None:
        self.root = Path(root)
        text = json.dumps(key, sort_keys=True, default=str)
        keyfile = self.root / "key.json"
        if self.root.exists():
            if not keyfile.exists() or keyfile.read_text() != text:
                raise CmbaError(f"{self.root} holds the partial work of a {what} with other arguments: rerun that "
                                f"{what} to finish it, or remove {self.root} to start this one")  # fmt: skip
            done = sorted(p.stem for p in self.root.iterdir() if p.name != "key.json" and ".tmp" not in p.name)
            if done:
                print(f"resuming from {self.root}: {', '.join(done)} already computed", file=sys.stderr, flush=True)
        self.root.mkdir(parents=True, exist_ok=True)
        keyfile.write_text(text)

    def path(self, name: str, suffix: str = ".npz") -> Path:
        return self.root / f"{name}{suffix}"

    def arrays(self, name: str, compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """Stage ``name``: its saved arrays, or ``compute()``'s, saved (atomically) before they are returned."""
        path = self.path(name)
        if path.exists():
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        out = compute()
        tmp = self.path(name, ".tmp.npz")
        np.savez(tmp, **out)
        os.replace(tmp, path)
        return out

    def remove(self) -> None:
        """The run's result is written: its partial work goes."""
        shutil.rmtree(self.root, ignore_errors=True)


def stage_arrays(stages: Stages | None, name: str, compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """``stages.arrays(name, compute)``, or ``compute()`` where the run keeps no partial work."""
    return compute() if stages is None else stages.arrays(name, compute)
