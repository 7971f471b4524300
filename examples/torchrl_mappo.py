"""Train a small MAPPO team with TorchRL on a MaMuJoCo task, save it TorchRL's way, judge it with cmba.

    python examples/torchrl_mappo.py --task HalfCheetah-2x3 --out runs/torchrl-hc
    cmba evaluate --task HalfCheetah-2x3 --agents torchrl:runs/torchrl-hc/policy.pt --episodes 16
    cmba report --task HalfCheetah-2x3 --agents torchrl:runs/torchrl-hc/policy.pt --eps 0.1 --out runs/torchrl-hc/report

(``--report runs/torchrl-hc/report`` runs that report at the end of the script; ``--actor gru`` trains
the recurrent team.)

The team, as TorchRL's multi-agent PPO tutorial builds it: one group ``agent`` holding every agent
(``PettingZooWrapper``'s default group map), a parameter-shared decentralised actor
(``MultiAgentMLP(share_params=True, centralised=False)``) with a ``TanhNormal`` head in
``[-1, 1]``, and a centralised critic on all agents' observations (MAPPO); with ``--actor gru`` the
actor's body is TorchRL's ``GRUModule`` shared by the agents, each with its own hidden state
(:class:`cmba_opt.agents.torchrl_modules.GroupGRU`), learned by PPO on sequences of ``--chunk``
steps that start from the states the collector stored. The observations are normalised inside
the policy by fixed per-agent statistics of ``--norm-steps`` random-action steps (TorchRL's
``ObservationNorm.init_stats``, folded into the policy because the engine feeds raw
observations; ``--norm-steps 0`` feeds them raw). The file is the
policy itself (``torch.save(policy)``, a ``ProbabilisticActor``), with a ``cmba_layout.json``
beside it naming the task and the group map; ``--agents torchrl:PATH`` loads both
(:mod:`cmba_opt.agents.libraries`). The script ends by running the saved policy in TorchRL's own
evaluation loop (``env.rollout`` under ``ExplorationType.DETERMINISTIC``) on the reset seeds of
``cmba evaluate --seed 0``, writes those returns, and the largest difference between the actions
``--agents torchrl:PATH`` takes and TorchRL's on TorchRL's own trajectories (float32 rounding);
``cmba evaluate`` on the same seeds gets the same returns up to the drift of those roundings over
1000 chaotic steps (``docs/agents.md``).

Needs the ``torchrl`` extra (``pip install torchrl``). One CPU thread (the wall time of the default
200k frames is in ``docs/agents.md``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from pettingzoo.utils.wrappers import BaseParallelWrapper
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import (
    DoubleToFloat,
    ExplorationType,
    InitTracker,
    PettingZooWrapper,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, TanhNormal, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from cmba_opt.agents import load_agents
from cmba_opt.agents.libraries import action_agreement
from cmba_opt.evaluation import episode_seeds
from cmba_opt.tasks import get_task

GROUP = "agent"  # PettingZooWrapper's group of agent_0, agent_1, ...


class WithoutInfos(BaseParallelWrapper):
    """MaMuJoCo's per-step ``infos`` hold other keys than its reset's, which TorchRL's wrapper cannot
    stack: the team never reads them, so they are dropped."""

    def reset(self, seed=None, options=None):
        obs, _ = self.env.reset(seed=seed, options=options)
        return obs, {a: {} for a in obs}

    def step(self, actions):
        obs, rew, term, trunc, _ = self.env.step(actions)
        return obs, rew, term, trunc, {a: {} for a in obs}


def make_env(task, memory: int = 0) -> TransformedEnv:
    """The task as TorchRL sees it: the PettingZoo env in one group, observations cast to float32;
    for a recurrent actor of ``memory`` hidden units also ``is_init`` and the group's recurrent state."""
    env = TransformedEnv(PettingZooWrapper(WithoutInfos(task.make_env()), use_mask=False, categorical_actions=False),
                         DoubleToFloat())  # fmt: skip
    if memory:
        from cmba_opt.agents.torchrl_modules import group_primer

        env.append_transform(InitTracker())
        env.append_transform(group_primer(GROUP, task.n_agents, memory))
    return env


def observation_stats(env, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per agent, the mean and standard deviation of the observations over ``steps`` steps of random
    actions (TorchRL's ``ObservationNorm.init_stats``, per agent of the group): ``(n, obs_dim)`` each."""
    with torch.no_grad():
        roll = env.rollout(steps, break_when_any_done=False)
    obs = roll[GROUP, "observation"].reshape(-1, *roll[GROUP, "observation"].shape[-2:])
    return obs.mean(0), obs.std(0).clamp_min(1e-2)


def _normalised(module, norm, what: str):
    """``module`` reading ``(GROUP, what)``, preceded by the fixed normaliser ``norm = (loc, scale)``
    when given (else reading the raw observation)."""
    if norm is None:
        return module
    from cmba_opt.agents.torchrl_modules import GroupObservationNorm

    return TensorDictSequential(GroupObservationNorm(GROUP, *norm, out_key=what), module)


def make_policy(env, n_agents: int, hidden: int, memory: int = 0, norm=None) -> ProbabilisticActor:
    """The shared decentralised actor: an MLP, or with ``memory > 0`` TorchRL's ``GRUModule`` of that
    many units (:class:`cmba_opt.agents.torchrl_modules.GroupGRU`) followed by an MLP head of
    ``hidden``; with ``norm = (loc, scale)`` the observations normalised inside the policy first."""
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    act_dim = env.full_action_spec[GROUP, "action"].shape[-1]
    obs_key = "observation" if norm is None else "observation_norm"
    if memory:
        from cmba_opt.agents.torchrl_modules import GroupGRU

        head = nn.Sequential(MLP(in_features=memory, out_features=2 * act_dim, num_cells=[hidden], activation_class=nn.Tanh),
                             NormalParamExtractor())  # fmt: skip
        module = TensorDictSequential(
            GroupGRU(GROUP, obs_dim, memory, obs_key=obs_key),
            TensorDictModule(head, in_keys=[(GROUP, "embedding")], out_keys=[(GROUP, "loc"), (GROUP, "scale")]),
        )
    else:
        net = nn.Sequential(
            MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * act_dim, n_agents=n_agents, centralised=False,
                          share_params=True, depth=2, num_cells=hidden, activation_class=nn.Tanh),  # fmt: skip
            NormalParamExtractor(),
        )
        module = TensorDictModule(net, in_keys=[(GROUP, obs_key)], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    module = _normalised(module, norm, obs_key)
    return ProbabilisticActor(module, spec=env.full_action_spec[GROUP, "action"], in_keys=[(GROUP, "loc"), (GROUP, "scale")],
                              out_keys=[(GROUP, "action")], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
                              log_prob_key=(GROUP, "action_log_prob"))  # fmt: skip


def make_critic(env, n_agents: int, hidden: int, norm=None) -> TensorDictModule:
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    net = MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n_agents, centralised=True,
                        share_params=True, depth=2, num_cells=hidden, activation_class=nn.Tanh)  # fmt: skip
    key = "observation" if norm is None else "observation_norm"
    return _normalised(TensorDictModule(net, in_keys=[(GROUP, key)], out_keys=[(GROUP, "state_value")]), norm, key)


def policy_memory(policy) -> int:
    """The hidden units of the policy's recurrent body, 0 for an MLP actor."""
    from cmba_opt.agents.torchrl_modules import GroupGRU

    return next((m.hidden for m in policy.modules() if isinstance(m, GroupGRU)), 0)


def own_evaluation(task, policy, seed: int, episodes: int, max_steps: int | None = None, trace: bool = False):
    """The policy in TorchRL's own loop, deterministic, on ``cmba evaluate --seed seed``'s reset seeds:
    the returns, and with ``trace`` each episode's ``(observations (T, D), actions (T, A))`` too."""
    env, out, traces = make_env(task, policy_memory(policy)), [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for s in episode_seeds(seed, episodes):
            td = env.reset(seed=int(s))
            roll = env.rollout(max_steps or task.max_episode_steps, policy, auto_reset=False, tensordict=td,
                               break_when_any_done=True)  # fmt: skip
            out.append(float(roll["next", GROUP, "reward"][:, 0, 0].double().sum()))
            T = roll.shape[0]
            traces.append((roll[GROUP, "observation"].reshape(T, -1).numpy(), roll[GROUP, "action"].reshape(T, -1).numpy()))
    env.close()
    return (out, traces) if trace else out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="HalfCheetah-2x3")
    p.add_argument("--frames", type=int, default=200_000)
    p.add_argument("--frames-per-batch", type=int, default=4000)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minibatch", type=int, default=250)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--actor", choices=("mlp", "gru"), default="mlp",
                   help="the shared actor: an MLP, or TorchRL's GRUModule (--memory units) and an MLP head")
    p.add_argument("--memory", type=int, default=64, help="GRU hidden units of --actor gru")
    p.add_argument("--chunk", type=int, default=50, help="--actor gru: PPO's sequences, steps each")
    p.add_argument("--norm-steps", type=int, default=2000,
                   help="random-action steps whose observation statistics normalise the inputs inside the policy "
                        "(0: raw observations)")  # fmt: skip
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

    # ---- seeding: torch's generator (weights, samples), the environment's resets (collector)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    task = get_task(args.task)
    memory = args.memory if args.actor == "gru" else 0
    if memory and args.frames_per_batch % args.chunk:
        p.error(f"--frames-per-batch {args.frames_per_batch} must be a multiple of --chunk {args.chunk}")
    env = make_env(task, memory)
    env.set_seed(args.seed)
    n = task.n_agents

    norm = observation_stats(env, args.norm_steps) if args.norm_steps else None
    policy, critic = make_policy(env, n, args.hidden, memory, norm), make_critic(env, n, args.hidden, norm)
    collector = Collector(env, policy, frames_per_batch=args.frames_per_batch, total_frames=args.frames)
    # a recurrent actor learns on sequences: the batch cut into chunks of --chunk steps, each starting
    # from the state the collector stored and restarting at is_init (GRUModule's recurrent mode)
    rows, per_row = (args.frames_per_batch // args.chunk, args.chunk) if memory else (args.frames_per_batch, 1)
    buffer = ReplayBuffer(storage=LazyTensorStorage(rows), sampler=SamplerWithoutReplacement(),
                          batch_size=max(1, args.minibatch // per_row))  # fmt: skip
    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-4,
                       normalize_advantage=True)  # fmt: skip
    loss.set_keys(reward=(GROUP, "reward"), action=(GROUP, "action"), value=(GROUP, "state_value"),
                  done=(GROUP, "done"), terminated=(GROUP, "terminated"),
                  sample_log_prob=(GROUP, "action_log_prob"))  # fmt: skip
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)

    args.out.mkdir(parents=True, exist_ok=True)
    curve, t0, frames = [], time.time(), 0
    for data in collector:
        frames += data.numel()
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        buffer.extend(data.reshape(rows, per_row) if memory else data.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(args.frames_per_batch // args.minibatch):
                with set_recurrent_mode(bool(memory)):
                    part = loss(buffer.sample())
                total = part["loss_objective"] + part["loss_critic"] + part["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        reward = float(data["next", GROUP, "reward"][..., 0, 0].mean())
        curve.append({"frames": frames, "mean_step_reward": reward, "wall_s": round(time.time() - t0, 1)})
        print(json.dumps(curve[-1]), flush=True)
    collector.shutdown()

    torch.save(policy, args.out / "policy.pt")  # TorchRL's way: the module itself
    layout = {"task": task.name, "agent_obsk": task.agent_obsk, "group_map": {GROUP: list(task.agents)}}
    (args.out / "cmba_layout.json").write_text(json.dumps(layout, indent=1) + "\n")
    returns, traces = own_evaluation(task, policy, 0, args.eval_episodes, trace=True)
    summary = {"task": task.name, "actor": args.actor, "memory": memory, "norm_steps": args.norm_steps, "frames": frames, "wall_s": round(time.time() - t0, 1), "seed": args.seed,
               "torchrl_eval_seed": 0, "torchrl_eval_returns": returns,
               "cmba_action_agreement": action_agreement(load_agents(f"torchrl:{args.out / 'policy.pt'}", task), traces),
               "curve": curve}  # fmt: skip
    (args.out / "train.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "curve"}))
    if args.report is not None:
        from cmba_opt.report.robustness import robustness_report

        print(robustness_report(task, agents=f"torchrl:{args.out / 'policy.pt'}", eps=[0.1], episodes=args.report_episodes,
                                out=args.report, workers=1))  # fmt: skip


if __name__ == "__main__":
    main()
