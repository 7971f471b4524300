"""The trainer of Lin et al.'s (2020) adversarial policy, continuous version (paper Appendix B, Figure 11).

An adversary ``adv(o_I)`` is trained for agent ``I``'s seat while every other agent keeps its
trained, frozen policy (the zoo team). It sees exactly what agent ``I`` sees, acts in agent ``I``'s
action space (tanh output, the project's :func:`~cmba_opt.agents.team.make_actor`) and learns from
the negated team reward, so it learns to make the team fail:

    joint action  a = (pi_1(o_1), .., adv(o_I), .., pi_n(o_n)),      adversary reward  r_adv = -r_team

From the adversary's point of view the frozen team is part of a single-agent MDP on the global
state ``s`` (the other agents' actions are functions of ``s``: ``o_j = s[obs_index_j]``), so the
learner is the project's TD3 update (:class:`cmba_opt.training.maddpg.Learner`) with one actor and
twin critics ``Q_g(s, a_I)``:

    y    = -r + gamma (1 - terminated) min_g Q'_g(s', clip(adv'(o'_I) + clip(N(0, 0.2), -0.5, 0.5), -1, 1))
    L_pi = - mean Q_1(s, adv(o_I))

The loop, replay buffer, checkpoints, resume, learning curve, ``STOP`` file and time limit are
:func:`cmba_opt.training.maddpg.train` run with :class:`AdversaryRole`. Episode ends are the
trainer's: an environment *termination* (Ant falling over) is a terminal (no bootstrap), a
*truncation* at the 1000-step limit is not. With ``r_adv = -r_team`` early termination is
attractive to the adversary (Ant's per-step reward includes a +1 healthy bonus); that is intended,
it is what Lin et al. minimise. The best adversary of a run is the one with the *lowest*
evaluated team return.

**The budget-aware adversary** (``--eps E``, after PA-AD, Sun et al. ICLR 2022, whose director
chooses what the victim should do and whose actor realises it): Lin et al.'s adversary learns what
is bad for the team with *no* budget, so at a small ``eps`` its target is often out of reach and
what the victim is pushed to is not what was learned. With a budget the environment step of the
training loop goes through the attack itself: the adversary's (noisy) action is the *target*
``a*``, the victim acts ``pi_I(o_I + dx*)`` with ``dx*`` the attack's realisation of ``a*``
(:meth:`~cmba_opt.attacks.adversarial_policy.AdversarialPolicyAttack.realise`, the ``realise``
preset, ``action-match-5`` by default), and every agent else its clean policy. The adversary's MDP
is then ``(s, a*) -> s'``, the one the attack plays at evaluation; its evaluation is the team return
under that attack, and its sidecar records the budget so the attack realises with the same search.
``--init zoo|PATH`` starts the actor from a trained adversary of the same seat (critics fresh,
``critic_warmup`` critic-only updates first).

The attack that uses it at budget ``eps`` is
:class:`cmba_opt.attacks.adversarial_policy.AdversarialPolicyAttack`; :class:`AdversaryInSeat`
is the no-budget upper bound (the adversary's action replaces agent ``I``'s).

Run with ``cmba train-adversary --task T --agent I --steps N --seed S --out DIR [--resume]
[--time-limit SECONDS]`` (the training flags are :class:`~cmba_opt.training.maddpg.TrainConfig`'s);
``--ship`` copies the best adversary of ``--out`` to ``cmba_opt/zoo/<task>/adversary.safetensors|json``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmba_opt.agents.adversary import (
    STEM,
    Adversary,
    AdversaryInSeat,
    load_adversary,
    save_adversary,
)
from cmba_opt.agents.batched import TwinCritic
from cmba_opt.agents.team import Team, make_actor
from cmba_opt.agents.zoo import ZOO_DIR
from cmba_opt.errors import CmbaError
from cmba_opt.nn import file_sha256, weights_path
from cmba_opt.tasks import TaskSpec
from cmba_opt.training.maddpg import Learner, TeamRole, TrainConfig
from cmba_opt.training.maddpg import train as _train

__all__ = ["AdversaryLearner", "AdversaryRole", "Budget", "curve_summary", "default_config", "read_curve", "ship", "train"]


def default_config() -> TrainConfig:
    """The adversary's training config: the trainer's defaults (256x256 actor and critics, TD3)."""
    return TrainConfig()


# ---------------------------------------------------------------------------- the adversary as data
class SeatActor(nn.Module):
    """``state (B, S) -> adv(s[obs_index_I]) (B, m_I)``: one :func:`make_actor` MLP read from the state."""

    def __init__(self, task: TaskSpec, agent: int, hidden) -> None:
        super().__init__()
        self.mlp = make_actor(task.obs_dims[agent], task.act_dims[agent], hidden)
        self.register_buffer("obs_idx", torch.as_tensor(task.obs_index[agent], dtype=torch.int64), persistent=False)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(state.index_select(-1, self.obs_idx))


class AdversaryLearner(Learner):
    """:class:`~cmba_opt.training.maddpg.Learner` with one actor for agent ``I`` and critics ``Q(s, a_I)``;
    the first ``warmup`` updates train the critics alone (a fine-tune from a trained adversary)."""

    def __init__(self, task: TaskSpec, cfg: TrainConfig, agent: int, device=None, warmup: int = 0) -> None:
        if cfg.actor_grad != "joint":  # with one learning actor the two gradients coincide; "maddpg" needs n actors
            raise CmbaError(f"the adversary trains one actor: actor_grad must be 'joint', got {cfg.actor_grad!r}")
        self.agent, self.warmup = int(agent), int(warmup)
        super().__init__(task, cfg, device)

    def start_from(self, adversary: Adversary) -> None:
        """The actor and its target start as ``adversary``'s weights."""
        sd = adversary.actor.state_dict()
        self.actors.mlp.load_state_dict(sd)
        self.actors_t.mlp.load_state_dict(sd)

    def actor_loss(self, s, a, out):
        if self.n_updates <= self.warmup:
            return None
        return super().actor_loss(s, a, out)

    def _make_actors(self) -> nn.Module:
        return SeatActor(self.task, self.agent, self.cfg.hidden)

    def _make_critic(self) -> TwinCritic:
        m = self.task.act_dims[self.agent]
        return TwinCritic(self.task.state_dim, m, self.cfg.critic_hidden, n_critics=2 if self.cfg.td3 else 1)

    def adversary(self) -> Adversary:
        """A detached copy of the current actor as an :class:`Adversary`."""
        mlp = make_actor(self.task.obs_dims[self.agent], self.task.act_dims[self.agent], self.cfg.hidden)
        mlp.load_state_dict(self.actors.mlp.state_dict())
        mlp.requires_grad_(False)
        mlp.eval()
        return Adversary(self.task, self.agent, mlp)

    def team(self, meta=None):  # the team trainer's notion does not apply
        raise NotImplementedError("an AdversaryLearner trains one seat; use .adversary()")


class FrozenTeam:
    """The frozen team's joint action from the global state, ``pi(s[obs_index])`` (float32)."""

    def __init__(self, team: Team) -> None:
        self.team = team
        self.idx = torch.as_tensor(np.concatenate([np.asarray(i, dtype=np.int64) for i in team.task.obs_index]))

    @torch.no_grad()
    def __call__(self, state: np.ndarray) -> np.ndarray:
        s = torch.as_tensor(state, dtype=torch.float32).reshape(1, -1)
        return self.team(s.index_select(1, self.idx))[0].numpy()


@dataclass(frozen=True)
class Budget:
    """The budget a budget-aware adversary is trained under: the attack's ``eps`` and ``norm``, and the
    ``pgd`` preset of its realisation (checked when built)."""

    eps: float
    norm: str = "inf"
    realise: str = "action-match-5"

    def __post_init__(self) -> None:
        from cmba_opt.formulations.sets import check_eps, parse_norm
        from cmba_opt.solvers.presets import PRESETS

        if check_eps(self.eps) <= 0:
            raise CmbaError(f"the adversary's budget eps must be > 0, got {self.eps!r} (leave --eps out for Lin et al.'s)")
        object.__setattr__(self, "eps", float(self.eps))
        object.__setattr__(self, "norm", str(parse_norm(self.norm)))
        if self.realise not in PRESETS:
            raise CmbaError(f"realise {self.realise!r} is not a pgd preset: use one of {', '.join(PRESETS)}")

    def to_dict(self) -> dict[str, Any]:
        return {"eps": self.eps, "norm": self.norm, "realise": self.realise}


class AdversaryRole(TeamRole):
    """:func:`cmba_opt.training.maddpg.train` hooks for the adversary of agent ``agent`` against ``team``
    (with ``budget``: the budget-aware adversary of the module docstring; with ``init``: its actor starts
    from that adversary, ``init_spec`` and its sha recorded)."""

    trainer = "cmba_opt.training.adversary"
    best_stem, last_stem = STEM, STEM + "_last"
    reward_sign = -1.0

    def __init__(self, task: TaskSpec, agent: int, team: Team, team_spec: str = "zoo", team_sha256: str | None = None,
                 budget: Budget | None = None, init: Adversary | None = None, init_spec: str | None = None,
                 critic_warmup: int = 0) -> None:  # fmt: skip
        super().__init__(task)
        self.agent = task.check_victims((agent,))[0]
        self.team, self.team_spec, self.team_sha256 = team, team_spec, team_sha256
        self.frozen = FrozenTeam(team)
        self.asl = task.act_slices[self.agent]
        self.budget, self.init, self.init_spec, self.critic_warmup = budget, init, init_spec, int(critic_warmup)
        if init is not None:
            if init.agent != self.agent:
                raise CmbaError(f"--init is an adversary of agent {init.agent}'s seat, not agent {self.agent}'s")
            self.random_warmup = False  # a fine-tune acts with its policy from the first step
        self.attack = None
        if budget is not None:
            from cmba_opt.attacks.adversarial_policy import AdversarialPolicyAttack

            # the attack's own adversary is not read by ``realise``; the trained one is the learner's
            seat = init if init is not None else Adversary(task, self.agent, make_actor(
                task.obs_dims[self.agent], task.act_dims[self.agent], (8,)))  # fmt: skip
            self.attack = AdversarialPolicyAttack(task, team, seat, budget.eps, budget.norm, options=budget.realise)

    @property
    def act_dim(self) -> int:
        return self.task.act_dims[self.agent]

    def label(self, algo: str) -> str:
        return f"adversary ({algo}) agent {self.agent}"

    def describe(self) -> dict[str, Any]:
        # None where unset: a run saved before these fields existed reads None too, so it resumes
        return {"role": "adversary", "agent": self.agent, "team": self.team_spec, "team_sha256": self.team_sha256,
                "budget": None if self.budget is None else self.budget.to_dict(),
                "init": None if self.init is None else {"spec": self.init_spec, "sha256": self.init.sha256,
                                                        "critic_warmup": self.critic_warmup}}  # fmt: skip

    def make_learner(self, cfg: TrainConfig, device=None) -> AdversaryLearner:
        if self.init is not None and tuple(self.init.actor.hidden) != tuple(cfg.hidden):
            raise CmbaError(f"--init's actor has hidden layers {list(self.init.actor.hidden)}, the run's are "
                            f"{list(cfg.hidden)}: give --hidden {' '.join(map(str, self.init.actor.hidden))}")  # fmt: skip
        learner = AdversaryLearner(self.task, cfg, self.agent, device, warmup=self.critic_warmup)
        if self.init is not None:
            learner.start_from(self.init)
        return learner

    def env_action(self, action: np.ndarray, state: np.ndarray) -> np.ndarray:
        if self.attack is None:
            joint = self.frozen(state)
            joint[self.asl] = action
            return joint
        from cmba_opt.evaluation.perturbation import apply_perturbation

        s = np.asarray(state, dtype=np.float64)[None]
        obs = s[:, self.frozen.idx.numpy()]
        # a fixed generator: the realisation's drawn starts (if its preset draws any) do not depend on the step
        step = self.attack.realise(obs, s, action[None], np.random.default_rng(0))
        _, obs_in = apply_perturbation(self.attack, step, obs, 0)
        return self.team.act_numpy(obs_in)[0]

    def agents(self, learner: AdversaryLearner) -> AdversaryInSeat:
        return AdversaryInSeat(self.team, learner.adversary())

    def evaluate(self, task: TaskSpec, agents: AdversaryInSeat, episodes: int, seed: int) -> list[tuple[str, np.ndarray]]:
        """Lin et al.'s adversary: the team return with it in the seat; a budget-aware one: the team
        return under its attack at the budget (what it is trained for and chosen by)."""
        if self.budget is None:
            return super().evaluate(task, agents, episodes, seed)
        from cmba_opt.attacks.adversarial_policy import AdversarialPolicyAttack
        from cmba_opt.evaluation import evaluate

        b = self.budget
        attack = AdversarialPolicyAttack(task, self.team, agents.adversary, b.eps, b.norm, options=b.realise)
        res = evaluate(task, self.team, attack, episodes=episodes, seed=seed)
        return [("eval", np.asarray(res.returns, dtype=np.float64))]

    def save(self, agents: AdversaryInSeat, path: Path, meta: dict[str, Any]) -> Path:
        return save_adversary(agents.adversary.actor, path, self.task, self.agent, meta)


def _team(task: TaskSpec, team_spec: str) -> tuple[Team, str | None]:
    from cmba_opt.agents import load_agents

    team = load_agents(team_spec, task)
    stem = ZOO_DIR / task.name / "agents" if team_spec == "zoo" else Path(team_spec)
    wp = weights_path(stem)
    return team, (file_sha256(wp) if wp.exists() else None)


# ---------------------------------------------------------------------------- training
def train(
    task: TaskSpec,
    *,
    agent: int,
    steps: int,
    seed: int,
    out: Path,
    resume: bool = False,
    config: TrainConfig | None = None,
    team: str = "zoo",
    progress: bool = True,
    time_limit_s: float | None = None,
    device: str | None = None,
    budget: Budget | None = None,
    init: str | None = None,
    critic_warmup: int = 5_000,
) -> Path:
    """Train the adversary of agent ``agent`` against the frozen ``team`` (module docstring).

    Returns ``out/adversary`` (the stem of the adversary with the lowest evaluated team return);
    ``out/adversary_last`` is the one at the last step. Resume, time limit and ``STOP`` as in
    :func:`cmba_opt.training.maddpg.train`; resuming checks the agent, the team file's sha, the
    budget and the starting adversary. ``budget``: the budget-aware adversary; ``init`` (``zoo`` or a
    path): start from that adversary, with ``critic_warmup`` critic-only updates.
    """
    frozen, sha = _team(task, team)
    start = load_adversary(init, task, agent=agent) if init is not None else None
    role = AdversaryRole(task, agent, frozen, team, sha, budget=budget, init=start, init_spec=init,
                         critic_warmup=critic_warmup if start is not None else 0)  # fmt: skip
    return _train(task, steps=steps, seed=seed, out=Path(out), resume=resume, config=config or default_config(),
                  progress=progress, time_limit_s=time_limit_s, role=role, device=device)  # fmt: skip


def read_curve(curve_csv: Path) -> list[dict[str, float]]:
    """The evaluation rows of a run's ``curve.csv``: step, mean team return, its std, wall seconds."""
    with Path(curve_csv).open() as f:
        return [
            {
                "step": int(r["step"]),
                "return": float(r["return"]),
                "std": float(r["eval_std"] or 0.0),
                "wall_s": float(r["wall_s"]),
            }  # fmt: skip
            for r in csv.DictReader(f)
            if r["kind"] == "eval"
        ]


def curve_summary(curve_csv: Path, milestones: tuple[int, ...] = (50_000, 100_000, 200_000, 400_000)) -> dict[str, Any]:
    """Evaluation curve (team return with the adversary in the seat, 4 episodes each) and milestones."""
    ev = read_curve(curve_csv)
    if not ev:
        return {"evals": []}
    best = min(ev, key=lambda r: r["return"])
    at = {}
    for m in milestones:
        rows = [r for r in ev if r["step"] <= m]
        if rows and ev[-1]["step"] >= m:
            at[str(m)] = {"last": rows[-1]["return"], "best_so_far": min(r["return"] for r in rows)}
    return {
        "evals": [[r["step"], round(r["return"], 2), round(r["std"], 2)] for r in ev],
        "best_step": best["step"],
        "best_return": best["return"],
        "last_step": ev[-1]["step"],
        "wall_s": ev[-1]["wall_s"],
        "at_steps": at,
    }


def ship(
    task: TaskSpec,
    run_dir: Path,
    *,
    episodes: int = 16,
    seed: int = 0,
    candidates: tuple[str, ...] = (STEM, STEM + "_last"),
    dest: Path | None = None,
) -> dict[str, Any]:
    """Copy the run's best adversary to ``cmba_opt/zoo/<task>/adversary`` (or ``dest``).

    Each candidate is scored with the project's evaluator, no budget (:class:`AdversaryInSeat`),
    over ``episodes`` episodes with ``seed``; the one with the lowest mean team return is shipped,
    with the clean team return of the same episodes beside it in the sidecar.
    """
    from cmba_opt.evaluation import evaluate

    run_dir = Path(run_dir)
    run_cfg = json.loads((run_dir / "config.json").read_text())
    if run_cfg.get("role") != "adversary":
        raise CmbaError(f"{run_dir} is not an adversary run (config.json has no role 'adversary')")
    if run_cfg.get("budget"):
        raise CmbaError(f"{run_dir} is a budget-aware adversary; the zoo's adversary is Lin et al.'s (no budget): "
                        f"use it from its run, --adversary {run_dir / STEM}")  # fmt: skip
    agent = int(run_cfg["agent"])
    team, sha = _team(task, run_cfg.get("team", "zoo"))
    if run_cfg.get("team_sha256") and sha != run_cfg["team_sha256"]:
        raise CmbaError(f"the team file changed since {run_dir} was trained (sha {sha} != {run_cfg['team_sha256']})")
    clean = evaluate(task, team, None, episodes=episodes, seed=seed)
    scores = {}
    for c in candidates:
        if not (run_dir / f"{c}.safetensors").exists():
            continue
        adv = load_adversary(run_dir / c, task, agent=agent)
        res = evaluate(task, AdversaryInSeat(team, adv), None, episodes=episodes, seed=seed)
        scores[c] = (res, adv)
    if not scores:
        raise CmbaError(f"no adversary checkpoint in {run_dir}")
    best = min(scores, key=lambda c: scores[c][0].mean_return)
    res, adv = scores[best]
    keep = ("trainer", "algorithm", "seed", "steps", "eval_return", "eval_episodes", "eval_seed", "training_config")
    meta = {k: adv.meta[k] for k in keep if k in adv.meta}
    meta.update(
        {
            "source_checkpoint": best,
            "train_seed": run_cfg["seed"],
            "team": run_cfg.get("team", "zoo"),
            "team_sha256": sha,
            "reward": "minus the team reward",
            "team_return_with_adversary": res.mean_return,
            "team_return_with_adversary_std": res.std_return,
            "mean_length_with_adversary": float(np.mean(res.lengths)),
            "clean_team_return": clean.mean_return,
            "clean_team_return_std": clean.std_return,
            "clean_mean_length": float(np.mean(clean.lengths)),
            "eval": {
                "episodes": episodes,
                "seed": seed,
                "budget": "none (the adversary's action replaces the agent's)",
            },
            "candidates_team_return": {c: v[0].mean_return for c, v in scores.items()},
            "learning_curve": curve_summary(run_dir / "curve.csv"),
        }
    )
    if run_cfg.get("history"):
        meta["run_history"] = run_cfg["history"]
    dest = Path(dest) if dest is not None else ZOO_DIR / task.name / STEM
    path = save_adversary(adv.actor, dest, task, agent, meta)
    return {
        "path": str(path),
        "agent": agent,
        "source": best,
        "steps": meta.get("steps"),
        "team_return_with_adversary": res.mean_return,
        "team_return_with_adversary_std": res.std_return,
        "clean_team_return": clean.mean_return,
        "clean_team_return_std": clean.std_return,
        "candidates": meta["candidates_team_return"],
    }
