"""Speed of agent training on this machine: env steps/s, and MATD3 updates/s batched vs a plain loop.

    python benchmarks/train_speed.py [--tasks T ...] [--batch 128 256] [--updates 100] [--threads 1]

For each task it prints

* ``env``: MaMuJoCo steps/s with uniform random actions (including ``env.state()``);
* ``batched``: ms per update of :class:`cmba_opt.training.maddpg.Learner` (all actors as one grouped
  network, twin critics as one grouped network, see ``cmba_opt/agents/batched.py``);
* ``plain``: ms per update of the same MATD3 update written the usual way (one ``MLP`` per agent,
  two separate critics, a Python loop over agents), and the speed-up ``plain / batched``;
* ``loop``: env steps/s of the whole training loop (act with noise, step, store, update with the
  default ``train_every`` / ``updates_per_train``) measured over a short run after learning starts.

Updates are timed on a buffer of random transitions; the numbers are wall-clock on one thread.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch import nn

from cmba_opt.agents.team import make_actor
from cmba_opt.nn import MLP
from cmba_opt.tasks import PAPER_TASKS, TaskSpec, get_task
from cmba_opt.training.maddpg import Learner, TrainConfig
from cmba_opt.training.replay import ReplayBuffer


class PlainMATD3:
    """Reference MATD3 update: per-agent actors and two critics as separate modules, no batching."""

    def __init__(self, task: TaskSpec, cfg: TrainConfig):
        self.task, self.cfg = task, cfg
        self.actors = nn.ModuleList(make_actor(d, m, cfg.hidden) for d, m in zip(task.obs_dims, task.act_dims))
        inp = task.state_dim + task.act_dim
        self.critics = nn.ModuleList(MLP(inp, 1, cfg.critic_hidden) for _ in range(2))
        self.actors_t = nn.ModuleList(make_actor(d, m, cfg.hidden) for d, m in zip(task.obs_dims, task.act_dims))
        self.critics_t = nn.ModuleList(MLP(inp, 1, cfg.critic_hidden) for _ in range(2))
        self.actors_t.load_state_dict(self.actors.state_dict())
        self.critics_t.load_state_dict(self.critics.state_dict())
        self.aopt = torch.optim.Adam(self.actors.parameters(), lr=cfg.actor_lr)
        self.copt = torch.optim.Adam(self.critics.parameters(), lr=cfg.critic_lr)
        self.idx = [torch.as_tensor(i) for i in task.obs_index]
        self.n = 0

    def act(self, actors, s):
        return torch.cat([a(s[:, i]) for a, i in zip(actors, self.idx)], dim=1)

    def update(self, s, a, r, s2, d):
        cfg = self.cfg
        s, a, r, s2, d = (torch.from_numpy(x) for x in (s, a, r, s2, d))
        with torch.no_grad():
            a2 = self.act(self.actors_t, s2)
            a2 = (a2 + (torch.randn_like(a2) * cfg.target_noise).clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(-1, 1)
            x2 = torch.cat([s2, a2], 1)
            q2 = torch.min(self.critics_t[0](x2), self.critics_t[1](x2)).squeeze(-1)
            y = r + cfg.gamma * (1 - d) * q2
        x = torch.cat([s, a], 1)
        loss = sum(((c(x).squeeze(-1) - y) ** 2).mean() for c in self.critics)
        self.copt.zero_grad()
        loss.backward()
        self.copt.step()
        self.n += 1
        if self.n % cfg.policy_delay == 0:
            aloss = -self.critics[0](torch.cat([s, self.act(self.actors, s)], 1)).mean()
            self.aopt.zero_grad()
            aloss.backward()
            self.aopt.step()
            with torch.no_grad():
                for net, tgt in ((self.actors, self.actors_t), (self.critics, self.critics_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters()):
                        pt.lerp_(p, cfg.tau)


def env_speed(task: TaskSpec, steps: int = 3000) -> float:
    env = task.make_env()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        acts = {a: rng.uniform(-1, 1, m).astype(np.float32) for a, m in zip(task.agents, task.act_dims)}
        _, _, term, trunc, _ = env.step(acts)
        env.state()
        if any(term.values()) or any(trunc.values()):
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def time_updates(learner, buffer: ReplayBuffer, batch: int, n: int) -> float:
    rng = np.random.default_rng(0)
    for _ in range(10):
        learner.update(*buffer.sample(rng, batch))
    t0 = time.perf_counter()
    for _ in range(n):
        learner.update(*buffer.sample(rng, batch))
    return (time.perf_counter() - t0) / n * 1e3


def loop_speed(task: TaskSpec, steps: int, hidden: tuple[int, ...]) -> float:
    """Env steps/s of the real training loop (default config) over ``steps`` steps after learning starts."""
    import tempfile
    from pathlib import Path

    from cmba_opt.training.maddpg import train

    cfg = TrainConfig(learning_starts=1000, eval_every=10**9, checkpoint_every=10**9, hidden=hidden)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(task, steps=1000, seed=0, out=Path(tmp), config=cfg, progress=False)
        t1 = time.perf_counter()
        train(task, steps=1000 + steps, seed=0, out=Path(tmp) / "b", config=cfg, progress=False)
        t2 = time.perf_counter()
    # the second run does the same 1000 random steps and final eval, then `steps` learning steps
    return steps / max((t2 - t1) - (t1 - t0), 1e-9)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    p.add_argument("--batch", type=int, nargs="+", default=[128, 256])
    p.add_argument("--updates", type=int, default=100)
    p.add_argument("--loop-steps", type=int, default=4000, help="0 to skip the training-loop measurement")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256], help="actor hidden widths")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), actors {args.hidden}, critics (256, 256)")
    for name in args.tasks:
        task = get_task(name)
        rng = np.random.default_rng(0)
        buf = ReplayBuffer(20_000, task.state_dim, task.act_dim)
        for _ in range(20_000):
            buf.add(
                rng.standard_normal(task.state_dim),
                rng.uniform(-1, 1, task.act_dim),
                1.0,
                rng.standard_normal(task.state_dim),
                False,
            )
        print(f"{name}: env {env_speed(task):.0f} steps/s")
        for batch in args.batch:
            cfg = TrainConfig(batch_size=batch, hidden=tuple(args.hidden))
            torch.manual_seed(0)
            tb = time_updates(Learner(task, cfg), buf, batch, args.updates)
            tp = time_updates(PlainMATD3(task, cfg), buf, batch, args.updates)
            print(
                f"  batch {batch}: batched {tb:.2f} ms/update ({1e3 / tb:.0f} updates/s), "
                f"plain {tp:.2f} ms/update ({1e3 / tp:.0f} updates/s), speed-up x{tp / tb:.2f}"
            )
        if args.loop_steps:
            print(
                f"  training loop (default config, these actors): {loop_speed(task, args.loop_steps, tuple(args.hidden)):.0f} env steps/s"
            )


if __name__ == "__main__":
    main()
