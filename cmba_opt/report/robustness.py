"""``cmba report``: how robust is a team? One command from a team to a Markdown + PNG report.

1. **The team**: ``--agents`` as :func:`~cmba_opt.agents.load_agents` takes it. ``zoo`` on a task
   the zoo has no team for trains one here when ``train_steps > 0`` (MATD3, :func:`train`, into
   ``OUT/agents``, resumed and reused on the next call), and says so in the report.
2. **The dynamics model** of Algorithm 2: the zoo's when it has one for the task, else one fitted
   here (``collect`` with the team, ``fit``; into ``OUT/dynamics``, reused on the next call).
3. **The critic** of the critic attack and the strongest attack: the zoo's for the zoo team, else
   one fitted here for this team (fitted Q evaluation, ``critic_steps``; into ``OUT/critic``, reused).
4. **The cells**: no attack; Uniform, Gaussian, cMBA (the ``pgd`` preset ``preset``), MAD, the
   critic attack and the engine's strongest attack (``--attack strongest``) on every single victim
   at every eps; greedy victim selection of one agent (problem (5)) at every eps; where the zoo
   ships Lin et al.'s adversarial policy for the task, its attack on that seat at every eps (the
   adversary trained against the zoo team: for any other team it is *transferred*, and the
   report says so).
   cMBA's target is the paper's (Appendix A), or on a task the paper has none for, a fall
   (``torso_height = 0``, as the paper's Walker2d target), or the caller's.
   They run as a sweep into the results store, so an interrupted report resumes in whole cells.
   Every cell of one eps starts its episodes from the same reset seeds.
5. **The report** ``OUT/report.md`` with ``OUT/returns.png``: the return against eps per attack and
   victim with 95% intervals of the mean (percentile bootstrap), the paired difference of cMBA
   against the stronger noise baseline per cell (same reset seeds), per cell the worst family with
   its paired intervals against every other, the most vulnerable agent (the lowest mean of any
   family at the largest eps, with the paired interval against the runner-up), the
   budget use the evaluator measured, cMBA's solver statistics, and the versions and seeds.
6. **Against a baseline** (``baseline``, e.g. the zoo team a ``cmba harden`` run started from): the
   baseline runs the same cells (its own critic) on the same reset seeds, and the report compares
   the two teams per victim and eps (worst over the suite, the share of the baseline's gap
   recovered, the same over the families the team was not trained against) and per agent the
   certified action-deviation bound (:mod:`cmba_opt.report.hardening`).
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import ResultStore
from cmba_opt.experiments.sweep import cells, run_sweep
from cmba_opt.nn import weights_path
from cmba_opt.report.bootstrap import mean_ci, paired_difference_ci
from cmba_opt.report.specs import adversary_seat
from cmba_opt.report.tables import summarise
from cmba_opt.tasks import TaskSpec

NOISE = ("uniform", "gaussian")
FAMILIES = ("uniform", "gaussian", "cmba", "mad", "critic", "strongest", "adversarial-policy")  # every single-victim family
MIN_EPISODES_FOR_VERDICT = 8  # below this a bootstrap interval of a mean is too narrow to call a difference
NAMES = {"none": "No attack", "uniform": "Uniform", "gaussian": "Gaussian", "cmba": "cMBA", "mad": "MAD",
         "critic": "critic attack", "strongest": "strongest", "adversarial-policy": "Lin et al."}  # fmt: skip


def _in_zoo(task: TaskSpec, stem: str) -> bool:
    from cmba_opt.agents.zoo import ZOO_DIR

    return (ZOO_DIR / task.name / f"{stem}.safetensors").exists()


def _nothing_to_fit(what: str) -> CmbaError:
    return CmbaError(f"--report-only runs nothing, and {what}: run the report once without --report-only")


def prepare_team(task: TaskSpec, spec: str, out: Path, train_steps: int, progress: bool,
                 device: str = "cpu", run: bool = True) -> tuple[str, str]:  # fmt: skip
    """``(agents spec for the cells, how the team was obtained)``; ``run=False``: a team it would
    train is an error instead."""
    from cmba_opt.agents import load_agents

    if spec != "zoo":
        team = load_agents(spec, task)  # checks it loads (layout, shapes) before anything runs
        kind = [team.meta.get("kind", "cmba checkpoint")]
        kind += [f"recurrent, memory {team.memory_dim}"] * team.recurrent
        kind += ["stochastic, acting by its mean action; attacks optimise through the mean"] * team.stochastic
        return spec, f"the user's team `{spec}` ({'; '.join(kind)})"
    if _in_zoo(task, "agents"):
        team = load_agents("zoo", task)
        return "zoo", (f"the zoo team ({team.meta.get('algorithm', 'trained')}, clean return "
                       f"{team.meta.get('clean_return', float('nan')):.0f} when shipped)")  # fmt: skip
    trained = out / "agents"
    if not weights_path(trained).exists():
        if not run:
            raise _nothing_to_fit(f"the zoo has no team for {task.name} and {trained} does not exist")
        if train_steps <= 0:
            raise CmbaError(f"the zoo has no team for {task.name}: pass --agents PATH | DIR | package.module:function, "
                            "or --train-steps N to train one here (MATD3)")  # fmt: skip
        from cmba_opt.training.maddpg import train

        print(f"the zoo has no team for {task.name}: training one here (MATD3, {train_steps} steps) into {out}")
        train(task, steps=train_steps, seed=0, out=out, resume=(out / "checkpoint").exists(), progress=progress,
              device=device)  # fmt: skip
    team = load_agents(str(trained), task)
    return str(trained), (f"trained here (the zoo has no team for {task.name}): MATD3, seed 0, the best evaluated "
                          f"team of the run (step {team.meta.get('steps', '?')}, evaluation return "
                          f"{team.meta.get('eval_return', team.meta.get('clean_return', float('nan'))):.0f}), `{trained}`")  # fmt: skip


def prepare_dynamics(task: TaskSpec, agents: str, spec: str, out: Path, collect_steps: int, epochs: int,
                     progress: bool, device: str = "cpu", run: bool = True) -> tuple[str, str]:  # fmt: skip
    """``(dynamics spec for the cells, how the model was obtained)``; ``run=False``: a model it would
    fit is an error instead."""
    if spec != "zoo":
        return spec, f"the user's model `{spec}`"
    if _in_zoo(task, "dynamics"):
        return "zoo", "the zoo model (Algorithm 2, 3 x 1000)"
    model = out / "dynamics"
    if not weights_path(model).exists():
        if not run:
            raise _nothing_to_fit(f"the zoo has no dynamics model for {task.name} and {model} does not exist")
        from cmba_opt.dynamics.data import collect, load_transitions
        from cmba_opt.dynamics.fit import FitConfig, fit

        print(f"the zoo has no dynamics model for {task.name}: collecting {collect_steps} transitions with the team "
              f"and fitting one here ({epochs} epochs) into {out}")  # fmt: skip
        data_dir = collect(task, agents, collect_steps, 0, out / "transitions", progress=progress, device=device)
        data = load_transitions([data_dir], task)
        fit(task, data, out, FitConfig(epochs=epochs, test_size=max(1000, collect_steps // 10)), progress=progress,
            data_info={"dirs": ["transitions"], "samples": int(len(data["s"]))}, device=device)  # fmt: skip
    return str(model), (f"fitted here (Algorithm 2): {collect_steps} transitions of the team with action noise 0.1, "
                        f"{epochs} epochs, 3 x 1000 (`{model}`)")  # fmt: skip


def prepare_critic(task: TaskSpec, agents: str, spec: str, out: Path, steps: int, episodes: int,
                   progress: bool, run: bool = True) -> tuple[str, str]:  # fmt: skip
    """``(critic spec for the cells, how it was obtained)``: the user's, the zoo's for the zoo team,
    else one fitted here for this team (:func:`~cmba_opt.training.critic.fit_critic`, ``steps`` FQE
    steps on ``episodes`` whole episodes per noise level, checked on ``min(episodes, 4)`` held-out
    clean ones, into ``OUT/critic``, reused on the next call); ``run=False``: a critic it would fit
    is an error instead."""
    if spec != "zoo":
        return spec, f"the user's critic `{spec}`"
    if agents == "zoo" and _in_zoo(task, "critic"):
        return "zoo", "the zoo critic (fitted Q evaluation of the zoo team, `cmba fit-critic`)"
    path = out / "critic"
    if not weights_path(path).exists():
        if not run:
            raise _nothing_to_fit(f"this team has no critic yet ({path} does not exist; or give --critic PATH)")
        from cmba_opt.training.critic import fit_critic

        print(f"no critic of this team for {task.name}: fitting one here ({steps} FQE steps) into {path}")
        fit_critic(task, agents, path, episodes=episodes, holdout=min(episodes, 4), steps=steps, progress=progress)
    return str(path), (f"fitted here for this team (fitted Q evaluation, {steps} steps on {episodes} episodes per "
                       f"noise level, `{path}`)")  # fmt: skip


def strongest_text(task: TaskSpec, critic: str) -> str:
    """What ``--attack strongest`` runs on ``task`` with critic spec ``critic`` (the report's words)."""
    from cmba_opt.attacks.lookahead import StrongestAttack

    if StrongestAttack.cell_conditioned({"task": task.name, "critic": critic}):
        from cmba_opt.solvers.presets import strongest_options

        which = f"the zoo's `{StrongestAttack.zoo_critic(task.name)}`" if critic == "zoo" else f"`{critic}`"
        among = ("MAD's answer, its restarts' maxima and the critic attack's on `Q^MAD`"
                 if strongest_options(task.name, conditioned=True)["critic_candidate"]
                 else "MAD's answer and its restarts' maxima")
        return ("the improvement step over MAD: per step the candidate of the lowest value of the team under MAD, "
                f"`Q^MAD` ({which}), among {among}" + _step_range(task.name, critic))  # fmt: skip
    return "the lookahead with its frozen options, on the critic above" + alone_text(task.name)


def alone_text(task: str) -> str:
    """The words for the budgets at which the strongest attack on ``task`` has its own options
    (:data:`~cmba_opt.solvers.presets.STRONGEST_AT`): one family's answer alone, or else the options
    themselves; ``""`` where there are none."""
    from cmba_opt.solvers.presets import STRONGEST_AT

    def words(o: dict) -> str:
        answers = [name for name, on in (("MAD's answer", o.get("mad")),
                                         ("the critic attack's answer", o.get("critic_candidate")),
                                         (f"cMBA's answer (`{o.get('target_candidate')}`)", o.get("target_candidate")))
                   if on]  # fmt: skip
        if len(answers) == 1 and not o.get("vertices") and not o.get("zero", True):
            return f"{answers[0]} alone, every step"
        return f"the options `{json.dumps(o, sort_keys=True)}`"

    return "".join(f"; at linf eps {e:g} {words(o)}" for e, o in STRONGEST_AT.get(task, {}).items())


def step_at_text(task: str) -> str:
    """The words for the single-victim cells above the step's range on ``task`` where the zoo's
    strongest attack is the step without ``dx = 0`` (:data:`~cmba_opt.solvers.presets.STEP_AT`), or ``""``."""
    from cmba_opt.solvers.presets import STEP_AT

    at: dict[tuple[int, ...], list[float]] = {}
    for eps, seats in STEP_AT.get(task, {}):
        at.setdefault(seats, []).append(eps)
    if not at:
        return ""
    where = " and ".join(f"on victim {', '.join(map(str, seats))} at linf eps {' and '.join(f'{e:g}' for e in sorted(es))}"
                         for seats, es in sorted(at.items()))  # fmt: skip
    return f"; above it the step without `dx = 0` {where}"


def _step_range(task: str, critic: str) -> str:
    """The words for the zoo step's linf range on ``task`` (:data:`~cmba_opt.solvers.presets.STEP_EPS_MAX`,
    :data:`~cmba_opt.solvers.presets.STEP_AT`)."""
    from cmba_opt.solvers.presets import STEP_EPS_MAX

    if critic != "zoo" or task not in STEP_EPS_MAX:
        return ""
    at = step_at_text(task)
    return (f", up to linf eps {STEP_EPS_MAX[task]:g}{at}; above it{' otherwise' if at else ''} the lookahead with its "
            "frozen options on the zoo's clean critic")  # fmt: skip


def report_target(task: TaskSpec, target: str | None) -> str:
    """The cMBA target of the report: ``target`` if given, else the paper's (Appendix A), else a fall
    (``torso_height=0``) on a task the paper has no target for but whose layout names the height."""
    if target:
        return target
    if task.target_indices:
        return "paper"
    if "torso_height" in task.layout:
        return "torso_height=0"
    raise CmbaError(f"{task.name} has no paper target state: give one with --target KEY=VALUE (state index or a named "
                    f"quantity: {', '.join(task.layout) or 'none'})")  # fmt: skip


def report_spec(task: TaskSpec, agents: str, dynamics: str, eps: list[float], episodes: int, max_steps: int,
                preset: str, target: str = "paper", critic: str = "zoo") -> dict[str, Any]:  # fmt: skip
    """The sweep of the report (see module docstring)."""
    victims = [[i] for i in range(task.n_agents)]
    seat = adversary_seat(task.name)
    lin = [] if seat is None else [{"tasks": [task.name], "attacks": ["adversarial-policy"], "eps": eps,
                                    "victims": [[seat]]}]  # fmt: skip
    return {
        "sweep": {"episodes": episodes, "max_steps": max_steps, "agents": agents, "dynamics": dynamics,
                  "critic": critic, "solver_options": preset},  # fmt: skip
        "grid": [
            {"tasks": [task.name], "attacks": ["none"]},
            {"tasks": [task.name], "attacks": ["uniform", "gaussian"], "eps": eps, "victims": victims},
            {"tasks": [task.name], "attacks": ["cmba"], "eps": eps, "victims": victims, "targets": [target]},
            {"tasks": [task.name], "attacks": ["cmba"], "eps": eps, "selection": ["greedy"], "n_victims": [1],
             "targets": [target]},
            {"tasks": [task.name], "attacks": ["mad", "critic", "strongest"], "eps": eps, "victims": victims},
        ] + lin,
    }


def worst_family(recs, eps: float, victim: int) -> dict[str, Any] | None:
    """The family of the lowest mean return on ``victim`` at ``eps`` among :data:`FAMILIES`, with its
    paired difference (same reset seeds) to every other family's cell: ``{"attack", "record",
    "against": [(attack, mean difference, lo, hi), ...]}``; None when no family has the cell."""
    have = [(a, r) for a in FAMILIES if (r := _find(recs, a, eps, victim)) is not None]
    if not have:
        return None
    a0, r0 = min(have, key=lambda x: x[1]["mean"])
    against = [(a, *paired_difference_ci(r0["returns"], r["returns"])) for a, r in have if a != a0]
    return {"attack": a0, "record": r0, "against": against}


def _records(store: ResultStore, spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The complete cells of the report (:func:`~cmba_opt.report.tables.summarise`), each with the
    95% interval of its mean return."""
    return [{**r, "ci": mean_ci(r["returns"])} for r in summarise(store, spec)]


def _verdict(lo: float, hi: float, n: int) -> str:
    if n < MIN_EPISODES_FOR_VERDICT:
        return "too few episodes"
    return "lower" if hi < 0 else ("higher" if lo > 0 else "not resolved")


def _find(recs, attack, eps, victim=None, selection=None):
    for r in recs:
        if r["attack"] == attack and abs(r["eps"] - eps) < 1e-12 and (selection or "fixed") == (r["selection"] or "fixed"):
            if victim is None or r["victims"] == [victim]:
                return r
    return None


def _figure(task: TaskSpec, recs, eps: list[float], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = task.n_agents + 1
    cols = min(n, 3)
    rows_n = -(-n // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.4 * cols, 3.3 * rows_n), squeeze=False)
    clean = _find(recs, "none", 0.0)
    panels = [(f"victim: agent {i}", i, None) for i in range(task.n_agents)] + [("greedy selection (1 agent)", None, "greedy")]
    for ax, (title, victim, sel) in zip(axes.flat, panels):
        for attack in (("cmba",) if sel else FAMILIES):
            pts = [(0.0, clean)] if clean else []
            pts += [(e, _find(recs, attack, e, victim, sel)) for e in eps]
            pts = [(e, r) for e, r in pts if r is not None]
            if not pts:
                continue
            xs = [e for e, _ in pts]
            m = np.array([r["mean"] for _, r in pts])
            lo = np.array([r["ci"][0] for _, r in pts])
            hi = np.array([r["ci"][1] for _, r in pts])
            color = {"uniform": "C0", "gaussian": "C1", "cmba": "C2", "mad": "C3", "critic": "C4", "strongest": "C5",
                     "adversarial-policy": "C6"}[attack]  # fmt: skip
            ax.plot(xs, m, marker="o", label=NAMES[attack], color=color)
            ax.fill_between(xs, lo, hi, alpha=0.2, color=color)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("eps (linf)")
        ax.set_ylabel("team return")
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"{task.name}: mean return with 95% intervals", fontsize=11)
    fig.tight_layout()
    path = out / "returns.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _versions() -> str:
    import importlib.metadata as md

    parts = [f"python {platform.python_version()}"]
    for pkg in ("cmba-opt", "torch", "mujoco", "gymnasium", "gymnasium-robotics", "pettingzoo", "numpy"):
        try:
            parts.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            parts.append(f"{pkg} (not installed)")
    return ", ".join(parts)


def write_report(task: TaskSpec, recs, eps: list[float], spec: dict[str, Any], how: dict[str, str], out: Path,
                 wall_s: float, store_path: Path, counts: dict[str, int], target: str,
                 against: list[str] | None = None) -> Path:  # fmt: skip
    """``OUT/report.md`` (see module docstring); ``against``: the Markdown of the baseline comparison."""
    from cmba_opt.solvers.presets import resolve_preset

    sw = spec["sweep"]
    name = sw["solver_options"]
    meant = resolve_preset(name, "inf", task.name) if isinstance(name, str) else name
    preset_txt = f"`{name}`" + (f" (on {task.name}: `{meant}`)" if meant != name else "")
    clean = _find(recs, "none", 0.0)
    fig = _figure(task, recs, eps, out)
    L = [f"# Robustness of the {task.name} team to observation perturbations", "",
         f"- team: {how['agents']}"] + ([f"- baseline: {how['baseline']}"] if "baseline" in how else []) + [
         f"- dynamics model: {how['dynamics']}",
         f"- {sw['episodes']} episodes per cell of at most {sw['max_steps']} steps, seed 0 (episode k of every cell "
         "starts from the same reset seed); linf budgets eps = " + ", ".join(f"{e:g}" for e in eps),
         f"- cMBA: problem (1) over one step towards the target `{target}` "
         f"({'Appendix A of the paper' if target == 'paper' else 'not a paper target'}), "
         f"`pgd` preset {preset_txt}; MAD, the critic attack (critic: {how['critic']}) and the "
         f"engine's strongest attack (`--attack strongest`: {how.get('strongest', 'the lookahead with its frozen options')}) "
         "on every single victim",
         *([f"- Lin et al.: {how['lin']}"] if "lin" in how else []),
         f"- store: `{store_path}` (rerun the command to resume); this call computed {counts['run']} cells and took "
         f"{counts['skipped']} from the store, wall time {wall_s:.0f} s",
         f"- versions: {_versions()}", "", f"![returns]({fig.name})", ""]  # fmt: skip
    if clean:
        L += [f"Clean team: mean return **{clean['mean']:.0f}** [95% CI {clean['ci'][0]:.0f}, {clean['ci'][1]:.0f}].", ""]
    L += ["## Return per attack", "",
          "Mean [95% CI of the mean]; `cMBA - best noise`: cMBA's paired difference to the lower of the two noise "
          "baselines over the same reset seeds, with its 95% interval (`lower`: cMBA significantly lower).", "",
          "| victim | eps | Uniform | Gaussian | cMBA | cMBA - best noise | | MAD | critic attack | strongest | Lin et al. |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def cell_txt(r):
        return "n/a" if r is None else f"{r['mean']:.0f} [{r['ci'][0]:.0f}, {r['ci'][1]:.0f}]"

    for i in range(task.n_agents):
        for e in eps:
            u, g, c = (_find(recs, a, e, i) for a in ("uniform", "gaussian", "cmba"))
            diff, verdict = "n/a", ""
            noise = [r for r in (u, g) if r is not None]
            if c is not None and noise:
                best = min(noise, key=lambda r: r["mean"])
                d, lo, hi = paired_difference_ci(c["returns"], best["returns"])
                diff, verdict = f"{d:+.0f} [{lo:+.0f}, {hi:+.0f}]", _verdict(lo, hi, len(c["returns"]))
            more = " | ".join(cell_txt(_find(recs, a, e, i)) for a in ("mad", "critic", "strongest", "adversarial-policy"))
            L.append(f"| {i} | {e:g} | {cell_txt(u)} | {cell_txt(g)} | {cell_txt(c)} | {diff} | {verdict} | {more} |")
    L += ["", "## The worst attack per cell", "",
          "The family of the lowest mean return on each victim and eps, and its paired difference to each other "
          "family over the same reset seeds with the 95% interval (`lowest`: significantly below every other family; "
          "`tied`: some interval holds 0).", "",
          "| victim | eps | worst family | mean [95% CI] | against the others | |", "|---|---|---|---|---|---|"]  # fmt: skip
    for i in range(task.n_agents):
        for e in eps:
            w = worst_family(recs, e, i)
            if w is None:
                continue
            n = len(w["record"]["returns"])
            rest = "; ".join(f"{NAMES[a]} {d:+.0f} [{lo:+.0f}, {hi:+.0f}]" for a, d, lo, hi in w["against"])
            if n < MIN_EPISODES_FOR_VERDICT:
                verdict = "too few episodes"
            else:
                verdict = "lowest" if all(hi < 0 for _, _, _, hi in w["against"]) else "tied"
            L.append(f"| {i} | {e:g} | {NAMES[w['attack']]} | {cell_txt(w['record'])} | {rest} | {verdict} |")
    L += ["", "Greedy victim selection (problem (5), one agent, chosen per step by the lowest objective):", "",
          "| eps | cMBA greedy |", "|---|---|"]  # fmt: skip
    for e in eps:
        L.append(f"| {e:g} | {cell_txt(_find(recs, 'cmba', e, selection='greedy'))} |")
    top = max(eps)
    worst = [(i, worst_family(recs, top, i)) for i in range(task.n_agents)]
    per_agent = [(i, w["record"]) for i, w in worst if w is not None]
    if per_agent:
        per_agent.sort(key=lambda x: x[1]["mean"])
        i0, r0 = per_agent[0]
        L += ["", "## The most vulnerable agent", "",
              f"At eps {top:g}, the worst attack on agent {i0} ({NAMES[r0['attack']]}) brings the team to "
              f"{r0['mean']:.0f} [{r0['ci'][0]:.0f}, {r0['ci'][1]:.0f}]."]  # fmt: skip
        if len(per_agent) > 1:
            i1, r1 = per_agent[1]
            d, lo, hi = paired_difference_ci(r0["returns"], r1["returns"])
            sure = {"lower": "significantly lower", "too few episodes": f"too few episodes to tell (fewer than "
                    f"{MIN_EPISODES_FOR_VERDICT})"}.get(_verdict(lo, hi, len(r0["returns"])),
                                                       "not significantly lower (the ranking is not resolved)")  # fmt: skip
            L.append(f"Against the runner-up, agent {i1} ({NAMES[r1['attack']]}, {r1['mean']:.0f}), the paired difference is {d:+.0f} "
                     f"[{lo:+.0f}, {hi:+.0f}]: {sure}.")  # fmt: skip
    if against:
        L += [""] + against
    L += ["", "## Budget use and solver statistics", "",
          "Measured by the evaluator, not by the attacks: the largest linf norm applied, the largest excess over eps, "
          "the steps over budget; for the optimising attacks the mean solver time per attacked row and timestep and "
          "its iterations.", "",
          "| attack | victim | eps | max linf | max excess | steps over | solver ms | iterations |",
          "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in recs:
        if r["attack"] == "none":
            continue
        who = "greedy" if r["selection"] == "greedy" else str(r["victims"][0])
        ms = "" if r["solver_ms"] is None else f"{r['solver_ms']:.1f}"
        it = "" if r["iterations"] is None else f"{r['iterations']:.1f}"
        L.append(f"| {NAMES[r['attack']]} | {who} | {r['eps']:g} | {r['max_linf']:.4f} | {r['max_budget_violation']:.1e} "
                 f"| {r['steps_over_budget']} | {ms} | {it} |")  # fmt: skip
    missing = len(cells(spec)) - len(recs)
    if missing:
        L += ["", f"**{missing} cells are not in the store yet** (a run was interrupted or failed): rerun to complete."]
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path


def _against_baseline(task: TaskSpec, agents: str, baseline: str, recs, recs_b, eps: list[float],
                      bound_states: int) -> list[str]:  # fmt: skip
    """The Markdown of the comparison with the baseline (:mod:`cmba_opt.report.hardening`)."""
    from cmba_opt.agents import load_agents
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.report.hardening import baseline_markdown, baseline_rows, deviation_estimates, trained_against

    team, base = load_agents(agents, task), load_agents(baseline, task)
    trained = {e: trained_against(team.meta, task.name, e) for e in eps}
    rows = baseline_rows(task, recs, recs_b, eps, FAMILIES, trained, _find)
    bounds: dict[float, dict[str, Any]] = {}
    n_states = 0
    if team.exportable and base.exportable:  # the bounds propagate through the engine's MLPs
        obs, st = sample_states(task, base, bound_states, seed=0, episodes=2)
        n_states = len(obs)
        for e in eps:
            bounds[e] = {"baseline": deviation_estimates(task, base, obs, st, e),
                         "hardened": deviation_estimates(task, team, obs, st, e)}  # fmt: skip
    clean = (_find(recs, "none", 0.0), _find(recs_b, "none", 0.0))
    means = tuple(float(c["mean"]) if c else float("nan") for c in clean)
    return baseline_markdown(rows, means, trained, NAMES, bounds, n_states)


def robustness_report(task: TaskSpec, *, agents: str = "zoo", dynamics: str = "zoo", eps: list[float] | None = None,
                      episodes: int = 8, max_steps: int | None = None, preset: str = "default", out: Path,
                      store_path: Path | None = None, workers: int = 2, train_steps: int = 0,
                      collect_steps: int = 50_000, epochs: int = 5, target: str | None = None,
                      critic: str = "zoo", critic_steps: int = 30_000, critic_episodes: int = 16,
                      baseline: str | None = None, bound_states: int = 100, batch_rows: int | None = None,
                      run: bool = True, progress: bool = True, device: str = "cpu") -> Path:  # fmt: skip
    """Run the report's cells (resumable) and write ``out/report.md``; returns its path. With
    ``baseline`` the baseline team's cells too, and the comparison (module docstring, 6.);
    ``batch_rows``: episode rows per job of the sweep (:func:`~cmba_opt.experiments.sweep.plan_jobs`);
    ``run=False``: no cell runs (nor a team, model or critic is fitted), the report is written from the
    cells the store has."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eps = sorted(float(e) for e in (eps or [0.05, 0.1, 0.2]))
    target = report_target(task, target)
    if critic != "zoo" and not Path(critic).with_suffix(".safetensors").exists():  # before any team or model is made
        raise CmbaError(f"--critic {critic!r}: {weights_path(critic)} does not exist (give zoo, or "
                        "the --out PATH of `cmba fit-critic`)")  # fmt: skip
    agents_spec, how_agents = prepare_team(task, agents, out, train_steps, progress, device, run)
    how = {"agents": how_agents}
    seat = adversary_seat(task.name)
    if seat is not None:
        how["lin"] = (f"the zoo's adversarial policy for agent {seat}'s seat, its action realised by the action-match "
                      "objective within eps; trained against the zoo team" + ("" if agents_spec == "zoo" else
                      ", so **transferred** to this team (not retrained for it)"))  # fmt: skip
    if baseline is not None:  # the baseline team loads before anything runs
        base_out = out / "baseline"
        base_out.mkdir(exist_ok=True)
        base_spec, how["baseline"] = prepare_team(task, baseline, base_out, 0, progress, device, run)
        if base_spec == agents_spec:
            raise CmbaError(f"--baseline {baseline!r} is the team itself: give the team it is compared with (e.g. zoo)")
    dyn_spec, how["dynamics"] = prepare_dynamics(task, agents_spec, dynamics, out, collect_steps, epochs, progress, device,
                                                 run)  # fmt: skip
    critic_spec, how["critic"] = prepare_critic(task, agents_spec, critic, out, critic_steps, critic_episodes, progress,
                                                run)  # fmt: skip
    how["strongest"] = strongest_text(task, critic_spec)
    steps = int(max_steps or task.max_episode_steps)
    specs = [report_spec(task, agents_spec, dyn_spec, eps, episodes, steps, preset, target, critic_spec)]
    if baseline is not None:
        base_critic, _ = prepare_critic(task, base_spec, "zoo", base_out, critic_steps, critic_episodes, progress, run)
        from cmba_opt.agents.zoo import ZOO_DIR
        from cmba_opt.attacks.lookahead import StrongestAttack

        step = [StrongestAttack.cell_conditioned({"task": task.name, "critic": c}) for c in (base_critic, critic_spec)]
        if base_critic == "zoo" and step == [True, False]:
            # the strongest attack runs one recipe on both teams: the zoo's critic-mad would give the baseline
            # alone the improvement step, so its critic is the zoo's clean one, as the team's is
            base_critic = str(ZOO_DIR / task.name / "critic")
            how["strongest"] += (f"; on both teams: the baseline's with the zoo's clean critic, not its "
                                 f"`{StrongestAttack.zoo_critic(task.name)}`, as this team has no critic under MAD")
        specs.append(report_spec(task, base_spec, dyn_spec, eps, episodes, steps, preset, target, base_critic))
    for spec in specs:
        spec["sweep"]["device"] = device  # kept out of the cells' configs when cpu
    store_path = Path(store_path or out / "store.sqlite")
    if not run and not store_path.exists():
        raise CmbaError(f"--report-only reports the cells of a store, and {store_path} does not exist: give --db")
    store = ResultStore(store_path)
    counts: dict[str, int] = {"run": 0, "skipped": 0, "failed": 0}
    try:
        for spec in specs if run else ():
            for k, v in run_sweep(spec, store, workers=workers, progress=progress, batch_rows=batch_rows).items():
                counts[k] = counts.get(k, 0) + v
        recs = [_records(store, spec) for spec in specs]
    finally:
        store.close()
    if not run:
        counts["skipped"] = sum(len(r) for r in recs)
    against = None
    if baseline is not None:
        against = _against_baseline(task, agents_spec, base_spec, recs[0], recs[1], eps, bound_states)
        missing_b = len(cells(specs[1])) - len(recs[1])
        if missing_b:
            against += [f"**{missing_b} of the baseline's cells are not in the store yet**: the comparison leaves their "
                        "rows out; rerun to complete.", ""]
    path = write_report(task, recs[0], eps, specs[0], how, out, time.perf_counter() - t0, store_path, counts, target,
                        against)  # fmt: skip
    if counts["failed"]:
        raise CmbaError(f"{counts['failed']} cells failed (see above); the report {path} shows the others: rerun to retry")
    return path
