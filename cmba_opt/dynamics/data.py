"""Transition data for Algorithm 2: D_train (trained agents) and D_random (uniform random actions).

A data directory holds compressed chunks ``chunk_00000.npz`` with arrays ``s`` ``(N, S)``, ``a``
``(N, A)``, ``s2`` ``(N, S)`` and ``done`` ``(N,)`` (termination), and ``meta.json`` (task, policy,
seed, chunk size, chunks written). Chunk ``k`` is generated from its own seed ``(seed, k)``, so a
killed collection resumes at the first missing chunk and gives the same data as an uninterrupted
run. ``s2`` is always the state the environment reached from ``s`` with ``a``; a reset never
produces a transition (the pair (last state, reset state) is not stored).

This loop is not yet :func:`cmba_opt.evaluation.evaluate` (which reports every reward; this module
reports none, it stores transitions): a chunk is a fixed number of consecutive transitions from one
environment, episodes cut wherever the chunk ends, reset seeds and action noise drawn from the
chunk's own generator, and the state after the last step of an episode kept (the evaluator's traces
hold the state before each step). Going through the evaluator needs a noisy / uniform policy
adaptor, the final states in its traces and a new chunk format; it changes the data a model is
fitted on, so the shipped models would be refitted and re-checked. Left for a later change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

CHUNK = 25_000


def _collect_chunk(task: TaskSpec, team, n: int, seed: tuple[int, int], action_noise: float) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    env = task.make_env()
    S, A = task.state_dim, task.act_dim
    out = {"s": np.zeros((n, S), np.float32), "a": np.zeros((n, A), np.float32)}
    out["s2"], out["done"] = np.zeros((n, S), np.float32), np.zeros(n, bool)
    try:
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        for i in range(n):
            s = np.asarray(env.state())
            if team is None:
                a = rng.uniform(-1.0, 1.0, A)
            else:
                o = np.concatenate([obs[x] for x in task.agents])[None].astype(np.float32)
                a = team.act_numpy(o)[0] + action_noise * rng.normal(size=A)
                a = np.clip(a, -1.0, 1.0)
            obs, _, term, trunc, _ = env.step({x: a[sl].astype(np.float32) for x, sl in zip(task.agents, task.act_slices)})
            out["s"][i], out["a"][i], out["s2"][i] = s, a, env.state()
            out["done"][i] = any(term.values())
            if any(term.values()) or any(trunc.values()):
                obs, _ = env.reset(seed=int(rng.integers(2**31)))
    finally:
        env.close()
    return out


def collect(
    task: TaskSpec,
    policy: str,
    steps: int,
    seed: int,
    out: Path,
    *,
    action_noise: float = 0.1,
    chunk: int = CHUNK,
    progress: bool = True,
    device: str | None = None,
) -> Path:
    """Collect ``steps`` transitions with ``policy`` (``random``, ``zoo`` or a team path, acting on
    ``device``) into ``out``."""
    from cmba_opt.agents import load_agents

    if steps < 1:
        raise CmbaError(f"--steps must be >= 1, got {steps}")
    team = None if policy == "random" else load_agents(policy, task, device=device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "meta.json"
    want = {"task": task.name, "policy": policy, "seed": seed, "chunk": chunk, "action_noise": action_noise}
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        for k, v in want.items():
            if meta.get(k) != v:
                raise CmbaError(f"{out} holds data with {k}={meta.get(k)!r}, not {v!r}: use another --out to keep both")
    else:
        meta = {**want, "steps": 0, "chunks": []}
    n_chunks = -(-steps // chunk)
    bar = tqdm(total=steps, desc=f"collect {task.name} {policy}", disable=not progress, unit="step")
    done = sum(c["n"] for c in meta["chunks"] if c["index"] < n_chunks)
    bar.update(min(done, steps))
    have = {c["index"] for c in meta["chunks"]}
    for k in range(n_chunks):
        n = min(chunk, steps - k * chunk)
        if k in have:
            continue
        data = _collect_chunk(task, team, n, (seed, k), action_noise if team is not None else 0.0)
        name = f"chunk_{k:05d}.npz"
        np.savez_compressed(out / name, **data)
        meta["chunks"].append({"index": k, "file": name, "n": n})
        meta["steps"] = sum(c["n"] for c in meta["chunks"])
        meta_path.write_text(json.dumps(meta, indent=1))
        bar.update(n)
    bar.close()
    return out


def load_transitions(dirs: list[Path] | Path, task: TaskSpec, limit: int | None = None) -> dict[str, np.ndarray]:
    """Concatenate the chunks of data directories (checked against ``task``), at most ``limit`` from each."""
    dirs = [dirs] if isinstance(dirs, (str, Path)) else list(dirs)
    parts: dict[str, list[np.ndarray]] = {"s": [], "a": [], "s2": [], "done": []}
    for d in dirs:
        d = Path(d)
        meta_path = d / "meta.json"
        if not meta_path.exists():
            raise CmbaError(f"{d} is not a transition directory (no meta.json); make one with `cmba collect`")
        meta = json.loads(meta_path.read_text())
        if meta["task"] != task.name:
            raise CmbaError(f"{d} holds transitions of {meta['task']}, not {task.name}")
        left = limit if limit is not None else None
        for c in sorted(meta["chunks"], key=lambda c: c["index"]):
            if left is not None and left <= 0:
                break
            with np.load(d / c["file"]) as z:
                for key in parts:
                    parts[key].append(z[key][:left] if left is not None else z[key])
            if left is not None:
                left -= c["n"]
    if not parts["s"]:
        raise CmbaError(f"no transitions found in {', '.join(map(str, dirs))}")
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if data["s"].shape[1] != task.state_dim or data["a"].shape[1] != task.act_dim:
        raise CmbaError(f"transitions have state {data['s'].shape[1]} / action {data['a'].shape[1]}, not {task.name}'s")
    return data
