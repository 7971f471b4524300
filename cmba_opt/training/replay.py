"""Replay buffer of global transitions ``(s, a, r, s', terminated)``.

Local observations are not stored: in MaMuJoCo every ``o_i`` is ``s[obs_index_i]``, so the actors
gather them from the stored state (:meth:`cmba_opt.agents.batched.BatchedActors.obs`).

Persistence is incremental: :meth:`ReplayBuffer.save_new` writes only the rows added since the
last save, as one ``.npz`` chunk per checkpoint, and :meth:`ReplayBuffer.load_chunks` replays the
chunks in order, so a checkpoint costs ``O(rows since the last one)`` however large the buffer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions (float32)."""

    FIELDS = ("state", "action", "reward", "next_state", "done")

    def __init__(self, capacity: int, state_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.state = np.zeros((self.capacity, state_dim), dtype=np.float32)
        self.action = np.zeros((self.capacity, act_dim), dtype=np.float32)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.next_state = np.zeros((self.capacity, state_dim), dtype=np.float32)
        self.done = np.zeros(self.capacity, dtype=np.float32)
        self.total = 0  # transitions ever added
        self.saved = 0  # transitions already written to chunks

    @property
    def size(self) -> int:
        return min(self.total, self.capacity)

    def add(self, s: np.ndarray, a: np.ndarray, r: float, s2: np.ndarray, done: bool) -> None:
        i = self.total % self.capacity
        self.state[i], self.action[i], self.reward[i], self.next_state[i], self.done[i] = s, a, r, s2, float(done)
        self.total += 1

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, ...]:
        idx = rng.integers(0, self.size, size=batch)
        return self.state[idx], self.action[idx], self.reward[idx], self.next_state[idx], self.done[idx]

    # ------------------------------------------------------------ persistence
    def save_new(self, directory: Path) -> None:
        """Write rows ``[saved, total)`` as chunk ``chunk_<saved>_<total>.npz`` (at most the last ``capacity``)."""
        directory.mkdir(parents=True, exist_ok=True)
        start = max(self.saved, self.total - self.capacity)
        if self.total > start:
            pos = np.arange(start, self.total) % self.capacity
            arrays = {f: getattr(self, f)[pos] for f in self.FIELDS}
            tmp = directory / f"chunk_{start:010d}_{self.total:010d}.tmp.npz"
            np.savez(tmp, **arrays)
            tmp.rename(directory / f"chunk_{start:010d}_{self.total:010d}.npz")
        self.saved = self.total

    def load_chunks(self, directory: Path, upto: int) -> None:
        """Rebuild the buffer from the chunks of ``directory`` covering transitions ``[0, upto)``."""
        self.total = self.saved = 0
        for path in sorted(directory.glob("chunk_*.npz")):
            if path.name.endswith(".tmp.npz"):
                continue
            start, end = (int(x) for x in path.stem.split("_")[1:3])
            if end > upto:  # written after the checkpoint we resume from
                path.unlink()
                continue
            with np.load(path) as data:
                pos = np.arange(start, end) % self.capacity
                for f in self.FIELDS:
                    getattr(self, f)[pos] = data[f]
            self.total = self.saved = end
        if self.total != upto:
            raise RuntimeError(f"replay chunks in {directory} cover {self.total} transitions, checkpoint says {upto}")
