"""The lookahead attack: choose the victims' worst reachable action by the predicted return, then realise it.

MAD pushes the victims' actions as far as the budget allows; cMBA pulls the next predicted state
towards a failure state. Neither asks which reachable action is worst for the team over the next
few steps. The published attacks that beat MAD on MuJoCo do (the Zero-One attack of Bak et al.
2024; ATLA's learned optimal attack): choose a bad action, realise it with a targeted perturbation.
Per step and batch row, with the victims ``V`` and their action box's vertices ``v_1 .. v_K``:

1. **Candidates** (each a feasible ``dx``, all through the solver layer):
   ``dx_0`` = MAD's answer, ``argmax_{dx in C} ||pi_V(o + dx) - pi_V(o)||^2`` (the ``mad`` preset),
   with ``critic_candidate`` the critic attack's ``argmin_{dx in C} Q(s, pi(o + dx))``, and
   ``dx_k = argmin_{dx in C} ||pi_V(o + dx) - v_k||^2`` (:class:`~cmba_opt.formulations.objectives.ActionMatch`,
   one batched solve over the ``K B`` rows, started from ``0`` and from ``dx_0``): the action of the
   victims nearest each bang-bang corner that the budget reaches.
2. **Choice** by the team's return over ``H`` steps predicted by ``f_d`` and the task's reward
   (:class:`~cmba_opt.formulations.objectives.PredictedReturn`, the victims holding their action):
   the ``pgd`` solver on that problem with the candidates as its starts and ``refine`` steps (0:
   score and keep the best; never worse than ``dx = 0`` by the model, unless ``zero=False``: then
   ``dx = 0`` is no candidate, the choice is among the attacks' answers only).

Cheaper candidates (the strongest attack's): ``mad_starts`` adds MAD's other local maxima (the
best point of each of its restarts, free: the search ran them); ``screen_vertices = k`` matches only
the ``k`` vertices of the lowest ``Q(s, a)`` per row; ``screen = k`` scores only MAD's answer and
the ``k`` other candidates of the lowest ``Q(s, pi(o + dx))`` (one forward pass of the critic each).

The model is forward-only on the scored candidates (``(S + 2) H`` evaluations of ``f_d`` per row,
with the clean point and the re-check), and gradients run through the small actors alone, unless
``refine > 0``. ``score``: ``model`` (the default), ``critic`` (the fitted ``Q(s, a)`` instead of
the rollout) or ``simulator`` (:class:`~cmba_opt.formulations.objectives.SimulatedReturn`: the
episode's own MuJoCo, a stronger threat model and the yardstick of the model's score). ``margin``:
MAD's answer is the incumbent (``incumbent="target"``: cMBA's, for a step over cMBA), replaced only
by a candidate that scores lower by the margin (``pgd``'s ``incumbent_margin``). ``commit = K``: a
row whose choice is a family's answer (MAD's, the critic attack's, cMBA's) keeps taking that
family's answer, unscored, for the next ``K - 1`` steps of its episode (the families gain by
pushing the same way step after step; a per-step choice can mix them into something weaker than
either).

``--attack strongest`` (:class:`StrongestAttack`) is this attack with options frozen per task and
critic, measured in ``docs/experiments.md`` ("The strongest attack" and after): with the model's
5-step return alone the lookahead is weaker than MAD on the cheetahs and Ant, and so is the
simulator's own 5-step return; with the clean critic's value beyond the horizon and MAD's answer kept
unless beaten by the margin (:data:`cmba_opt.solvers.presets.STRONGEST`) it is best or tied with MAD,
the critic attack and cMBA in most deciding cells; with the team's value under MAD, ``Q^MAD``, as
the only score (:data:`cmba_opt.solvers.presets.STRONGEST_STEP`, the policy improvement step over
MAD: MAD's answer is a candidate, so by ``Q^MAD`` the choice is never worse than MAD's) it is the
lowest of every family on all of HalfCheetah-2x3's suite cells at 64 episodes.
"""

from __future__ import annotations

import itertools
import time
from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.agents.critic import check_critic_team
from cmba_opt.agents.team import actions_of, bind, rows_of, tiled
from cmba_opt.attacks.base import Attack, AttackStep, solution_step, victim_mask
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import (
    ActionDeviation,
    ActionMatch,
    PredictedReturn,
    SimulatedReturn,
    Target,
    TargetDistance,
    TeamValue,
)
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.formulations.reward import TaskReward
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.pgd import check_options, draw_starts
from cmba_opt.solvers.presets import BASE, PRESETS, STEP_CRITIC, resolve_preset, step_covers, strongest_options
from cmba_opt.tasks import TaskSpec

# the lookahead's own settings; the search settings of its stages are pgd presets
DEFAULTS: dict[str, Any] = {
    "horizon": 5,  # H, the predicted steps
    "hold": True,  # the victims hold their action over the horizon
    "fall_value": 100.0,  # what the model charges an episode for ending
    "vertices": 16,  # at most this many vertices of the victims' action box (all when 2^m is fewer)
    "saturation": 1.0,  # the vertices' scale (1: the box's corners)
    "mad": "mad",  # the pgd preset of the MAD candidate ("" for none)
    "match_steps": 15,  # steepest steps of 0.5 eps of each vertex's action match
    "refine": 0,  # pgd steps on the predicted return from the candidates
    "sharpness": 50.0,  # of the soft healthy indicator
    "score": "model",  # "model": f_d and the task's reward; "critic": Q(s, a); "simulator": the episode's own MuJoCo
    "terminal": False,  # the model's (or simulator's) score adds the critic's value of the last state (discounted)
    "margin": 0.0,  # keep MAD's answer unless another candidate scores lower by more than this
    "critic_candidate": False,  # the critic attack's answer is a candidate too (True: the critic preset; or a preset name)
    "screen_vertices": 0,  # match only this many vertices per row, those of the lowest Q(s, a) (0: every vertex)
    "mad_starts": False,  # the other local maxima of MAD's search (its restarts' answers) are candidates too
    "screen": 0,  # score only MAD's answer and this many other candidates per row, those of the lowest Q(s, pi(o + dx)) (0: all)
    "target_candidate": "",  # a pgd preset: cMBA's answer on problem (1) (the paper's target) under it is a candidate too
    "commit": 1,  # steps a row keeps the family (MAD, critic, target) its scored choice picked; 1: choose every step
    "zero": True,  # dx = 0 (no perturbation) is a candidate of the choice too
    "incumbent": "mad",  # the answer the margin keeps: MAD's ("mad") or cMBA's ("target", with target_candidate)
}
# options added after cells were stored: a cell's config leaves them out at their default, so those cells keep their hashes
ADDED_LATER: tuple[str, ...] = ("commit", "zero", "incumbent")


def check_lookahead(opts: dict[str, Any]) -> dict[str, Any]:
    """The complete settings of ``opts`` on :data:`DEFAULTS`, refused in one line when they cannot run."""
    unknown = sorted(set(opts) - set(DEFAULTS))
    if unknown:
        raise CmbaError(f"the lookahead attack has no option {unknown[0]!r}; its options are {', '.join(DEFAULTS)}")
    o = {**DEFAULTS, **opts}
    for key in ("horizon", "vertices", "match_steps", "refine", "screen_vertices", "screen", "commit"):
        v, least = o[key], 1 if key in ("horizon", "commit") else 0
        if isinstance(v, bool) or int(v) != v or v < least:
            raise CmbaError(f"lookahead option {key} must be an integer >= {least}, got {v!r}")
    if o["score"] not in ("model", "critic", "simulator"):
        raise CmbaError(f"lookahead option score must be 'model', 'critic' or 'simulator', got {o['score']!r}")
    if o["terminal"] and o["score"] == "critic":
        raise CmbaError("lookahead option terminal (the critic beyond the horizon) goes with score='model' or 'simulator'")
    if o["score"] == "simulator" and o["refine"]:
        raise CmbaError("the simulator score has no gradient: give refine=0 with score='simulator'")
    c = o["critic_candidate"]
    if not isinstance(c, bool) and c not in PRESETS:
        raise CmbaError(f"lookahead option critic_candidate must be true, false or a pgd preset, got {c!r}")
    if (o["mad_starts"] or o["screen"]) and not o["mad"]:
        raise CmbaError("lookahead options mad_starts and screen build on MAD's answer: give mad a preset")
    if o["screen_vertices"] and not o["vertices"]:
        raise CmbaError("lookahead option screen_vertices screens the vertices: give vertices > 0")
    if o["target_candidate"] and o["target_candidate"] not in PRESETS:
        raise CmbaError(f"lookahead option target_candidate={o['target_candidate']!r} is not a pgd preset or ''")
    if not np.isfinite(float(o["margin"])) or float(o["margin"]) < 0:
        raise CmbaError(f"lookahead option margin must be finite and >= 0, got {o['margin']!r}")
    if o["incumbent"] not in ("mad", "target"):
        raise CmbaError(f"lookahead option incumbent must be 'mad' or 'target', got {o['incumbent']!r}")
    if o["incumbent"] == "target" and not o["target_candidate"]:
        raise CmbaError("lookahead option incumbent='target' keeps cMBA's answer: give target_candidate a pgd preset")
    if float(o["margin"]) and o["incumbent"] == "mad" and not o["mad"]:
        raise CmbaError("lookahead option margin keeps MAD's answer: it needs the mad candidate (mad='mad')")
    if not isinstance(o["zero"], bool):
        raise CmbaError(f"lookahead option zero must be true or false, got {o['zero']!r}")
    if not 0 < float(o["saturation"]) <= 1:
        raise CmbaError(f"lookahead option saturation must be in (0, 1], got {o['saturation']!r}")
    if o["mad"] and o["mad"] not in PRESETS:
        raise CmbaError(f"lookahead option mad={o['mad']!r} is not a pgd preset ({', '.join(PRESETS)}) or ''")
    if not o["mad"] and not o["vertices"] and not o["target_candidate"] and o["critic_candidate"] is False:
        raise CmbaError("the lookahead attack needs candidates: give mad a preset, vertices > 0, target_candidate "
                        "or critic_candidate")  # fmt: skip
    return o


def box_vertices(m: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """``(K, m)`` vertices of ``[-1, 1]^m``: all ``2^m`` when they are at most ``count``, else ``count``
    drawn from ``rng``."""
    if 2**m <= count:
        return np.array(list(itertools.product((-1.0, 1.0), repeat=m)))
    return np.sign(rng.uniform(-1.0, 1.0, size=(count, m)))


class LookaheadAttack(Attack):
    """See module docstring; ``options``: overrides of :data:`DEFAULTS`."""

    name = "lookahead"
    needs: ClassVar[frozenset[str]] = frozenset({"team", "dynamics", "critic"})
    reads: ClassVar[frozenset[str]] = frozenset({"attack_options"})
    timed: ClassVar[bool] = True

    def __init__(self, task: TaskSpec, team, dynamics, eps: float, norm: object = "inf", *, critic=None,
                 victims: tuple[int, ...] = (0,), budget: str = "shared",
                 options: dict[str, Any] | None = None) -> None:  # fmt: skip
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        if not getattr(team, "differentiable", True):
            raise CmbaError("the lookahead attack descends through the victims' policies, and this team's actions "
                            "carry no gradient: use the uniform or gaussian attacks")  # fmt: skip
        self.opts = self.options_of(task.name, options, conditioned=critic is not None and critic.conditioned,
                                    eps=eps, norm=norm, victims=victims)  # fmt: skip
        self.reward = TaskReward.of(task, self.opts["sharpness"]) if self.opts["score"] == "model" else None
        self.team, self.dynamics = team, dynamics.to(module_device(team))
        self._now = team  # the team of the rows being solved (perturb binds a recurrent team's memory)
        wants_critic = self.opts["critic_candidate"] or self.opts["screen_vertices"] or self.opts["screen"]
        if (self.opts["score"] == "critic" or self.opts["terminal"] or wants_critic) and critic is None:
            raise CmbaError("the lookahead attack's critic score needs a critic (cmba fit-critic)")
        self.victims = task.check_victims(victims)
        if critic is not None:
            check_critic_team(critic, team)
        self.critic = None if critic is None else critic.at(self.victims, eps, norm).to(module_device(team))
        self.solver = get_solver("pgd")
        self.mad = {**BASE, **PRESETS[self.opts["mad"]]} if self.opts["mad"] else None
        self.match = {**BASE, **PRESETS["action-match"], "steps": int(self.opts["match_steps"]), "step": 0.5,
                      "schedule": "cosine", "prefer_zero": False}  # fmt: skip
        c = self.opts["critic_candidate"]
        self.critic_opts = {**BASE, **PRESETS["critic" if c is True else c]} if c else None
        for o in (self.mad, self.match, self.critic_opts):
            if o is not None:
                check_options(o, self.name)

    @classmethod
    def preset_options(cls, task: str, conditioned: bool = False, eps: float | None = None,
                       norm: object = "inf", victims: tuple[int, ...] | None = None) -> dict[str, Any]:  # fmt: skip
        """The options this family starts from on the task named ``task`` before the caller's, with a
        critic ``conditioned`` on the attack cells or not, at budget ``eps`` under ``norm`` on
        ``victims`` (none: :data:`DEFAULTS`; the strongest attack's are its preset)."""
        return {}

    @classmethod
    def options_of(cls, task: str, options: Any, conditioned: bool = False, eps: float | None = None,
                   norm: object = "inf", victims: tuple[int, ...] | None = None) -> dict[str, Any]:  # fmt: skip
        """The complete options on task ``task`` at budget ``eps`` on ``victims``: :data:`DEFAULTS`, the
        family's preset, ``options``."""
        if options is not None and not isinstance(options, dict):
            raise CmbaError(f"the {cls.name} attack's options are a JSON object of {', '.join(DEFAULTS)}, got {options!r}")
        return check_lookahead({**cls.preset_options(task, conditioned, eps, norm, victims), **(options or {})})

    @classmethod
    def create(cls, task, settings, models) -> LookaheadAttack:
        critic = models.get("critic")
        opts = cls.options_of(task.name, settings.attack_options, conditioned=critic is not None and critic.conditioned,
                              eps=settings.eps, norm=settings.norm, victims=settings.victims)  # fmt: skip
        return cls(task, models["team"], models["dynamics"], settings.eps, settings.norm, victims=settings.victims,
                   budget=settings.budget, options=opts, critic=critic)  # fmt: skip

    @classmethod
    def cell_conditioned(cls, cell: dict[str, Any]) -> bool:
        """Whether the critic a planned cell of this family reads is conditioned on the attack cells
        (what its preset depends on; the lookahead's does not)."""
        return False

    @classmethod
    def cell_config(cls, cell: dict[str, Any]) -> dict[str, Any]:
        c = super().cell_config(cell)
        # the settings it ran, all of them
        opts = cls.options_of(cell["task"], c.get("attack_options"), conditioned=cls.cell_conditioned(cell),
                              eps=cell.get("eps"), norm=cell.get("norm", "inf"), victims=cell.get("victims"))  # fmt: skip
        c["attack_options"] = {k: v for k, v in opts.items() if k not in ADDED_LATER or v != DEFAULTS[k]}
        return c

    def problem(self, obs: np.ndarray, state: np.ndarray, objective) -> FixedVictimProblem:
        """Problem (1) of rows ``obs``, ``state`` on the victims' budget set with ``objective`` (a
        recurrent team at this step's memory, tiled as ``obs`` is)."""
        return FixedVictimProblem.build(self.task, tiled(self._now, obs.shape[0]), None, obs, state, eps=self.eps,
                                        norm=self.norm,
                                        victims=victim_mask(self.task, self.victims, obs.shape[0]), budget=self.budget,
                                        objective=objective)  # fmt: skip

    def candidates(self, obs: np.ndarray, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Stage 1: the candidate perturbations ``(S, B, D)`` (see module docstring)."""
        B, D = obs.shape
        out = []
        more = []
        if self.mad is not None:
            p = self.problem(obs, state, ActionDeviation(self.victims))
            sol = self.solver.solve(p, initial=draw_starts(self.mad, B, D, self.eps, rng), **self.mad)
            out.append(sol.dx)
            if self.opts["mad_starts"]:  # MAD's other local maxima (each restart's best point)
                more = list(sol.extra["start_dx"])
        if self.critic_opts is not None:
            p = self.problem(obs, state, TeamValue(self.critic, self.victims))
            copts = self.critic_opts
            out.append(self.solver.solve(p, initial=draw_starts(copts, B, D, self.eps, rng), **copts).dx)
        if self.opts["target_candidate"]:
            from cmba_opt.solvers.presets import pgd_options

            p = self.problem(obs, state, TargetDistance.resolve(self.task, self._now, self.dynamics, obs, state,
                                                                Target.paper(self.task)))  # fmt: skip
            topts = pgd_options(resolve_preset(self.opts["target_candidate"], self.norm, self.task.name))
            out.append(self.solver.solve(p, initial=draw_starts(topts, B, D, self.eps, rng, zero_draws=False), **topts).dx)
        named = len(out)  # the families' answers (MAD, critic, target) come first
        sl = self.task.act_slices
        m = sum(sl[i].stop - sl[i].start for i in self.victims)
        K = int(self.opts["vertices"])
        if K:
            verts = box_vertices(m, K, rng) * float(self.opts["saturation"])
            targets = np.repeat(verts[:, None], B, axis=1)  # (K, B, m)
            k = int(self.opts["screen_vertices"])
            if 0 < k < len(verts):  # per row, the k vertices the critic values lowest
                order = np.argsort(self.vertex_values(obs, state, verts), axis=0, kind="stable")[:k]
                targets = verts[order]
            K = len(targets)
            target = torch.as_tensor(targets.reshape(K * B, m), dtype=torch.float32, device=module_device(self.team))
            p = self.problem(np.tile(obs, (K, 1)), np.tile(state, (K, 1)), ActionMatch(self.victims, target))
            starts = [np.zeros((K * B, D))] + ([np.tile(out[0], (K, 1))] if out else [])
            dx = self.solver.solve(p, initial=np.stack(starts), **{**self.match, "restarts": len(starts)}).dx
            out.extend(dx.reshape(K, B, D))
        cands = np.stack(out + more)
        self.families = named
        self.full = cands
        self.origin = np.repeat(np.arange(len(cands))[:, None], B, axis=1)  # (S, B): each candidate's index in ``full``
        k = int(self.opts["screen"])
        if 0 < k < len(cands) - 1:  # MAD's answer and, per row, the k others the critic values lowest
            q = self.candidate_values(obs, state, cands[1:])
            q[np.all(cands[1:] == cands[0], axis=-1)] = np.inf  # MAD's answer itself is scored anyway
            pick = np.argsort(q, axis=0, kind="stable")[:k] + 1  # (k, B)
            cands = np.concatenate([cands[:1], cands[pick, np.arange(B)]])
            self.origin = np.concatenate([self.origin[:1], pick])
        return cands

    @torch.no_grad()
    def candidate_values(self, obs: np.ndarray, state: np.ndarray, cands: np.ndarray) -> np.ndarray:
        """``(S, B)``: the critic's ``Q(s, pi(o + dx))`` of each candidate (the critic attack's objective)."""
        S, B, D = cands.shape
        p = self.problem(np.tile(obs, (S, 1)), np.tile(state, (S, 1)), TeamValue(self.critic, self.victims))
        return p.value(cands.reshape(S * B, D)).reshape(S, B)

    @torch.no_grad()
    def vertex_values(self, obs: np.ndarray, state: np.ndarray, verts: np.ndarray) -> np.ndarray:
        """``(K, B)``: the critic's ``Q(s, a)`` of each row's clean joint action with the victims'
        actions replaced by each vertex ``v_k`` (what the match would reach if the budget allowed)."""
        dev = module_device(self.team)
        o = torch.as_tensor(obs, dtype=torch.float32, device=dev)
        a = torch.cat([actions_of(self._now, o, [i]) for i in range(self.task.n_agents)], dim=-1)
        cols = np.concatenate([np.arange(self.task.act_slices[i].start, self.task.act_slices[i].stop) for i in self.victims])
        K, B = len(verts), obs.shape[0]
        a = a.repeat(K, 1)
        a[:, cols] = torch.as_tensor(np.repeat(verts, B, axis=0), dtype=a.dtype, device=dev)
        s = torch.as_tensor(state, dtype=torch.float32, device=dev).repeat(K, 1)
        return self.critic(s, a).double().cpu().numpy().reshape(K, B)

    @property
    def uses_simulators(self) -> bool:
        """Whether the evaluator hands this attack its episodes' simulators (:meth:`bind_simulators`)."""
        return self.opts["score"] == "simulator"

    def bind_simulators(self, simulators: list) -> None:
        """The evaluator's :class:`~cmba_opt.tasks.Simulator` of each episode, for ``score="simulator"``."""
        self._simulators = list(simulators)

    def objective(self, episodes: np.ndarray | None = None) -> PredictedReturn | SimulatedReturn | TeamValue:
        """Stage 2's score: the predicted return, or (``score="simulator"``) the simulated one of ``episodes``."""
        H, hold, fall = int(self.opts["horizon"]), bool(self.opts["hold"]), float(self.opts["fall_value"])
        if self.opts["score"] == "model":
            if self.opts["terminal"]:
                return PredictedReturn(self.dynamics, self.reward, self.victims, H, hold, fall, terminal=self.critic,
                                       gamma=float(self.critic.meta.get("fit", {}).get("gamma", 0.99)))  # fmt: skip
            return PredictedReturn(self.dynamics, self.reward, self.victims, H, hold, fall)
        if self.opts["score"] == "critic":
            return TeamValue(self.critic, self.victims)
        sims = getattr(self, "_simulators", None)
        if sims is None or episodes is None:
            raise CmbaError("the lookahead attack's simulator score needs the episodes' simulators: run it through "
                            "the evaluator (cmba evaluate / sweep), which hands them over")  # fmt: skip
        if self.opts["terminal"]:
            return SimulatedReturn(tuple(sims[int(k)] for k in episodes), self.victims, H, hold, fall, terminal=self.critic,
                                   gamma=float(self.critic.meta.get("fit", {}).get("gamma", 0.99)))  # fmt: skip
        return SimulatedReturn(tuple(sims[int(k)] for k in episodes), self.victims, H, hold, fall)

    def reset(self, n_episodes: int, rng: np.random.Generator) -> None:
        self._kept: dict[int, tuple[int, int]] = {}  # episode -> (family index in ``full``, steps left) of ``commit``

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        t0 = time.perf_counter()
        B = obs.shape[0]
        self._now = bind(self.team, memory)  # the team of this step's rows (a recurrent team at their memory)
        cands = self.candidates(obs, state, rng)
        self._kept = getattr(self, "_kept", {})
        ep = np.arange(B) if episodes is None else np.asarray(episodes)
        kept = self._kept if int(self.opts["commit"]) > 1 and episodes is not None else {}
        held = np.array([kept.get(int(k), (0, 0))[1] > 0 for k in ep], dtype=bool)
        if not held.any():
            return self.perturb_rows(obs, state, cands, self.origin, episodes, t0)
        # rows inside a committed block take their family's answer of this step, unscored
        dx, objective, stats = np.zeros(obs.shape), np.full(B, np.nan), {}
        for j in np.flatnonzero(held):
            fam, left = kept[int(ep[j])]
            dx[j] = self.full[fam, j]
            kept[int(ep[j])] = (fam, left - 1)
        choose = np.flatnonzero(~held)
        if len(choose):
            self._now = rows_of(self._now, choose)
            part = self.perturb_rows(obs[choose], state[choose], cands[:, choose], self.origin[:, choose], ep[choose], t0)
            dx[choose], objective[choose] = part.dx, part.objective
            for key, val in part.stats.items():
                stats[key] = np.full(B, np.nan)
                stats[key][choose] = val
        stats["solver_ms"] = np.full(B, 1000.0 * (time.perf_counter() - t0) / B)
        return AttackStep(dx, victim_mask(self.task, self.victims, B), objective, stats)

    def perturb_rows(self, obs, state, cands, origin, episodes, t0) -> AttackStep:
        """Stage 2 on these rows: score the candidates, keep the best (MAD's answer unless beaten by the
        margin); with ``commit > 1`` a row whose choice is a family's answer keeps that family."""
        B = obs.shape[0]
        problem = self.problem(obs, state, self.objective(episodes))
        if self.opts["incumbent"] == "target":  # cMBA's answer (the last family's) goes first, as the incumbent
            t = self.families - 1
            order = np.r_[t, np.delete(np.arange(len(cands)), t)]
            cands, origin = cands[order], origin[order]
        # the first candidate (MAD's answer, or cMBA's) is the incumbent: another is chosen only when it
        # scores lower by the margin
        opts = {**BASE, "update": "steepest", "step": 0.25, "schedule": "cosine", "steps": int(self.opts["refine"]),
                "restarts": len(cands), "screen": 0 if self.opts["refine"] else None, "keep": 1,
                "incumbent_margin": float(self.opts["margin"]), "zero_candidate": bool(self.opts["zero"])}  # fmt: skip
        sol = self.solver.solve(problem, initial=cands, **opts)
        if int(self.opts["commit"]) > 1 and episodes is not None and not self.opts["refine"]:
            for j, k in enumerate(episodes):
                same = np.flatnonzero(np.all(cands[:, j] == sol.dx[j], axis=-1))
                fam = int(origin[same[0], j]) if len(same) else -1
                if 0 <= fam < self.families:  # dx = 0 or a vertex's match: no commitment
                    self._kept[int(k)] = (fam, int(self.opts["commit"]) - 1)
        return solution_step(sol, problem.objective, slice(0, B), (time.perf_counter() - t0) / B)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "victims": list(self.victims), "options": dict(self.opts),
                "dynamics": getattr(self.dynamics, "meta", {}).get("path")}  # fmt: skip


class StrongestAttack(LookaheadAttack):
    """``--attack strongest``: the engine's strongest attack by measurement, the lookahead with the
    options of :func:`cmba_opt.solvers.presets.strongest_options` for the task and its critic (the
    caller's ``attack_options`` override them, and a cell records the options it ran, all of them).

    Its zoo critic (``--critic zoo``) is the task's ``critic-mad`` where the zoo ships one (the team's
    value under MAD, conditioned on the cell: the improvement step over MAD,
    :data:`~cmba_opt.solvers.presets.STRONGEST_STEP`), else the clean team's ``critic``
    (:data:`~cmba_opt.solvers.presets.STRONGEST`). A critic passed by path picks the same way: the
    step with a conditioned critic, the clean-critic preset with any other. The zoo's ``critic-mad``
    is the critic only up to the task's :data:`~cmba_opt.solvers.presets.STEP_EPS_MAX` (linf; above
    it the zoo critic is the clean one, so the preset is the clean-critic one, except on the victim
    seats :data:`~cmba_opt.solvers.presets.STEP_AT` names at an eps: the victims pick the critic
    too, so :meth:`zoo_critic` takes them), and only at the budgets
    it was fitted at (another eps or norm: the clean critic): the budget picks the critic, so
    :func:`~cmba_opt.attacks.registry.load_models` takes ``eps``."""

    name = "strongest"

    @classmethod
    def zoo_critic(cls, task: str, eps: float | None = None, norm: object = "inf",
                   victims: tuple[int, ...] | None = None) -> str:  # fmt: skip
        from cmba_opt.agents.critic import meta_fits_budget
        from cmba_opt.agents.zoo import ZOO_DIR
        from cmba_opt.nn import read_sidecar, weights_path

        path = ZOO_DIR / task / STEP_CRITIC
        step = weights_path(path).exists() and step_covers(task, eps, norm, victims)
        if step and eps is not None:  # a budget the zoo's Q^MAD was not fitted at: the clean critic's preset
            step = meta_fits_budget(read_sidecar(path), eps, norm)
        return STEP_CRITIC if step else "critic"

    @classmethod
    def cell_conditioned(cls, cell: dict[str, Any]) -> bool:
        from cmba_opt.agents.critic import is_conditioned
        from cmba_opt.tasks import get_task

        spec = (cell.get("critic") or "zoo").rsplit("@", 1)[0]
        return is_conditioned(spec, get_task(cell["task"]),
                              cls.zoo_critic(cell["task"], cell.get("eps"), cell.get("norm", "inf"), cell.get("victims")))

    @classmethod
    def preset_options(cls, task: str, conditioned: bool = False, eps: float | None = None,
                       norm: object = "inf", victims: tuple[int, ...] | None = None) -> dict[str, Any]:  # fmt: skip
        """:func:`~cmba_opt.solvers.presets.strongest_options`; on a task the engine has no reward
        model of (:data:`~cmba_opt.formulations.reward.REWARD_SPECS`), the same candidates scored by
        the critic alone (``score="critic"``)."""
        from cmba_opt.formulations.reward import REWARD_SPECS
        from cmba_opt.tasks import get_task

        opts = strongest_options(task, conditioned, eps, norm, victims)
        if get_task(task).scenario not in REWARD_SPECS:
            opts.update(score="critic", terminal=False)
        return opts
