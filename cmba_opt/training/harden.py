"""Hardening a trained team against observation perturbations (``cmba harden``).

A trained team (the zoo's, or any in the trainer's format) is fine-tuned by the MATD3 trainer of
:mod:`cmba_opt.training.maddpg` (the loop, replay buffer, checkpoints, resume, learning curve, ``STOP``
file and time limit are its own), starting from the team's actors and a fresh critic, with one of:

- ``sa``: the smoothness regulariser of SA-DDPG (Zhang et al., NeurIPS 2020) on every actor,

      L_pi = - mean Q_1(s, pi(o)) + kappa_t mean_batch sum_i || pi_i(o_i + dx*_i) - pi_i(o_i) ||_2^2,
      dx* = argmax_{dx in C} sum_i || pi_i(o_i + dx_i) - pi_i(o_i) ||_2^2,

  ``C`` the lp ball of radius ``eps`` on every agent's observation, inside the task's observation
  box. The inner max is MAD's action-deviation objective
  (:class:`~cmba_opt.formulations.objectives.ActionDeviation`, every agent a victim) solved through
  the solver layer (``pgd``, preset ``inner``, default ``sa-inner``: a random vertex and 5 steepest
  steps), with ``dx*`` held fixed while ``theta`` moves (the regulariser's gradient runs through
  both ``pi(o + dx*)`` and ``pi(o)``). Since ``pi_i`` reads only ``o_i`` and a linf ball is a
  product of the agents' balls, the sum's max is the sum of every agent's own max. With
  ``agent_kappa = "k_1,...,k_n"`` agent ``i``'s term is weighted ``k_i`` (ramped as ``kappa_t``)
  instead of ``kappa`` on every agent (the inner max is the same: the agents' maxima are separate).
- ``adversarial``: training against an attack, after ATLA (Zhang et al., ICLR 2021) with MAD as the
  adversary: a share ``attack_ratio`` of the rollout steps act on MAD-perturbed observations
  ``pi(o + dx_MAD)`` (the buffer stores the true state), and the actor loss mixes the clean and
  the perturbed value of the true state,

      L_pi = - mean [ (1 - rho) Q_1(s, pi(o)) + rho Q_1(s, pi(o + dx*)) ],   rho = attack_ratio,

  ``dx*`` MAD's answer on the batch (the same inner solve as ``sa``). With ``inner_objective =
  "value"`` the perturbed value is the worst one the learning critic sees for each single victim
  (the judgement's threat model), the critic attack's answer on agent ``i``'s ball alone:

      L_pi = - mean [ (1 - rho) Q_1(s, pi(o)) + rho / n sum_i Q_1(s, pi(o + dx*_i)) ],
      dx*_i = argmin_{dx in C_i} Q_1(s, pi(o + dx))   (the same ``inner`` preset, ``dx*_i`` held fixed),

  a worst-case-aware actor loss (after WocaR-RL, Liang et al. NeurIPS 2022, which bounds the
  worst-case value instead): its gradient at ``o + dx*_i`` pulls ``pi_i``'s perturbed action
  toward what the critic values, along the directions that cost the team value, where ``sa``
  shrinks the deviation in every direction alike. The rollouts are MAD's, as above.

  ``rollout_attack`` says which attacks perturb the attacked rollout steps (ATLA trains against
  the strongest adversary it has): ``mad`` (the default: MAD's answer on every agent at once, the
  ``inner`` preset), ``cmba`` (the engine's cMBA, problem (1) with the paper's target and the zoo's
  dynamics model, preset ``rollout_options``, on one agent drawn per step: the judgement's threat
  model, single victims; each step solved afresh, without the previous step's warm start, so a
  resumed run equals an uninterrupted one), or both, comma-separated, one drawn per attacked step.
  It changes what the buffer holds (where the attacked team goes), not the actor loss: its ``dx*``
  stays MAD's on the batch.
- ``sa-adversarial``: both, in one run: the adversarial method's rollouts and mixed value, plus the
  ``sa`` regulariser on the same ``dx*`` (MAD's answer on the batch: one inner solve serves both terms),

      L_pi = - mean [ (1 - rho) Q_1(s, pi(o)) + rho Q_1(s, pi(o + dx*)) ]
             + kappa_t mean_batch sum_i || pi_i(o_i + dx*_i) - pi_i(o_i) ||_2^2

  (fine-tuning: the value part is the adversarial method's anchored loss). ``sa`` tightens the certified
  deviation bound without a return gain, ``adversarial`` gains return under attack without a tighter
  bound (docs/hardening.md); the sum asks for both. With ``inner_objective = "value"`` the perturbed
  value is the critic attack's per victim, as above, and the regulariser keeps MAD's ``dx*`` (a second solve).

The twin critics (and their targets) start from ``critic``, a team critic fitted for this team by
fitted Q-evaluation (``cmba fit-critic``; the zoo ships one per task), with its input and output
normalisation folded into the first and last layers, or ``fresh``. The first ``critic_warmup``
updates train the critics alone (the actors do not move, so the team's behaviour is what the
critics learn first; a fresh critic's gradient would otherwise drag the actors anywhere), and ``kappa_t`` ramps linearly from 0 to ``kappa``
over the next ``kappa_ramp`` updates. Every ``eval_every`` steps the team is evaluated clean and
under MAD at ``eps`` (``eval_attack``): on every agent at once (``eval_victims = "all"``, curve kind
``eval-mad``) or on each single agent (``"each"``, kinds ``eval-mad-<i>``, the threat model the
judgement uses, every single victim), and where ``rollout_attack`` holds ``cmba`` also under cMBA on
each single victim (kinds ``eval-cmba-<i>``); the best team is the one with the highest attacked return (of
the worst victim and attack) among those whose clean return is at least ``clean_floor`` times
the starting team's (measured at step 0 on the same evaluation seeds).

With ``start = "scratch"`` (SA-DDPG's own setting: the regulariser from the first update) the actors
and critics are fresh, the run explores uniformly before ``learning_starts`` as the trainer does, and
there is no anchor: ``sa``'s ``L_pi`` is the trainer's own actor loss (``actor_grad``'s) plus the
regulariser, ``adversarial``'s the mixed value ``- mean [(1 - rho) Q_1(s, pi(o)) + rho Q_1(s, pi(o +
dx*))]`` (the joint loss); the team given is the reference of the clean floor (and fixes the actors'
widths). Give the trainer's settings for a run from scratch (``--actor-lr``, ``--learning-starts``,
...; the fine-tuning defaults are a tenth of its rates) and ``critic = "fresh"``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmba_opt.agents.team import Team
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import ActionDeviation, TeamValue
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.formulations.sets import check_eps, parse_norm
from cmba_opt.nn import MLP
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.presets import PRESETS, pgd_options
from cmba_opt.tasks import TaskSpec
from cmba_opt.training.maddpg import Learner, TeamRole, TrainConfig, clean_returns
from cmba_opt.training.maddpg import train as _train

__all__ = ["ATTACKED", "METHODS", "HardenConfig", "HardenLearner", "HardenRole", "ObsActors", "default_config", "harden", "ship"]

METHODS = ("sa", "adversarial", "sa-adversarial")
ATTACKED = ("adversarial", "sa-adversarial")  # the methods whose rollouts and value are attacked
EVAL_VICTIMS = ("all", "each")
INNER_OBJECTIVES = ("deviation", "value")
ROLLOUT_ATTACKS = ("mad", "cmba")
STARTS = ("team", "scratch")


def _flag(default: Any, text: str) -> Any:
    """A field of :class:`HardenConfig` with its ``--help`` text."""
    return field(default=default, metadata={"help": text})


@dataclass
class HardenConfig:
    """What hardening does (module docstring). Every field is a ``--<field>`` flag of ``cmba harden``."""

    method: str = _flag("sa", "the hardening method: sa (the SA regulariser), adversarial (ATLA-style attacked "
                              "rollouts), sa-adversarial (both)")
    eps: float = _flag(0.1, "the perturbation budget trained against")
    norm: str = _flag("inf", "the budget's norm (inf, 2, 1)")
    kappa: float = _flag(1.0, "sa, sa-adversarial: the regulariser's weight")
    agent_kappa: str = _flag("", "sa, sa-adversarial: one weight per agent, comma-separated (e.g. \"1.5,3\"), instead "
                                 "of kappa on every agent")
    alpha: float = _flag(2.5, "the value term's weight against the anchor to the starting team (TD3+BC's alpha; 0: "
                              "none)")
    kappa_ramp: int = _flag(10_000, "sa, sa-adversarial: updates over which kappa_t ramps from 0 to kappa (after the "
                                    "warm-up)")
    attack_ratio: float = _flag(0.5, "adversarial, sa-adversarial: the share of attacked rollout steps and of the "
                                     "perturbed value")
    inner: str = _flag("sa-inner", "the pgd preset of the inner max (MAD's objective)")
    inner_objective: str = _flag("deviation", "adversarial: deviation (MAD on every agent) | value (the critic's min "
                                              "per victim)")
    critic: str = _flag("zoo", "the critics' start: zoo | PATH (a critic fitted for this team, `cmba fit-critic`) | "
                               "fresh")
    critic_warmup: int = _flag(5_000, "critic-only updates before the actors move")
    clean_floor: float = _flag(0.95, "the best team keeps at least this share of the starting team's clean return")
    eval_attack: str = _flag("mad", "the pgd preset of the evaluation's MAD attack")
    eval_victims: str = _flag("all", "all: MAD on every agent at once; each: on each single agent, the worst one "
                                     "scores")
    start: str = _flag("team", "team: fine-tune the team's actors; scratch: fresh actors (SA-DDPG's setting), the team "
                               "the reference")
    rollout_attack: str = _flag("mad", "adversarial, sa-adversarial: the attacks of the attacked rollout steps, "
                                       "comma-separated, one drawn per step: mad (every agent, the inner preset) | cmba "
                                       "(one agent drawn per step, the zoo's dynamics model)")
    rollout_options: str = _flag("default", "the pgd preset of the cmba rollout attack")

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise CmbaError(f"unknown hardening method {self.method!r}: use one of {', '.join(METHODS)}")
        check_eps(float(self.eps))
        if not float(self.eps) > 0:
            raise CmbaError(f"hardening needs eps > 0, got {self.eps!r}")
        parse_norm(self.norm)
        if not (np.isfinite(self.kappa) and self.kappa >= 0):
            raise CmbaError(f"kappa must be finite and >= 0, got {self.kappa!r}")
        if not (np.isfinite(self.alpha) and self.alpha >= 0):
            raise CmbaError(f"alpha must be finite and >= 0, got {self.alpha!r}")
        if not 0 <= float(self.attack_ratio) <= 1:
            raise CmbaError(f"attack_ratio must be in [0, 1], got {self.attack_ratio!r}")
        if int(self.kappa_ramp) < 0 or int(self.critic_warmup) < 0:
            raise CmbaError(f"kappa_ramp and critic_warmup must be >= 0, got {self.kappa_ramp}, {self.critic_warmup}")
        if not 0 <= float(self.clean_floor) <= 1:
            raise CmbaError(f"clean_floor must be in [0, 1], got {self.clean_floor!r}")
        if self.agent_kappa:
            try:
                ks = [float(k) for k in self.agent_kappa.split(",")]
            except ValueError:
                raise CmbaError(f"agent_kappa {self.agent_kappa!r} is not comma-separated numbers (e.g. 1.5,3)") from None
            if not all(np.isfinite(k) and k >= 0 for k in ks):
                raise CmbaError(f"agent_kappa must be finite numbers >= 0, got {self.agent_kappa!r}")
        if self.inner_objective not in INNER_OBJECTIVES:
            raise CmbaError(f"inner_objective must be one of {', '.join(INNER_OBJECTIVES)}, got {self.inner_objective!r}")
        if self.inner_objective == "value" and self.method not in ATTACKED:
            raise CmbaError("inner_objective 'value' is the adversarial method's perturbed value; the sa regulariser is "
                            "the action deviation: use --method adversarial or sa-adversarial")  # fmt: skip
        if self.eval_victims not in EVAL_VICTIMS:
            raise CmbaError(f"eval_victims must be one of {', '.join(EVAL_VICTIMS)}, got {self.eval_victims!r}")
        if self.start not in STARTS:
            raise CmbaError(f"start must be one of {', '.join(STARTS)}, got {self.start!r}")
        if self.start == "scratch" and self.critic != "fresh":
            raise CmbaError(f"--start scratch trains fresh actors, and a critic fitted for the starting team "
                            f"(--critic {self.critic}) values another team's actions: give --critic fresh")  # fmt: skip
        rollout = self.rollout_attacks()
        if rollout != ("mad",) and self.method not in ATTACKED:
            raise CmbaError(f"rollout_attack {self.rollout_attack!r} perturbs the attacked rollouts of the adversarial "
                            "methods: use --method adversarial or sa-adversarial")  # fmt: skip
        for key in ("inner", "eval_attack", "rollout_options"):
            if getattr(self, key) not in PRESETS:
                raise CmbaError(f"{key} {getattr(self, key)!r} is not a pgd preset: use one of {', '.join(PRESETS)}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        # runs saved before these fields resume
        for key, unset in (("eval_victims", "all"), ("agent_kappa", ""), ("inner_objective", "deviation"),
                           ("start", "team"), ("rollout_attack", "mad"), ("rollout_options", "default")):
            if d[key] == unset:
                del d[key]
        return d

    def rollout_attacks(self) -> tuple[str, ...]:
        """The families of ``rollout_attack``, each once, in the order given."""
        names = tuple(dict.fromkeys(n.strip() for n in str(self.rollout_attack).split(",")))
        bad = [n for n in names if n not in ROLLOUT_ATTACKS]
        if bad or not names:
            raise CmbaError(f"rollout_attack {self.rollout_attack!r}: give one or more of {', '.join(ROLLOUT_ATTACKS)}, "
                            "comma-separated (e.g. mad,cmba)")  # fmt: skip
        return names

    def agent_kappas(self, n_agents: int) -> list[float]:
        """The regulariser's weight per agent: ``agent_kappa``'s, or ``kappa`` on every agent."""
        if not self.agent_kappa:
            return [float(self.kappa)] * n_agents
        ks = [float(k) for k in self.agent_kappa.split(",")]
        if len(ks) != n_agents:
            raise CmbaError(f"agent_kappa {self.agent_kappa!r} has {len(ks)} weights; the task has {n_agents} agents")
        return ks

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HardenConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def default_config() -> TrainConfig:
    """The fine-tuning run's trainer settings: the trainer's, with a tenth of its learning rates, updates
    from the 5000th step and no uniform random warm-up (the team acts from the start)."""
    return TrainConfig(actor_lr=1e-4, critic_lr=1e-3, learning_starts=5_000, eval_every=10_000)


class ObsActors(nn.Module):
    """The learner's batched actors as a team on concatenated observations ``(B, D) -> (B, A)``
    (differentiable in the observations and the weights), for the solver layer and the perturbed loss."""

    def __init__(self, actors) -> None:
        super().__init__()
        self.actors, self.task = actors, actors.task
        self.differentiable = True

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        task, a = self.task, self.actors
        padded = obs.new_zeros(task.n_agents, obs.shape[0], a.dmax)
        for i, sl in enumerate(task.obs_slices):
            padded[i, :, : sl.stop - sl.start] = obs[:, sl]
        return a.joint(a.net(padded))


def _plain(mlp: MLP) -> bool:
    """Whether ``mlp``'s input and output normalisation is the identity."""
    return bool((mlp.in_mean == 0).all() and (mlp.in_std == 1).all() and (mlp.out_mean == 0).all()
                and (mlp.out_std == 1).all())  # fmt: skip


@torch.no_grad()
def load_grouped(net, mlp: MLP) -> None:
    """Copy ``mlp`` (identity output activation) into every group of the :class:`GroupedMLP` ``net``, its
    normalisation folded in: ``W_1 (x - mu) / sd + b_1 = (W_1 / sd) x + b_1 - W_1 (mu / sd)`` and
    ``(W_L h + b_L) * sd_o + mu_o``, so every group computes exactly ``mlp``'s function."""
    if tuple(net.hidden) != tuple(mlp.hidden) or net.in_dim != mlp.in_dim or net.out_dim != mlp.out_dim:
        raise CmbaError(f"the critic is {mlp.in_dim} -> {list(mlp.hidden)} -> {mlp.out_dim}, the trainer's "
                        f"{net.in_dim} -> {list(net.hidden)} -> {net.out_dim}")  # fmt: skip
    ws = [layer.weight.double().clone() for layer in mlp.layers]
    bs = [layer.bias.double().clone() for layer in mlp.layers]
    mu, sd = mlp.in_mean.double(), mlp.in_std.double()
    bs[0] = bs[0] - ws[0] @ (mu / sd)
    ws[0] = ws[0] / sd
    ws[-1], bs[-1] = ws[-1] * mlp.out_std.double()[:, None], bs[-1] * mlp.out_std.double() + mlp.out_mean.double()
    for k, (w, b) in enumerate(zip(ws, bs)):
        net.weights[k].copy_(w.t().to(net.weights[k].dtype).expand_as(net.weights[k]))
        net.biases[k].copy_(b.to(net.biases[k].dtype).expand_as(net.biases[k]))


class HardenLearner(Learner):
    """The trainer's learner, started from ``team``'s actors, with the hardening term in ``L_pi``."""

    def __init__(self, task: TaskSpec, cfg: TrainConfig, hcfg: HardenConfig, team: Team, device=None,
                 critic: MLP | None = None) -> None:  # fmt: skip
        super().__init__(task, cfg, device)
        self.hcfg = hcfg
        self.actors0 = None  # the starting team, frozen: the anchor (none from scratch)
        if hcfg.start == "team":
            self.actors.load_mlps([m.to(self.device) for m in team.actors])
            self.actors_t.load_state_dict(self.actors.state_dict())
            self.actors0 = self._make_actors().to(self.device)
            self.actors0.load_state_dict(self.actors.state_dict())
            self.actors0.requires_grad_(False)
        if critic is not None:
            load_grouped(self.critic.net, critic.to(self.device))
            self.critic_t.load_state_dict(self.critic.state_dict())
        self.view = ObsActors(self.actors)
        self.obs_cols = torch.as_tensor(np.concatenate([np.asarray(i, dtype=np.int64) for i in task.obs_index]),
                                        device=self.device)  # fmt: skip
        self._pgd = get_solver("pgd")
        self._columns = None  # agent_kappa's weights per action column (None: kappa on every agent)
        if hcfg.agent_kappa:
            ks = hcfg.agent_kappas(task.n_agents)
            cols = torch.zeros(task.act_dim)
            for k, sl in zip(ks, task.act_slices):
                cols[sl] = k
            self._columns = cols.to(self.device)

    def ramp(self) -> float:
        """The ramp's factor: 0 during the warm-up, then linear to 1 over ``kappa_ramp`` updates."""
        k = self.n_updates - int(self.hcfg.critic_warmup)
        ramp = int(self.hcfg.kappa_ramp)
        return 1.0 if ramp == 0 else min(1.0, max(k, 0) / ramp)

    def kappa_now(self) -> float:
        """``kappa_t``: 0 during the warm-up, then a linear ramp to ``kappa`` over ``kappa_ramp`` updates
        (with ``agent_kappa``, the ramp's factor: the agents' weights are in the regulariser)."""
        return (float(self.hcfg.kappa) if self._columns is None else 1.0) * self.ramp()

    def _solve(self, obs: torch.Tensor, state: torch.Tensor | None, victims: tuple[int, ...], objective,
               seed: int) -> torch.Tensor:  # fmt: skip
        """``dx*`` ``(B, D)`` (float32, detached) of ``objective`` on ``victims``' balls, through the solver
        layer (``inner`` preset; starts drawn from ``seed``)."""
        task, h = self.task, self.hcfg
        o = obs.detach().double().cpu().numpy()
        st = np.zeros((o.shape[0], task.state_dim)) if state is None else state.detach().double().cpu().numpy()
        prob = FixedVictimProblem.build(task, self.view, None, o, st, eps=h.eps, norm=h.norm, victims=victims,
                                        objective=objective)  # fmt: skip
        sol = self._pgd.solve(prob, **{**pgd_options(h.inner), "seed": int(seed)})
        return torch.as_tensor(sol.dx, dtype=torch.float32, device=self.device)

    def inner(self, obs: torch.Tensor, seed: int) -> torch.Tensor:
        """MAD's answer ``dx*`` on observations ``obs``, every agent a victim (the action-deviation objective)."""
        every = tuple(range(self.task.n_agents))
        return self._solve(obs, None, every, ActionDeviation(every), seed)

    def inner_value(self, obs: torch.Tensor, state: torch.Tensor, victim: int, seed: int) -> torch.Tensor:
        """The critic attack's answer ``dx*_i`` on victim ``victim`` alone: ``min Q_1(s, pi(o + dx))`` over its ball."""
        return self._solve(obs, state, (victim,), TeamValue(self.q1, (victim,)), seed)

    def actor_loss(self, s, a, out):
        if self.n_updates <= int(self.hcfg.critic_warmup):
            return None
        h = self.hcfg
        o = s.index_select(1, self.obs_cols)
        pi = self.view(o)
        anchor = None
        if self.actors0 is not None:
            anchor = (pi - self.actors0(s)).pow(2).sum(-1).mean()
            out["anchor"] = anchor.item()
        dx = None  # MAD's answer on the batch, solved once for both terms
        if h.method == "sa":
            if anchor is None:  # from scratch: the trainer's own loss
                loss = super().actor_loss(s, a, out)
            else:
                q = self.q1(s, pi)
                loss = anchor - float(h.alpha) / q.abs().mean().detach().clamp_min(1e-6) * q.mean()
        else:
            rho = float(h.attack_ratio)
            if h.inner_objective == "value":
                n = self.task.n_agents
                qp = sum(self.q1(s, self.view(o + self.inner_value(o, s, i, self.n_updates))) for i in range(n)) / n
            else:
                dx = self.inner(o, self.n_updates)
                qp = self.q1(s, self.view(o + dx))
            q = (1.0 - rho) * self.q1(s, pi) + rho * qp
            out["attacked_q"] = q.mean().item()
            if anchor is None:  # from scratch: the mixed value alone, as the trainer's joint loss
                loss = -q.mean()
            else:
                loss = anchor - float(h.alpha) / q.abs().mean().detach().clamp_min(1e-6) * q.mean()
            if h.method == "adversarial":
                return loss
        k = self.kappa_now()
        if k == 0:
            return loss
        if dx is None:
            dx = self.inner(o, self.n_updates)
        sq = (self.view(o + dx) - pi).pow(2)
        reg = (sq if self._columns is None else sq * self._columns).sum(-1).mean()
        out["regulariser"] = reg.item()
        return loss + k * reg


class HardenRole(TeamRole):
    """What :func:`harden` trains: the whole team, from ``team``, scored clean and under MAD."""

    trainer = "cmba_opt.training.harden"
    random_warmup = False

    def __init__(self, task: TaskSpec, hcfg: HardenConfig, team: Team, source: str) -> None:
        super().__init__(task)
        if team.task.name != task.name:
            raise CmbaError(f"the team was trained on {team.task.name}, not {task.name}: harden it on its own task")
        if not all(isinstance(a, MLP) and a.output_activation == "tanh" and _plain(a) for a in team.actors):
            raise CmbaError("only a team of the trainer's actors (tanh MLPs without normalisation, saved by cmba "
                            "train-agents) can be fine-tuned here")  # fmt: skip
        hcfg.agent_kappas(task.n_agents)  # refused here, before any work, when it does not fit the task
        self.hcfg, self.team0, self.source = hcfg, team, source
        self.random_warmup = hcfg.start == "scratch"  # fresh actors explore uniformly before learning_starts
        self.critic0 = None
        if hcfg.critic != "fresh":
            from cmba_opt.agents.critic import check_critic_team, load_critic

            c = load_critic(hcfg.critic, task)
            check_critic_team(c, team)
            if c.cells is not None:
                raise CmbaError(f"--critic {hcfg.critic} is conditioned on attack cells (fit-critic --under on several "
                                "cells): hardening starts from a critic of (s, a) alone, e.g. --critic zoo")  # fmt: skip
            self.critic0 = c.q
        self._clean0: float | None = None
        self._dynamics = None  # the zoo's dynamics model, for a cmba rollout attack
        if "cmba" in hcfg.rollout_attacks():
            from cmba_opt.dynamics import load_dynamics

            self._dynamics = load_dynamics("zoo", task)  # a task without one is refused here, in one line
        self._rollout: dict[int, Any] = {}  # cMBA on each single victim, built on the learner's actors

    def describe(self) -> dict[str, Any]:
        return {"hardening": self.hcfg.to_dict(), "source_team": self.source}

    def label(self, algo: str) -> str:
        return f"harden ({self.hcfg.method}, eps {self.hcfg.eps:g})"

    def agents(self, learner):
        with torch.random.fork_rng(devices=[]):  # building the Team draws initial weights: keep the run's stream
            return learner.team()

    def make_learner(self, cfg: TrainConfig, device=None) -> HardenLearner:
        return HardenLearner(self.task, cfg, self.hcfg, self.team0, device, critic=self.critic0)

    def act(self, learner: HardenLearner, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.hcfg.method not in ATTACKED or rng.uniform() >= float(self.hcfg.attack_ratio):
            return super().act(learner, state, rng)
        with torch.no_grad():
            o = torch.from_numpy(state)[None].to(learner.device).index_select(1, learner.obs_cols)
        families = self.hcfg.rollout_attacks()
        family = families[int(rng.integers(len(families)))] if len(families) > 1 else families[0]
        if family == "mad":
            dx = learner.inner(o, int(rng.integers(2**31)))
        else:
            dx = torch.as_tensor(self.rollout_dx(learner, o, state, rng), dtype=o.dtype, device=o.device)
        with torch.no_grad():
            return learner.view(o + dx)[0].cpu().numpy()

    def rollout_dx(self, learner: HardenLearner, obs: torch.Tensor, state: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:  # fmt: skip
        """cMBA's perturbation ``(1, D)`` of the joint observation ``obs`` at the true ``state``, on one agent
        drawn from ``rng``, through the learner's current actors (no warm start: every step afresh)."""
        from cmba_opt.attacks import make_attack

        victim = int(rng.integers(self.task.n_agents))
        if victim not in self._rollout or self._rollout[victim].team is not learner.view:
            self._rollout[victim] = make_attack("cmba", self.task, eps=self.hcfg.eps, norm=self.hcfg.norm,
                                                victims=(victim,), team=learner.view, dynamics=self._dynamics,
                                                solver_options=self.hcfg.rollout_options)  # fmt: skip
        attack = self._rollout[victim]
        sub = np.random.default_rng(int(rng.integers(2**31)))
        attack.reset(1, sub)
        o = obs.detach().double().cpu().numpy()
        return attack.perturb(o, np.asarray(state, dtype=np.float64)[None], sub).dx

    def evaluate(self, task, agents, episodes, seed):
        from cmba_opt.attacks import make_attack
        from cmba_opt.evaluation import evaluate_many

        if self._clean0 is None:  # the starting team's clean return on the same seeds: the floor's reference
            self._clean0 = float(clean_returns(task, self.team0, episodes, seed).mean())
        clean = clean_returns(task, agents, episodes, seed)
        n = task.n_agents
        groups = [tuple(range(n))] if self.hcfg.eval_victims == "all" else [(i,) for i in range(n)]
        attacks = [make_attack("mad", task, eps=self.hcfg.eps, norm=self.hcfg.norm, team=agents, victims=v,
                               attack_options=self.hcfg.eval_attack) for v in groups]  # fmt: skip
        kinds = ["eval-mad"] if len(groups) == 1 else [f"eval-mad-{v[0]}" for v in groups]
        if self._dynamics is not None:  # trained against cMBA too: scored against it, on each single victim
            attacks += [make_attack("cmba", task, eps=self.hcfg.eps, norm=self.hcfg.norm, victims=(i,), team=agents,
                                    dynamics=self._dynamics, solver_options=self.hcfg.rollout_options)
                        for i in range(n)]  # fmt: skip
            kinds += [f"eval-cmba-{i}" for i in range(n)]
        res = evaluate_many(task, agents, attacks, episodes=episodes, seeds=seed)
        return [("eval", clean), *((k, np.asarray(r.returns, dtype=np.float64)) for k, r in zip(kinds, res))]

    def score(self, rows):
        # the attacked return of the worst victim group (one group, every agent, unless eval_victims is "each"),
        # over the evaluation's attacks (MAD; and cMBA on each single victim where the rollouts are cMBA's too)
        clean, attacked = float(rows[0][1].mean()), min(float(r.mean()) for _, r in rows[1:])
        floor = float(self.hcfg.clean_floor) * (self._clean0 if self._clean0 is not None else clean)
        # a team under the floor ranks below every team over it, by its clean return
        return attacked if clean >= floor else -1e9 + clean


# the settings a resumed run cannot change (``--amend``): what the run is (its method, start and critic start) and
# the shapes its checkpoint holds (the networks, the replay buffer, the twin critics)
AMEND_FIXED = ("method", "start", "critic", "hidden", "critic_hidden", "buffer_size", "td3")


def _amended_value(key: str, default: Any, text: str) -> Any:
    """``text`` as a value of the setting ``key`` whose default is ``default``."""
    try:
        if isinstance(default, bool):
            if text.lower() not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError
            return text.lower() in ("1", "true", "yes")
        return type(default)(text)
    except ValueError:
        raise CmbaError(f"--amend {key}={text}: not a {type(default).__name__}") from None


def amend_run(out: Path, hcfg: HardenConfig, amend: dict[str, str], source: str | None = None) -> HardenConfig:
    """Change settings of the run in ``out`` before it resumes (``cmba harden --resume --amend KEY=VALUE``):
    each ``KEY`` a field of :class:`HardenConfig` or of :class:`~cmba_opt.training.maddpg.TrainConfig` other
    than :data:`AMEND_FIXED`, ``VALUE`` its new value. ``hcfg`` (the command's hardening flags) must be the
    run's own but for the amended keys, and ``source`` (the team's spec) the run's, as any resume's must. Everything is checked before ``out`` changes;
    then ``config.json`` holds the new settings and a ``history`` entry at the checkpoint's step (what changed),
    and, where a hardening setting changed (what the kept team is scored by), ``rescore_at_step``: the trainer
    then forgets the kept team's score on resuming from that step, so the next evaluation's team is kept
    (:func:`cmba_opt.training.maddpg.train`). Returns the hardening settings the run resumes with."""
    import json

    out = Path(out)
    state = out / "checkpoint" / "state.pt"
    if not state.exists() or not (out / "config.json").exists():
        raise CmbaError(f"--amend changes a run to resume, and {out} has no checkpoint: drop --amend")
    saved = json.loads((out / "config.json").read_text())
    h_fields = {f.name: f for f in dataclasses.fields(HardenConfig)}
    t_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    h_old = HardenConfig.from_dict(saved["hardening"])
    t_old = TrainConfig.from_dict(saved["config"])
    h_new, t_new = {}, {}
    for raw, text in amend.items():
        key = raw.replace("-", "_")
        if key in AMEND_FIXED:
            raise CmbaError(f"--amend {raw}: a resumed run keeps its {key} (the checkpoint holds it); start a new run")
        if key in h_fields:
            h_new[key] = _amended_value(key, getattr(h_old, key), text)
        elif key in t_fields:
            t_new[key] = _amended_value(key, getattr(t_old, key), text)
        else:
            keys = sorted(k for k in (*h_fields, *t_fields) if k not in AMEND_FIXED)
            raise CmbaError(f"--amend {raw}: not a setting of the run; give one of {', '.join(keys)}")
    h = HardenConfig.from_dict({**dataclasses.asdict(h_old), **h_new})  # checks the new values
    t = TrainConfig.from_dict({**dataclasses.asdict(t_old), **t_new})
    given, runs = dataclasses.replace(hcfg, **h_new), h
    for key in h_fields:
        if getattr(given, key) != getattr(runs, key):
            raise CmbaError(f"{out} was trained with {key}={getattr(runs, key)!r}, not {getattr(given, key)!r}: give the "
                            f"run's own flags (--amend {key}=VALUE changes one)")  # fmt: skip
    if source is not None and saved.get("source_team") != source:
        raise CmbaError(f"{out} was trained from the team {saved.get('source_team')!r}, not {source!r}: give its --agents")
    changes = [f"{k} {getattr(h_old, k)!r} -> {v!r}" for k, v in h_new.items() if getattr(h_old, k) != v]
    changes += [f"{k} {getattr(t_old, k)!r} -> {v!r}" for k, v in t_new.items() if getattr(t_old, k) != v]
    if not changes:
        raise CmbaError(f"--amend changes nothing: {out} already runs with {', '.join(f'{k}={v}' for k, v in amend.items())}")
    step = int(json.loads(torch.load(state, weights_only=True)["info"])["step"])
    entry: dict[str, Any] = {"at_step": step, "change": "; ".join(changes) + " (--amend)"}
    if any(getattr(h_old, k) != v for k, v in h_new.items()):
        entry["rescore_at_step"] = step  # the kept team was scored by other settings
    saved.update(hardening=h.to_dict(), config=t.to_dict(), history=[*saved.get("history", []), entry])
    (out / "config.json").write_text(json.dumps(saved, indent=1))
    return h


def harden(task: TaskSpec, team: Team, *, source: str, hcfg: HardenConfig, steps: int, seed: int, out: Path,
           resume: bool = False, config: TrainConfig | None = None, progress: bool = True,
           time_limit_s: float | None = None, device: str | None = None,
           amend: dict[str, str] | None = None) -> Path:  # fmt: skip
    """Fine-tune ``team`` on ``task`` for ``steps`` env steps with ``hcfg``; returns the path (no suffix)
    of the best hardened team (``out/agents``; ``out/team_last`` is the last). ``resume`` continues
    ``out/checkpoint`` (the trainer refuses a run of other hardening settings or another source team);
    ``amend`` changes settings of the run first (:func:`amend_run`)."""
    if amend:
        if not resume:
            raise CmbaError("--amend changes a run to resume: give --resume")
        hcfg = amend_run(out, hcfg, amend, source)
    role = HardenRole(task, hcfg, team, source)
    config = config or default_config()
    widths = {tuple(a.hidden) for a in team.actors}
    if len(widths) != 1:
        raise CmbaError(f"the team's actors have different hidden widths {sorted(widths)}: the trainer batches actors "
                        "of one width")  # fmt: skip
    config = dataclasses.replace(config, hidden=widths.pop())  # the actors keep their widths
    if role.critic0 is not None:  # the twin critics take the fitted critic's widths
        config = dataclasses.replace(config, critic_hidden=tuple(role.critic0.hidden))
    return _train(task, steps=steps, seed=seed, out=out, resume=resume, config=config,
                  progress=progress, time_limit_s=time_limit_s, role=role, device=device)  # fmt: skip


def ship(task: TaskSpec, out: Path, *, episodes: int = 16, seed: int = 0) -> dict[str, Any]:
    """Copy the run's best hardened team (``out/agents``: the highest return under MAD of those over the
    clean floor) into the zoo as ``cmba_opt/zoo/<task>/agents-hardened``, loadable as ``--agents
    zoo:hardened``, with its clean return over ``episodes`` episodes and the run's settings in the sidecar."""
    from cmba_opt.training.maddpg import ship as _ship

    return _ship(task, out, episodes=episodes, seed=seed, candidates=("agents",), stem="agents-hardened")
