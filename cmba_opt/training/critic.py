"""Fitting the team critic of the critic attack: the Q-function of the frozen zoo team, fitted on transitions.

The zoo ships the MADDPG actors only (the trainer's critics were not kept), so the critic of the
critic attack (Pattanaik et al. 2018) is fitted afterwards, by fitted Q evaluation (FQE) of the
frozen team ``pi``::

    Q(s, a) ~ Q^pi(s, a) = E[ r_t + sum_{k>=1} gamma^k r_{t+k} | s_t = s, a_t = a, then a_{t+k} = pi(o_{t+k}) ]

    minimise  E_(s,a,r,s',o') [ (Q(s, a) - y)^2 ],   y = r + gamma (1 - term) Qbar(s', pi(o'))

with ``Qbar`` a Polyak average of ``Q`` (rate ``tau``) and the Huber loss. ``s`` is the global
state (the input cMBA's dynamics model takes too) and ``a`` the joint action. A time-limit end is
not a termination (it bootstraps), and the last transition of a truncated episode, whose ``o'``
is not recorded, is dropped.

**Data** (:func:`collect`): episodes of the team with observation noise on every agent, uniform
in the linf ball of each radius of ``NOISE_EPS`` (0 = clean), so the data holds actions around
``pi(o)``, where the critic attack moves them. ``pi(o')`` is the clean team's action at the clean
next observation (the policy whose value is estimated).

**The value of the attacked team** (``under``): the same FQE with the team *under an attack* ``A``
as the evaluated policy, ``a' = pi(o' + dx_A(o', s'))`` (the victims' observations perturbed by the
attack's own per-step solve, e.g. MAD on victim 0 at eps 0.1), so

    Q^A(s, a) = E[ r_t + sum_{k>=1} gamma^k r_{t+k} | s_t = s, a_t = a, then a_{t+k} = pi(o_{t+k} + dx_A) ],

the return of taking ``a`` once and being attacked by ``A`` ever after. A critic attack with
``Q^A`` is one step of the attacker's policy improvement over ``A``: ``min_dx Q^A(s, pi(o + dx))``
is at most ``Q^A(s, pi(o + dx_A))``, so with an exact ``Q^A`` acting greedily on it every step is
at least as strong as ``A`` (the policy improvement theorem, for the attacker's MDP), where the
clean team's ``Q^pi`` values the future as if the attack stopped. The data add ``episodes``
episodes under ``A`` itself (the states the attacked team visits), and the check's held-out
episodes are under ``A`` (their ``G_t`` is ``Q^A``'s target). ``A`` must be a per-step attack (its
perturbation a function of the step's observation and state: :data:`UNDER`); a recurrent team is
refused (its next action needs the memory the attack would have left).

**One critic over several cells** (``--eps 0.05,0.1,0.2 --victims each``): ``Q^A(s, a; c)``
conditioned on the cell ``c = (V, eps)`` (:func:`~cmba_opt.agents.critic.cell_features`, appended
to ``(s, a)``), fitted by the same FQE on one data set: every transition carries a cell, its
bootstrap ``a' = pi(o' + dx_{A_c}(o'))`` is that cell's attack and its target
``y = r + gamma Qbar(s', a'; c)``. Episodes under ``A_c`` carry ``c``; each noise transition is
copied for ``copies`` distinct cells drawn at random. So the attack's solves (the fit's cost) are
about those of one single-cell fit times ``copies``, for all cells at once, and the suite's cells
of a task need one critic, not one each. The check is per cell, on held-out episodes under each
``A_c`` (``by_cell``), and the pooled figures over them.

**Check** (:func:`critic_report`): on held-out clean episodes, ``Q(s_t, a_t)`` against the Monte
Carlo discounted return ``G_t = sum_k gamma^k r_{t+k}``, on the steps whose tail after the
episode's end weighs less than 1% (``gamma^{T - t} < 0.01`` or a termination). Reported as R^2
and the rank correlation; a critic that orders states and actions wrongly makes a weak attack,
which the suite then shows.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP
from cmba_opt.tasks import TaskSpec
from cmba_opt.training.stages import Stages, partial_dir, stage_arrays

__all__ = ["FIT", "NOISE_EPS", "UNDER", "collect", "critic_report", "discounted_returns", "fit", "fit_critic",
           "under_attack"]

FIT: dict[str, Any] = {"gamma": 0.99, "steps": 100_000, "batch": 256, "lr": 3e-4, "tau": 0.005,
                       "hidden": (256, 256), "seed": 0}  # fmt: skip

NOISE_EPS = (0.0, 0.05, 0.1, 0.2)
# the per-step attacks whose attacked team has a value of the module docstring (the others keep state across
# steps: the lookahead's commitment, the timed attack's budget)
UNDER = ("mad", "critic", "cmba", "uniform", "gaussian", "adversarial-policy")
ROWS_PER_SOLVE = 4096  # the next states are attacked in chunks of this many rows
CHECKPOINT_EVERY = 10_000  # FQE steps between the saves of a resumable fit (fit_critic's partial work)


def under_attack(task: TaskSpec, team, name: str, eps: float, victims: tuple[int, ...], *, critic: str = "zoo",
                 dynamics: str = "zoo", options: str | dict | None = None):  # fmt: skip
    """The attack ``A`` of ``Q^A`` (module docstring), checked before any work: a family of
    :data:`UNDER` on a feed-forward team, ``eps > 0``, victims of the task; ``options`` its
    ``attack_options`` (e.g. a pgd preset name; ``None``: the family's default)."""
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import family, load_models

    if name not in UNDER:
        raise CmbaError(f"--under {name!r}: the value under an attack needs a per-step attack, one of {', '.join(UNDER)}")
    if bool(getattr(team, "recurrent", False)):
        raise CmbaError("--under needs a feed-forward team: a recurrent team's next action depends on the memory the "
                        "attack left, which FQE's transitions do not hold")  # fmt: skip
    if not eps > 0:
        raise CmbaError(f"--under {name} needs --eps > 0 (the attack's budget), got {eps}")
    victims = task.check_victims(tuple(victims))
    models = load_models(name, task, team=team, critic=critic, dynamics=dynamics, victims=tuple(victims), eps=eps)
    # cMBA reads its pgd preset as solver_options, the other families as attack_options
    key = "solver_options" if "solver_options" in family(name).reads else "attack_options"
    extra = {} if options is None else {key: options}
    return make_attack(name, task, **models, eps=eps, victims=tuple(victims), **extra)


def _attacked_actions(team, attack, o2: np.ndarray, s2: np.ndarray, seed: int) -> torch.Tensor:
    """``pi(o' + dx_A(o', s'))``, the attack's own per-step solve on chunks of rows."""
    rng = np.random.default_rng(seed)
    out = []
    for lo in range(0, len(o2), ROWS_PER_SOLVE):
        o = o2[lo : lo + ROWS_PER_SOLVE]
        attack.reset(len(o), rng)
        o = o + attack.perturb(o, s2[lo : lo + ROWS_PER_SOLVE], rng, episodes=np.arange(len(o))).dx
        with torch.no_grad():
            out.append(team(torch.as_tensor(o, dtype=torch.float32)).double())
    return torch.cat(out)


def collect(task: TaskSpec, team, episodes: int, seed: int, max_steps: int | None = None,
            noise_eps: tuple[float, ...] = NOISE_EPS, under=None, *, cells: list | None = None,
            under_episodes: int | None = None, copies: int = 1, next_actions: bool = True,
            stages: Stages | None = None, name: str = "data") -> dict[str, np.ndarray]:  # fmt: skip
    """Transitions ``s, a, r, s2, a2, term`` (and ``episode``, ``t``) of ``episodes`` episodes per
    noise level of ``noise_eps`` (``a2 = pi(o')``, the clean team at the next clean observation).
    With an attack ``under`` (:func:`under_attack`): ``under_episodes`` (default ``episodes``) more
    episodes under it, and ``a2 = pi(o' + dx_A)``, the attacked team's next action. With a list of
    attacks ``under``, one per cell of ``cells`` (``(victims, eps)`` pairs): ``under_episodes``
    episodes under each, every transition's ``cell`` (its index) and ``cond``
    (:func:`~cmba_opt.agents.critic.cell_features`), each noise transition copied for ``copies``
    distinct random cells, and ``a2`` from its own cell's attack (module docstring).
    ``next_actions=False`` leaves ``a2`` out (a held-out check needs no bootstrap, and under an
    attack it costs one solve per row). With ``stages`` the rollouts and each cell's bootstrap are
    resumable stages named after ``name`` (:mod:`cmba_opt.training.stages`)."""
    from cmba_opt.attacks import make_attack
    from cmba_opt.evaluation import evaluate_many

    many = isinstance(under, (list, tuple))
    unders = list(under) if many else ([] if under is None else [under])
    if many and (cells is None or len(cells) != len(unders) or not 1 <= copies <= len(cells)):
        raise CmbaError(f"collect: {len(unders)} attacks need as many cells and 1 <= copies <= cells, got "
                        f"{None if cells is None else len(cells)} cells and copies={copies}")  # fmt: skip
    k = episodes if under_episodes is None else int(under_episodes)
    attacks = [None if e == 0 else make_attack("uniform", task, eps=e, victims=tuple(range(task.n_agents)))
               for e in noise_eps] + unders  # fmt: skip
    counts = [episodes] * len(noise_eps) + [k] * len(unders)
    recurrent = bool(getattr(team, "recurrent", False))

    def rollouts() -> dict[str, np.ndarray]:
        results = evaluate_many(task, team, attacks, episodes=counts, seeds=[seed + j for j in range(len(attacks))],
                                max_steps=max_steps, record=True)  # fmt: skip
        return _transitions(task, results, max_steps or task.max_episode_steps, recurrent)

    data = stage_arrays(stages, f"{name}-rollouts", rollouts)
    source = data.pop("source")
    if many:
        return _cell_bootstrap(task, team, data, source - len(noise_eps), unders, cells, copies, seed, next_actions,
                               stages, name)  # fmt: skip
    if not next_actions:
        for key in ("o2", "m2"):
            data.pop(key, None)
        return data
    if under is not None:
        o2 = data.pop("o2")
        data["a2"] = stage_arrays(stages, f"{name}-a2",
                                  lambda: {"a2": _attacked_actions(team, under, o2, data["s2"], seed).numpy()})["a2"]  # fmt: skip
        return data
    with torch.no_grad():
        o2 = torch.as_tensor(data.pop("o2"), dtype=torch.float32)
        m2 = torch.as_tensor(data.pop("m2"), dtype=torch.float32) if recurrent else None
        data["a2"] = (team(o2, m2) if recurrent else team(o2)).double().numpy()
    return data


def _transitions(task: TaskSpec, results: list, T: int, recurrent: bool) -> dict[str, np.ndarray]:
    """The recorded episodes of ``results`` as transition rows (:func:`collect`), ``source`` the
    index of the result each row came from."""
    keys = ("s", "a", "r", "s2", "o2", "term", "episode", "t", "source") + (("m2",) * recurrent)
    parts: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    ep = 0
    for src, res in enumerate(results):
        tr = res.traces
        for j, L in enumerate(res.lengths.astype(int)):
            terminated = L < T
            n = L if terminated else L - 1  # a truncated episode's last o' is not recorded
            parts["s"].append(tr["state"][j, :n])
            parts["a"].append(tr["action"][j, :n])
            parts["r"].append(tr["reward"][j, :n])
            parts["s2"].append(tr["state"][j, 1 : n + 1])
            o2 = np.zeros((n, task.obs_dim))
            o2[: L - 1 if terminated else n] = tr["obs"][j, 1 : (L if terminated else n + 1)]
            parts["o2"].append(o2)
            if recurrent:  # the memory the team carries into the next step
                parts["m2"].append(tr["memory"][j, :n])
            term = np.zeros(n, dtype=bool)
            term[n - 1] = terminated
            parts["term"].append(term)
            parts["episode"].append(np.full(n, ep))
            parts["t"].append(np.arange(n))
            parts["source"].append(np.full(n, src))
            ep += 1
    return {key: np.concatenate(v) for key, v in parts.items()}


def _cell_bootstrap(task: TaskSpec, team, data: dict[str, np.ndarray], cell: np.ndarray, attacks: list, cells: list,
                    copies: int, seed: int, next_actions: bool = True, stages: Stages | None = None,
                    name: str = "data") -> dict[str, np.ndarray]:  # fmt: skip
    """The rows of a conditioned fit: noise rows (``cell < 0``) copied for ``copies`` random distinct
    cells, then every row's ``a2`` by its cell's attack (unless ``next_actions`` is false; one
    resumable stage per cell with ``stages``), ``cell`` and ``cond``."""
    from cmba_opt.agents.critic import cell_features

    rng = np.random.default_rng(seed + 20_000)
    noise = np.flatnonzero(cell < 0)
    draws = np.argsort(rng.random((len(noise), len(cells))), axis=1)[:, :copies]  # distinct cells per noise row
    rows = np.concatenate([np.flatnonzero(cell >= 0)] + [noise] * copies)
    cell = np.concatenate([cell[cell >= 0]] + [draws[:, j] for j in range(copies)])
    out = {key: v[rows] for key, v in data.items()}
    o2 = out.pop("o2")
    if next_actions:
        a2 = np.zeros((len(rows), task.act_dim))
        for c, attack in enumerate(attacks):
            mine = np.flatnonzero(cell == c)
            if len(mine):
                a2[mine] = stage_arrays(stages, f"{name}-a2-cell{c}", lambda: {
                    "a2": _attacked_actions(team, attack, o2[mine], out["s2"][mine], seed + c).numpy()})["a2"]  # noqa: B023
        out["a2"] = a2
    out["cell"] = cell
    out["cond"] = np.stack([cell_features(task, *cells[c]) for c in range(len(cells))])[cell]
    return out


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_{k >= 0} gamma^k r_{t+k}`` of one episode's rewards (to its recorded end)."""
    g, out = 0.0, np.zeros(len(rewards))
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def fit(task: TaskSpec, data: dict[str, np.ndarray], progress: bool = False, checkpoint: str | Path | None = None,
        **options: Any) -> tuple[MLP, dict[str, Any]]:  # fmt: skip
    """FQE of the module docstring on ``data`` (:func:`collect`); returns ``Q`` and its fit record.
    With ``checkpoint`` (a file) the fit's state is saved there every :data:`CHECKPOINT_EVERY` steps
    and a fit that finds one goes on from it, to the same ``Q`` as a fit that was not stopped."""
    unknown = set(options) - set(FIT)
    if unknown:
        raise CmbaError(f"critic fit has no option {sorted(unknown)[0]!r}; its options are {', '.join(FIT)}")
    o = {**FIT, **options}
    if not 0 < float(o["gamma"]) < 1 or int(o["steps"]) < 1:
        raise CmbaError(f"critic fit needs 0 < gamma < 1 and steps >= 1, got gamma={o['gamma']}, steps={o['steps']}")
    torch.manual_seed(int(o["seed"]))
    rng = np.random.default_rng(int(o["seed"]))
    cond = [data["cond"]] if "cond" in data else []  # a conditioned fit's cell features (module docstring)
    x = np.concatenate([data["s"], data["a"], *cond], 1)
    x2 = np.concatenate([data["s2"], data["a2"], *cond], 1)
    gamma = float(o["gamma"])
    q = MLP(x.shape[1], 1, o["hidden"], activation="relu")
    # the output scale of Q^pi: the per-step reward scale over (1 - gamma)
    q.set_normalization(x.mean(0), x.std(0), [data["r"].mean() / (1 - gamma)], [max(data["r"].std(), 1e-3) / (1 - gamma)])
    qbar = MLP(x.shape[1], 1, o["hidden"], activation="relu")
    qbar.load_state_dict(q.state_dict())
    qbar.requires_grad_(False)
    opt = torch.optim.Adam(q.parameters(), lr=float(o["lr"]))
    X, X2 = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(x2, dtype=torch.float32)
    R = torch.as_tensor(data["r"], dtype=torch.float32)
    keep = torch.as_tensor(~data["term"], dtype=torch.float32)
    tau, losses, start = float(o["tau"]), [], 0
    if checkpoint is not None and Path(checkpoint).exists():
        state = torch.load(checkpoint, weights_only=True)
        q.load_state_dict(state["q"])
        qbar.load_state_dict(state["qbar"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = json.loads(state["rng"])
        losses, start = state["losses"].tolist(), int(state["step"])
    for step in range(start, int(o["steps"])):
        if checkpoint is not None and step > start and step % CHECKPOINT_EVERY == 0:
            state = {"q": q.state_dict(), "qbar": qbar.state_dict(), "opt": opt.state_dict(), "step": step,
                     "rng": json.dumps(rng.bit_generator.state), "losses": torch.tensor(losses, dtype=torch.float64)}  # fmt: skip
            torch.save(state, f"{checkpoint}.tmp")
            os.replace(f"{checkpoint}.tmp", checkpoint)
        idx = torch.as_tensor(rng.integers(len(X), size=int(o["batch"])))
        with torch.no_grad():
            y = R[idx] + gamma * keep[idx] * qbar(X2[idx])[:, 0]
        loss = torch.nn.functional.huber_loss(q(X[idx])[:, 0] / q.out_std[0], y / q.out_std[0])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for p, pb in zip(q.parameters(), qbar.parameters()):
                pb.lerp_(p, tau)
        losses.append(float(loss.detach()))
        if progress and step % 5000 == 0:
            print(f"  step {step}: td loss {np.mean(losses[-500:]):.4g}", flush=True)
    q.requires_grad_(False)
    q.eval()
    record = {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in o.items()}, "transitions": int(len(X)),
               "td_loss_last_1000": float(np.mean(losses[-1000:]))}  # fmt: skip
    return q, record


def check_horizon(gamma: float) -> int:
    """The fewest steps ``T`` an episode that does not end needs for :func:`critic_report` to check
    one of its steps: its recorded rows are ``T - 1`` (the last transition's ``o'`` is not kept) and
    row ``t`` is checked when more than the horizon ``log 0.01 / log gamma`` rows follow from it, so
    ``T - 1 > horizon`` (460 at gamma 0.99)."""
    return math.floor(math.log(0.01) / math.log(gamma)) + 2


def critic_report(q: MLP, data: dict[str, np.ndarray], gamma: float) -> dict[str, Any]:
    """``Q(s_t, a_t)`` against the Monte Carlo ``G_t`` on held-out transitions (module docstring);
    on the data of a conditioned fit (``cond``, ``cell``) ``Q(s_t, a_t; c)``, and ``by_cell`` the same
    figures of each cell's episodes."""
    qs, gs, cs = [], [], []
    horizon = math.log(0.01) / math.log(gamma)
    cond = [data["cond"]] if "cond" in data else []
    for ep in np.unique(data["episode"]):
        rows = np.flatnonzero(data["episode"] == ep)
        g = discounted_returns(data["r"][rows], gamma)
        terminated = bool(data["term"][rows[-1]])
        ok = np.ones(len(rows), bool) if terminated else (len(rows) - np.arange(len(rows)) > horizon)
        if not ok.any():
            continue
        with torch.no_grad():
            x = np.concatenate([data["s"][rows[ok]], data["a"][rows[ok]], *(c[rows[ok]] for c in cond)], 1)
            qs.append(q(torch.as_tensor(x, dtype=torch.float32))[:, 0].double().numpy())
        gs.append(g[ok])
        cs.append(data["cell"][rows[ok]] if "cell" in data else np.zeros(int(ok.sum()), int))
    if not qs:
        raise CmbaError("no held-out step has a return to check the critic against: collect longer episodes")
    qv, gv, cv = np.concatenate(qs), np.concatenate(gs), np.concatenate(cs)
    out: dict[str, Any] = _agreement(qv, gv)
    if "cell" in data:
        out["by_cell"] = [{"cell": int(c), **_agreement(qv[cv == c], gv[cv == c])} for c in np.unique(cv)]
    return out


def _agreement(qv: np.ndarray, gv: np.ndarray) -> dict[str, float]:
    r2 = 1.0 - float(np.mean((qv - gv) ** 2) / max(np.var(gv), 1e-12))
    rank = np.corrcoef(np.argsort(np.argsort(qv)), np.argsort(np.argsort(gv)))[0, 1] if len(qv) > 1 else float("nan")
    return {"r2": r2, "spearman": float(rank), "steps_checked": int(len(gv)), "mean_return_to_go": float(gv.mean()),
            "mean_q": float(qv.mean())}  # fmt: skip


def fit_critic(task: TaskSpec, agents: str, out, *, episodes: int = 16, holdout: int = 4, steps: int = FIT["steps"],
               seed: int = 0, max_steps: int | None = None, progress: bool = False, under: str | None = None,
               eps: float = 0.0, victims: tuple[int, ...] = (0,), cells: list | None = None,
               under_options: str | dict | None = None, copies: int = 1) -> dict[str, Any]:  # fmt: skip
    """Collect, fit and check the critic of team ``agents`` (a spec of
    :func:`~cmba_opt.agents.load_agents`) and save it to ``out`` (safetensors + JSON sidecar, with the
    team's fingerprint, the fit's record and the held-out check); returns the summary ``cmba
    fit-critic`` prints. ``episodes`` per noise level of :data:`NOISE_EPS`, ``holdout`` clean
    episodes for :func:`critic_report`. With ``under`` (a family of :data:`UNDER`, its
    ``under_options``) it fits ``Q^A`` of that attack at ``eps`` on ``victims`` (module docstring):
    the held-out episodes are under the attack, and the sidecar's ``under`` records it. ``cells``,
    several ``(victims, eps)`` pairs, fits one critic conditioned on the cell instead: ``episodes``
    and ``holdout`` episodes under the attacks in all (at least 2 per cell), each noise transition
    copied for ``copies`` cells. The run's partial work (the rollouts, each cell's bootstrap, the
    fit's state) is kept in ``OUT.partial`` until the critic is saved, so the same call, run again
    after it was stopped, goes on from there (:mod:`cmba_opt.training.stages`)."""
    from cmba_opt.agents import load_agents
    from cmba_opt.agents.critic import save_critic, team_fingerprint

    if episodes < 1 or holdout < 1 or steps < 1:
        raise CmbaError(f"--episodes, --holdout and --steps must be >= 1, got {episodes}, {holdout}, {steps}")
    cells = [(tuple(victims), float(eps))] if cells is None else [(tuple(v), float(e)) for v, e in cells]
    if under is None and len(cells) > 1:
        raise CmbaError("several cells condition the value of an attacked team: give the attack (--under)")
    if len(cells) > 1 and not 1 <= copies <= len(cells):
        raise CmbaError(f"--cell-copies must be between 1 and the number of cells ({len(cells)}), got {copies}")
    if len({(tuple(sorted(v)), e) for v, e in cells}) != len(cells):
        raise CmbaError("the cells (victims, eps) of one critic must differ: a cell is given twice")
    least = check_horizon(FIT["gamma"])
    if max_steps is not None and max_steps < least:
        raise CmbaError(f"--max-steps {max_steps} is below the held-out check's horizon: an episode that does not "
                        f"end has no step whose discounted return it can check; give at least {least} or leave it out")  # fmt: skip
    team = load_agents(agents, task)
    attacks = [] if under is None else [under_attack(task, team, under, e, v, options=under_options) for v, e in cells]
    many = len(cells) > 1
    per, held_per = (max(2, math.ceil(episodes / len(cells))), max(2, math.ceil(holdout / len(cells)))) if many \
        else (episodes, holdout)  # fmt: skip
    kind = {"under": attacks, "cells": cells, "copies": copies} if many else {"under": attacks[0] if attacks else None}
    key = {"task": task.name, "agents": agents, "team_fingerprint": team_fingerprint(team, task).tolist(),
           "episodes": episodes, "holdout": holdout, "steps": steps, "seed": seed, "max_steps": max_steps,
           "under": [a.config() for a in attacks], "cells": cells, "copies": copies, "noise_eps": NOISE_EPS,
           "fit": FIT}  # fmt: skip
    stages = Stages(partial_dir(out), key, what="fit-critic")
    data = collect(task, team, episodes, seed, max_steps=max_steps, under_episodes=per, stages=stages, **kind)
    q, record = fit(task, data, progress=progress, checkpoint=stages.path("fit", ".pt"), steps=steps, seed=seed)
    held = collect(task, team, held_per, seed + 10_000, max_steps=max_steps, noise_eps=() if attacks else (0.0,),
                   under_episodes=held_per, next_actions=False, stages=stages, name="holdout", **kind)  # fmt: skip
    report = critic_report(q, held, record["gamma"])
    for row in report.get("by_cell", []):
        v, e = cells[row["cell"]]
        row.update(victims=list(v), eps=e)
    meta = {"agents": agents, "team_fingerprint": team_fingerprint(team, task).tolist(), "fit": record,
            "holdout": report, "data": {"episodes_per_noise_level": episodes, "noise_eps": list(NOISE_EPS),
                                        "seed": seed}}  # fmt: skip
    if many:
        meta["data"].update(episodes_under_each_cell=per, holdout_under_each_cell=held_per, cell_copies=copies)
        common = {k: v for k, v in attacks[0].config().items() if k not in ("eps", "victims")}
        meta["under"] = {**common, "cells": [[list(v), e] for v, e in cells]}
    elif attacks:
        meta["under"] = {**attacks[0].config(), "victims": list(cells[0][0])}
    save_critic(out, q, task, meta)
    stages.remove()
    return {"task": task.name, "critic": str(out), "transitions": record["transitions"], **report,
            **({"under": meta["under"]} if attacks else {})}  # fmt: skip
