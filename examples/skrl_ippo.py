"""Train a small IPPO team with skrl on a MaMuJoCo task, save it skrl's way, judge it with cmba.

    python examples/skrl_ippo.py --task HalfCheetah-2x3 --out runs/skrl-hc
    cmba evaluate --task HalfCheetah-2x3 --agents skrl:runs/skrl-hc/agent.pt --episodes 16
    cmba report --task HalfCheetah-2x3 --agents skrl:runs/skrl-hc/agent.pt --eps 0.1 --out runs/skrl-hc/report

(``--report runs/skrl-hc/report`` runs that report at the end of the script.)

The team, as skrl's multi-agent examples build it: per agent a Gaussian policy (an MLP mean, a
state-independent ``log_std``; :class:`Policy`) and a value network, skrl's IPPO with a running
standard scaler on each agent's observation. The file is skrl's checkpoint (``agent.save(PATH)``:
every agent's state dicts, the scaler's running statistics among them), with a
``cmba_layout.json`` beside it naming the task and the policy class (``model``,
``model_kwargs``); ``--agents skrl:PATH`` rebuilds the policies and folds the scaler into each
agent's module (:mod:`cmba_opt.agents.libraries`). The script ends by running the saved agent in
skrl's own evaluation step (``agent.act`` and the trainer's rule: the mean actions unless
``stochastic_evaluation``) on the reset seeds of ``cmba evaluate --seed 0``, writes those returns and
the largest difference between the actions ``--agents skrl:PATH`` takes and skrl's on skrl's own
trajectories (float32 rounding); ``cmba evaluate`` gets the same returns up to the drift of those
roundings over 1000 chaotic steps (``docs/agents.md``).

Needs the ``skrl`` extra (``pip install skrl``). One CPU thread (the wall time of the default 200k
steps is in ``docs/agents.md``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from skrl.memories.torch import RandomMemory
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
from skrl.resources.preprocessors.torch import RunningStandardScaler
from skrl.trainers.torch import SequentialTrainer
from torch import nn

from cmba_opt.agents import load_agents
from cmba_opt.agents.libraries import action_agreement
from cmba_opt.evaluation import episode_seeds
from cmba_opt.tasks import get_task


class Policy(GaussianMixin, Model):
    """``N(mu(o), diag(exp(log_std))^2)``: ``mu`` a ``hidden x hidden`` tanh MLP."""

    def __init__(self, observation_space, action_space, device=None, hidden: int = 64) -> None:
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        GaussianMixin.__init__(self, clip_actions=False, clip_log_std=True, min_log_std=-20.0, max_log_std=2.0)
        self.net = nn.Sequential(nn.Linear(self.num_observations, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                                 nn.Tanh(), nn.Linear(hidden, self.num_actions))  # fmt: skip
        self.log_std_parameter = nn.Parameter(torch.zeros(self.num_actions))

    def compute(self, inputs, role=""):
        return self.net(inputs["observations"]), {"log_std": self.log_std_parameter}


class Value(DeterministicMixin, Model):
    def __init__(self, observation_space, device=None, hidden: int = 64) -> None:
        Model.__init__(self, observation_space=observation_space, action_space=None, device=device)
        DeterministicMixin.__init__(self, clip_actions=False)
        self.net = nn.Sequential(nn.Linear(self.num_observations, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                                 nn.Tanh(), nn.Linear(hidden, 1))  # fmt: skip

    def compute(self, inputs, role=""):
        return self.net(inputs["observations"]), {}


def make_env(task):
    from skrl.envs.wrappers.torch import wrap_env

    return wrap_env(task.make_env(), wrapper="pettingzoo")


def make_agent(env, hidden: int, rollouts: int, lr: float) -> IPPO:
    agents = env.possible_agents
    models = {a: {"policy": Policy(env.observation_space(a), env.action_space(a), env.device, hidden),
                  "value": Value(env.observation_space(a), env.device, hidden)} for a in agents}  # fmt: skip
    memories = {a: RandomMemory(memory_size=rollouts, num_envs=env.num_envs, device=env.device) for a in agents}
    cfg = IPPO_CFG(rollouts=rollouts, learning_epochs=8, mini_batches=4, learning_rate=lr, discount_factor=0.99,
                   gae_lambda=0.95, entropy_loss_scale=0.0, value_loss_scale=1.0,
                   observation_preprocessor={a: RunningStandardScaler for a in agents},
                   observation_preprocessor_kwargs={a: {"size": env.observation_space(a), "device": env.device}
                                                    for a in agents},
                   value_preprocessor={a: RunningStandardScaler for a in agents},
                   value_preprocessor_kwargs={a: {"size": 1, "device": env.device} for a in agents},
                   # skrl 2.1 refuses an empty per-agent dict: every dict-valued setting is given per agent
                   state_preprocessor_kwargs={a: {} for a in agents},
                   learning_rate_scheduler_kwargs={a: {} for a in agents})  # fmt: skip
    cfg.experiment.write_interval = 0
    cfg.experiment.checkpoint_interval = 0
    return IPPO(possible_agents=agents, models=models, memories=memories, observation_spaces=env.observation_spaces,
                state_spaces=env.state_spaces, action_spaces=env.action_spaces, device=env.device, cfg=cfg)  # fmt: skip


def own_evaluation(task, agent: IPPO, seed: int, episodes: int, max_steps: int | None = None, trace: bool = False):
    """The agent in skrl's own evaluation step (mean actions) on ``cmba evaluate --seed seed``'s reset
    seeds: the returns, and with ``trace`` each episode's ``(observations (T, D), actions (T, A))`` too."""
    env, out, traces = make_env(task), [], []
    agent.enable_training_mode(False)
    with torch.no_grad():
        for s in episode_seeds(seed, episodes):
            env._seed = int(s)  # the wrapper resets with its seed once, then unseeded
            obs, _ = env.reset()
            total, seen, taken = 0.0, [], []
            T = max_steps or task.max_episode_steps
            for t in range(T):
                actions, outputs = agent.act(obs, {a: None for a in obs}, timestep=t, timesteps=T)
                actions = {a: outputs[a].get("mean_actions", actions[a]) for a in actions}
                seen.append(torch.cat([obs[a].reshape(-1) for a in task.agents]).numpy())
                taken.append(torch.cat([actions[a].reshape(-1) for a in task.agents]).numpy())
                obs, rew, term, trunc, _ = env.step(actions)
                total += float(rew[task.agents[0]].double().sum())
                if any(bool(x.any()) for x in term.values()) or any(bool(x.any()) for x in trunc.values()):
                    break
            out.append(total)
            traces.append((np.stack(seen), np.stack(taken)))
    env.close()
    return (out, traces) if trace else out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="HalfCheetah-2x3")
    p.add_argument("--timesteps", type=int, default=200_000)
    p.add_argument("--rollouts", type=int, default=2048)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--report", type=Path, default=None,
                   help="then run `cmba report` on the saved team into this directory (eps 0.1, --report-episodes "
                        "per cell; it fits a critic for the team first: hours on 2 cores, docs/agents.md)")  # fmt: skip
    p.add_argument("--report-episodes", type=int, default=8)
    args = p.parse_args()
    if args.report is not None and args.report_episodes < 1:
        p.error(f"--report-episodes must be >= 1, got {args.report_episodes}")

    # ---- seeding: skrl's global seed (torch, numpy, the environment's first reset)
    from skrl.utils import set_seed

    set_seed(args.seed)
    torch.set_num_threads(1)
    task = get_task(args.task)
    env = make_env(task)
    agent = make_agent(env, args.hidden, args.rollouts, args.lr)
    trainer = SequentialTrainer(env=env, agents=agent, cfg={"timesteps": args.timesteps, "headless": True,
                                                            "disable_progressbar": True})  # fmt: skip
    t0 = time.time()
    trainer.train()
    wall = time.time() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    agent.save(str(args.out / "agent.pt"))  # skrl's way: every agent's state dicts
    layout = {"task": task.name, "agent_obsk": task.agent_obsk, "model": "examples.skrl_ippo:Policy",
              "model_kwargs": {"hidden": args.hidden}, "mean_actions": True}  # fmt: skip
    (args.out / "cmba_layout.json").write_text(json.dumps(layout, indent=1) + "\n")
    returns, traces = own_evaluation(task, agent, 0, args.eval_episodes, trace=True)
    summary = {"task": task.name, "timesteps": args.timesteps, "wall_s": round(wall, 1), "seed": args.seed,
               "skrl_eval_seed": 0, "skrl_eval_returns": returns,
               "cmba_action_agreement": action_agreement(load_agents(f"skrl:{args.out / 'agent.pt'}", task), traces)}  # fmt: skip
    (args.out / "train.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary))
    if args.report is not None:
        from cmba_opt.report.robustness import robustness_report

        print(robustness_report(task, agents=f"skrl:{args.out / 'agent.pt'}", eps=[0.1], episodes=args.report_episodes,
                                out=args.report, workers=1))  # fmt: skip


if __name__ == "__main__":
    main()
