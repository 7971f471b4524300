"""The ``cmba`` command.

Every error a user can cause is printed as one line ``cmba: error: ...`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cmba_opt.errors import CmbaError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2 (main prints the "cmba: error:" prefix)
        words = self.prog.split()
        raise CmbaError(f"{message} (see {' '.join(['cmba', *words[1:]])} --help)")


def _victims(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip() != "")
    except ValueError:
        raise CmbaError(f"--victims {text!r} is not a comma-separated list of agent indices (e.g. 0,2)") from None


def _print_table(rows: list[dict], columns: Sequence[tuple[str, str, str]]) -> None:
    head = [c[1] for c in columns]
    cells = [[format(r.get(c[0]), c[2]) if r.get(c[0]) is not None else "-" for c in columns] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths)))


def cmd_tasks(args: argparse.Namespace) -> int:
    from cmba_opt.tasks import PAPER_TASKS, get_task

    names = args.task or list(PAPER_TASKS)
    rows = []
    for name in names:
        t = get_task(name, agent_obsk=args.obsk)
        rows.append(
            {
                "task": t.name,
                "agents": t.n_agents,
                "obs": ",".join(map(str, t.obs_dims)),
                "act": ",".join(map(str, t.act_dims)),
                "state": t.state_dim,
                "target": ", ".join(f"s[{i}]->{v:g}" for i, v in zip(t.target_indices, t.target_values)) or "(none)",
                "names": ", ".join(f"{k}={i}" for k, i in t.layout.items()) or "(none)",
            }
        )
    if args.json:
        print(json.dumps([get_task(n, agent_obsk=args.obsk).describe() for n in names]))
        return 0
    cols = [("task", "task", "s"), ("agents", "agents", "d"), ("obs", "obs dims", "s"), ("act", "act dims", "s")]
    _print_table(rows, [*cols, ("state", "state", "d"), ("target", "target (Appendix A)", "s"),
                       ("names", "named state indices (for --target)", "s")])
    return 0


def _preset_or_json(text: str | None, flag: str, example: str) -> str | dict | None:
    """A ``--solver-options`` / ``--attack-options`` value: a pgd preset name
    (:data:`cmba_opt.solvers.presets.PRESETS`) or a JSON object."""
    from cmba_opt.solvers.presets import PRESETS

    if not text:
        return None
    if text.strip() in PRESETS:
        return text.strip()
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CmbaError(f"{flag} is neither a preset ({', '.join(PRESETS)}) nor JSON ({exc.msg}); e.g. {example}") from None
    if not isinstance(value, dict):
        raise CmbaError(f"{flag} must be a preset name or a JSON object, got {text!r}")
    return value


def _solver_options(text: str | None) -> str | dict | None:
    return _preset_or_json(text, "--solver-options", 'paper or \'{"preset": "default", "restarts": 64}\'')


def _attack_settings(args: argparse.Namespace, victims: tuple[int, ...]) -> dict[str, Any]:
    """The :class:`~cmba_opt.attacks.AttackSettings` of ``cmba evaluate``'s flags."""
    from cmba_opt.formulations.sets import check_eps, parse_norm

    return {"eps": check_eps(args.eps), "norm": parse_norm(args.norm), "victims": victims, "budget": args.budget,
            "solver": args.solver, "selection": args.selection, "n_victims": args.n_victims,
            "solver_options": _solver_options(args.solver_options),
            "attack_options": _preset_or_json(args.attack_options, "--attack-options", 'mad or \'{"restarts": 16}\''),
            "target": args.target, "horizon": args.horizon, "fraction": args.fraction, "timing": args.timing}  # fmt: skip


def cmd_evaluate(args: argparse.Namespace) -> int:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import load_models, make_attack
    from cmba_opt.evaluation import evaluate
    from cmba_opt.tasks import get_task

    task = get_task(args.task, agent_obsk=args.obsk)
    victims = task.check_victims(_victims(args.victims))
    settings = _attack_settings(args, victims)
    team = load_agents(args.agents, task, seed=args.seed, device=args.device).acting(args.act)
    models = load_models(args.attack, task, team=team, dynamics=args.dynamics, critic=args.critic,
                         adversary=args.adversary, victims=victims, device=args.device,
                         eps=settings["eps"], norm=settings["norm"])  # fmt: skip
    attack = make_attack(args.attack, task, **models, **settings)
    if args.agents == "random" and not args.json:
        print("note: --agents random uses untrained actors (random weights)", file=sys.stderr)
    res = evaluate(
        task,
        team,
        attack,
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        progress=not args.no_progress,
    )
    summary = {"agents": args.agents, **team.describe(), **res.summary()}
    if "attacked" in res.solver_stats:  # the timed attack: the realised share of attacked steps
        import numpy as np

        summary["attacked_fraction"] = float(np.nanmean(res.solver_stats["attacked"]))
    if args.json:
        print(json.dumps(summary))
        return 0
    _print_table(
        [summary],
        [
            ("task", "task", "s"),
            ("attack", "attack", "s"),
            ("eps", "eps", "g"),
            ("mean_return", "mean return", ".1f"),
            ("std_return", "std", ".1f"),
            ("mean_length", "length", ".1f"),
            ("max_linf", "max linf", ".4g"),
            ("max_budget_violation", "over budget", ".3g"),
        ],
    )
    return 0


def cmd_bounds(args: argparse.Namespace) -> int:
    """Derive the observation box of a task from rollouts (random actions, plus the zoo if shipped)."""
    import numpy as np

    from cmba_opt.agents import load_agents
    from cmba_opt.tasks import collect_state_range, get_task, widen, write_bounds

    task = get_task(args.task)
    lo, hi = collect_state_range(task, steps=args.steps, seed=args.seed)
    sources = [f"random actions, {args.steps} steps, seed {args.seed}"]
    try:
        team = load_agents("zoo", task)
    except CmbaError:
        team = None
    if team is not None:
        lo2, hi2 = collect_state_range(
            task,
            steps=args.steps,
            seed=args.seed + 1,
            policy=lambda o: [team.act_numpy(np.concatenate(o, -1))[:, sl] for sl in task.act_slices],
        )
        lo, hi = np.minimum(lo, lo2), np.maximum(hi, hi2)
        sources.append(f"zoo agents, {args.steps} steps, seed {args.seed + 1}")
    wlo, whi = widen(lo, hi)
    if args.write:
        path = write_bounds(task, wlo, whi, {"sources": sources, "margin": 0.10})
        print(f"wrote {path}")
    else:
        print(json.dumps({"task": task.name, "low": wlo.tolist(), "high": whi.tolist(), "sources": sources}))
    return 0


def cmd_train_agents(args: argparse.Namespace) -> int:
    from cmba_opt.tasks import get_task
    from cmba_opt.training.maddpg import TrainConfig, plot_curve, ship, train

    task = get_task(args.task, agent_obsk=args.obsk)
    out = Path(args.out)
    if args.plot is not None:
        run = json.loads((out / "config.json").read_text())
        algo = "MATD3" if run["config"]["td3"] else "MADDPG"
        print(plot_curve(out / "curve.csv", args.plot, title=f"{task.name} ({algo}, seed {run['seed']})"))
        return 0
    if not args.ship_only:
        path = train(task, steps=args.steps, seed=args.seed, out=out, resume=args.resume,
                     config=_config_from_args(args, TrainConfig), progress=not args.no_progress,
                     time_limit_s=args.time_limit, device=args.device)  # fmt: skip
        print(f"final team: {path}")
    if args.ship or args.ship_only:
        print(json.dumps(ship(task, out), indent=1))
    return 0


def cmd_train_adversary(args: argparse.Namespace) -> int:
    from cmba_opt.tasks import get_task
    from cmba_opt.training.adversary import Budget, ship, train
    from cmba_opt.training.maddpg import TrainConfig, plot_curve

    task = get_task(args.task, agent_obsk=args.obsk)
    out = Path(args.out)
    if args.plot is not None:
        run = json.loads((out / "config.json").read_text())
        title = f"{task.name}: adversary in agent {run['agent']}'s seat (seed {run['seed']}), team return"
        print(plot_curve(out / "curve.csv", args.plot, title=title, label="evaluation, team return"))
        return 0
    budget = None if args.eps is None else Budget(args.eps, args.norm, args.realise)
    if budget is None and (args.norm != "inf" or args.realise != "action-match-5"):
        raise CmbaError("--norm and --realise set the budget-aware adversary's budget: give --eps too")
    if budget is not None and (args.ship or args.ship_only):
        raise CmbaError("--ship writes the zoo's Lin et al. adversary (no budget); a budget-aware adversary is "
                        "used from its run: --attack adversarial-policy --adversary OUT/adversary")  # fmt: skip
    if args.critic_warmup < 0:
        raise CmbaError(f"--critic-warmup must be >= 0, got {args.critic_warmup}")
    if not args.ship_only:
        path = train(task, agent=args.agent, steps=args.steps, seed=args.seed, out=out, resume=args.resume,
                     config=_config_from_args(args, TrainConfig), team=args.team, progress=not args.no_progress,
                     time_limit_s=args.time_limit, device=args.device, budget=budget, init=args.init,
                     critic_warmup=args.critic_warmup)  # fmt: skip
        print(f"best adversary: {path}")
    if args.ship or args.ship_only:
        print(json.dumps(ship(task, out), indent=1))
    return 0


def cmd_harden(args: argparse.Namespace) -> int:
    from cmba_opt.agents import load_agents
    from cmba_opt.tasks import get_task
    from cmba_opt.training.harden import HardenConfig, harden, ship
    from cmba_opt.training.maddpg import TrainConfig, plot_curve

    task = get_task(args.task, agent_obsk=args.obsk)
    out = Path(args.out)
    if args.plot is not None:
        run = json.loads((out / "config.json").read_text())
        print(plot_curve(out / "curve.csv", args.plot, title=f"{task.name}: hardened ({run['hardening']['method']}, "
                                                          f"eps {run['hardening']['eps']:g}), seed {run['seed']}"))  # fmt: skip
        return 0
    if not args.ship_only:
        hcfg = _config_from_args(args, HardenConfig)  # checked before any work
        config = _config_from_args(args, TrainConfig)
        amend = {}
        for item in args.amend:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise CmbaError(f"--amend {item!r}: give KEY=VALUE, e.g. --amend rollout_attack=mad,cmba")
            amend[key] = value
        if amend and not args.resume:
            raise CmbaError("--amend changes a run to resume: give --resume")
        team = load_agents(args.agents, task)
        path = harden(task, team, source=args.agents, hcfg=hcfg, steps=args.steps, seed=args.seed, out=out,
                      resume=args.resume, config=config, progress=not args.no_progress, time_limit_s=args.time_limit,
                      device=args.device, amend=amend)  # fmt: skip
        print(f"hardened team: {path}")
    if args.ship or args.ship_only:
        print(json.dumps(ship(task, out), indent=1))
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from cmba_opt.dynamics.data import collect
    from cmba_opt.tasks import get_task

    task = get_task(args.task)
    out = collect(task, args.policy, args.steps, args.seed, Path(args.out), action_noise=args.action_noise,
                  progress=not args.no_progress, device=args.device)  # fmt: skip
    print(f"transitions in {out}")
    return 0


def cmd_fit_critic(args: argparse.Namespace) -> int:
    from cmba_opt.agents.zoo import ZOO_DIR
    from cmba_opt.tasks import get_task
    from cmba_opt.training.critic import fit_critic

    task = get_task(args.task)
    out = Path(args.out) if args.out else ZOO_DIR / task.name / "critic"
    if args.under is None and (args.eps is not None or args.victims is not None or args.under_options is not None):
        raise CmbaError("--eps, --victims and --under-options belong to --under ATTACK: name the attack too")
    if args.under is not None and not args.out:
        raise CmbaError("--under needs --out: the zoo's critic is the clean team's value, not the attacked team's")
    try:
        eps = [0.0] if args.eps is None else [float(e) for e in args.eps.split(",")]
    except ValueError:
        raise CmbaError(f"--eps {args.eps!r} is not a comma-separated list of budgets (e.g. 0.05,0.1,0.2)") from None
    if args.victims == "each":  # every single victim: one cell per agent and eps
        sets = [(i,) for i in range(task.n_agents)]
    else:
        sets = [(0,) if args.victims is None else task.check_victims(_victims(args.victims))]
    cells = [(v, e) for v in sets for e in eps]
    options = args.under_options
    if options is not None and options.lstrip().startswith("{"):
        try:
            options = json.loads(options)
        except json.JSONDecodeError as exc:
            raise CmbaError(f"--under-options is not JSON ({exc.msg}): give a pgd preset name or a JSON object") from None
    summary = fit_critic(task, args.agents, out, episodes=args.episodes, holdout=args.holdout, steps=args.steps,
                         seed=args.seed, max_steps=args.max_steps, progress=not args.no_progress, under=args.under,
                         cells=cells, under_options=options, copies=args.cell_copies)  # fmt: skip
    print(json.dumps(summary))
    return 0


def cmd_failure_state(args: argparse.Namespace) -> int:
    from cmba_opt.agents import load_agents
    from cmba_opt.formulations.failure import failure_state, write_failure_state
    from cmba_opt.tasks import get_task
    from cmba_opt.training.critic import NOISE_EPS, collect

    task = get_task(args.task)
    if args.episodes < 1:
        raise CmbaError(f"--episodes must be >= 1, got {args.episodes}")
    data = collect(task, load_agents("zoo", task), args.episodes, args.seed, max_steps=args.max_steps)
    rec = {**failure_state(task, data), "data": {"agents": "zoo", "episodes_per_noise_level": args.episodes,
                                                "noise_eps": list(NOISE_EPS), "seed": args.seed}}  # fmt: skip
    if args.write:
        print(f"wrote {write_failure_state(task, rec)}")
    print(json.dumps({k: v for k, v in rec.items() if k not in ("state", "weights")}))
    return 0


def cmd_train_dynamics(args: argparse.Namespace) -> int:
    from cmba_opt.dynamics.data import load_transitions
    from cmba_opt.dynamics.fit import FitConfig, fit
    from cmba_opt.nn import portable_path
    from cmba_opt.tasks import get_task

    task = get_task(args.task)
    dirs = [Path(d) for d in args.data]
    data = load_transitions(dirs, task, limit=args.limit)
    cfg = FitConfig(epochs=args.epochs, batch=args.batch, test_size=args.test_size, seed=args.seed,
                    predict_delta=not args.absolute, target_weight=args.target_weight,
                    lr_decay=args.lr_decay, init=args.init, **({"lrs": tuple(args.lrs)} if args.lrs else {}))  # fmt: skip
    info = {"dirs": [portable_path(d) for d in dirs], "samples": int(len(data["s"])), "limit_per_dir": args.limit}
    model = fit(task, data, Path(args.out), cfg, resume=args.resume, progress=not args.no_progress, data_info=info,
                device=args.device)  # fmt: skip
    print(json.dumps({"task": task.name, "selected": model.meta.get("selected"), **model.meta["holdout_errors"]}))
    return 0


def cmd_dynamics_report(args: argparse.Namespace) -> int:
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.dynamics.report import prediction_errors, report_test_set
    from cmba_opt.tasks import get_task

    task = get_task(args.task)
    test = report_test_set(task, n=args.samples)
    models = {"model": args.dynamics}
    if args.ablation:
        from cmba_opt.agents.zoo import ZOO_DIR

        for stem in ("dynamics_first_epoch", "dynamics_200k_first_epoch"):
            if (ZOO_DIR / task.name / f"{stem}.json").exists():
                models[stem] = str(ZOO_DIR / task.name / stem)
    rows = {}
    for label, spec in models.items():
        m = load_dynamics(spec, task, device=args.device)
        rows[label] = {"selected": m.meta.get("selected"), "train_samples": m.meta.get("train_samples"),
                       **prediction_errors(m, test, task)}  # fmt: skip
    if args.json:
        out = {"task": task.name, **rows["model"]}
        if args.ablation:
            out["ablation"] = rows
        print(json.dumps(out))
        return 0
    table = [{"model": k, **v} for k, v in rows.items()]
    _print_table(table, [("model", "model", "s"), ("train_samples", "train n", "d"), ("mse", "mse", ".4g"),
                         ("nmse", "nmse", ".4f"), ("target_nmse", "target nmse", ".4f"),
                         ("persistence_nmse", "persist nmse", ".4f"),
                         ("persistence_target_nmse", "persist target nmse", ".4f")])  # fmt: skip
    return 0


def cmd_gap(args: argparse.Namespace) -> int:
    from cmba_opt.agents import load_agents
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.experiments.gap import GAP_OBJECTIVES, run_gap
    from cmba_opt.formulations import check_eps, parse_norm
    from cmba_opt.tasks import get_task

    task = get_task(args.task)
    eps, norm = check_eps(args.eps), parse_norm(args.norm)
    try:
        options = json.loads(args.options) if args.options else {}
    except json.JSONDecodeError as exc:
        raise CmbaError(f"--options is not JSON ({exc.msg}); e.g. '{{\"pgd\": {{\"steps\": 30}}}}'") from None
    if args.objective not in GAP_OBJECTIVES:
        raise CmbaError(f"--objective {args.objective!r} is not one of {', '.join(GAP_OBJECTIVES)}")
    team = load_agents(args.agents, task, device=args.device)
    dyn = load_dynamics(args.dynamics, task, device=args.device) if args.objective == "target" else None
    critic = adversary = None
    if args.objective == "value":
        from cmba_opt.agents.critic import check_critic_team, load_critic

        critic = load_critic(args.critic, task)
        check_critic_team(critic, team)
        if critic.cells is not None:
            raise CmbaError(f"--critic {args.critic} is conditioned on attack cells; the gap's value objective takes a "
                            "critic of (s, a) alone (the zoo's, or one fitted on one cell)")  # fmt: skip
    if args.objective == "action-match":
        from cmba_opt.agents.adversary import load_adversary
        from cmba_opt.experiments.gap import parse_victims

        kind, victims = parse_victims(args.victims, task)
        if kind != "fixed" or len(victims) != 1:
            raise CmbaError(f"--objective action-match takes one fixed victim, the adversary's seat (e.g. --victims 0), "
                            f"not {args.victims!r}")  # fmt: skip
        adversary = load_adversary(args.adversary, task, agent=victims[0])
    backends = args.backends.split(",") if args.backends else None
    out = run_gap(task, team, dyn, states=args.states, eps=eps, norm=norm, victims=args.victims, seed=args.seed,
                  backends=backends, options=options, reference=not args.no_reference,
                  certify=_certify_options(args), objective=args.objective, critic=critic,
                  adversary=adversary)  # fmt: skip
    if args.json:
        print(json.dumps(out, default=_plain))
        return 0
    print(f"{task.name}: {out['states']} states, {out['problem']} problem, objective {out['objective']['objective']}, "
          f"victims {out['victims']}, norm {out['norm']}, eps {out['eps']:g}"
          + (f"; median best decrease {100 * out['median_relative_decrease']:.3g}% of the clean objective"
             if out["objective"]["objective"] == "target" else ""))  # the others' clean value may be 0
    # a pgd entry names the preset it ran where the name does not say it (pgd: the task's default)
    rows = [{"backend": f"{k} ({v['preset']})" if v.get("preset") and k != f"pgd:{v['preset']}" else k, **v}
            for k, v in out["backends"].items()]  # fmt: skip
    if "learned" in out:
        rows.append({"backend": "pgd (learned, Alg. 3)", **out["learned"]})
    if "reference" in out:
        ref = out["reference"]
        rows.append({"backend": "reference", **ref})
        print(f"reference: pgd preset reference, {ref['starts']} starts ({ref['starts_from_backends']} from the "
              f"backends' answers) x {ref['steps']} steps, {ref['gradient_steps_per_row']:.0f} gradient steps per row")
    print(f"rows where some method decreased the objective: {out['rows_with_decrease']} of {out['states']}")
    _print_table(rows, [("backend", "backend", "s"), ("share_of_reference", "share of reference", ".3f"),
                        ("share_median", "median row share", ".3f"), ("share_p10", "p10 row share", ".3f"),
                        ("rows_without_decrease", "rows w/o decrease", "d"), ("median_gap", "median gap", ".4f"),
                        ("max_gap", "max gap", ".4f"), ("ms_per_row", "ms/row", ".1f")])  # fmt: skip
    if "set_agreement" in out:
        print("victim-set agreement: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in out["set_agreement"].items()))
    _print_certificate(out)
    if "exact" in out:
        for r in out["exact"]["first_rows"]:
            print(f"exact (MIQP on the linearisation): set {r['set']}, certified linearised optimum "
                  f"{r['linearized_optimum']:.6g}, relaxation bound {r['lower_bound']:.6g}, true objective "
                  f"{r['true_objective']:.6g} (clean {r['f0']:.6g})")
    return 0


def _print_certificate(out: dict) -> None:
    """``cmba gap --certify``'s lines: the certified bounds and, for problem (5), the victim sets."""
    if "certificate" in out:
        c = out["certificate"]
        print(f"certified lower bounds ({', '.join(f'{k} {v}' for k, v in c['bound_methods'].items())} rows): "
              f"median certified gap {c['median_certified_gap']:.4g}, within 1% {100 * c['share_within_1pct']:.0f}%, "
              f"within 10% {100 * c['share_within_10pct']:.0f}% of rows, {c['ms_per_row']:.0f} ms per row; "
              f"bound above a found objective: {c['valid']['violations']} of {c['valid']['points_checked']}")
        if "best_set_certified" in c:
            print(f"victim set certified optimal in {100 * c['best_set_certified']:.0f}% of rows; greedy's set is "
                  f"the best in {100 * c['greedy_set_is_best']:.0f}%, certified optimal in "
                  f"{100 * c['greedy_set_certified_optimal']:.0f}%")
            for r, row in enumerate(c["first_rows"]):
                hi = row["intervals"][",".join(map(str, row["best_set"]))][1]
                lo = min(v[0] for v in row["intervals"].values())
                print(f"  row {r}: best set {row['best_set']}, optimum of problem (5) in [{lo:.6g}, {hi:.6g}]"
                      f"{' (certified optimal set)' if row['certified'] else ' (not certified: another set may do better)'}; "
                      f"greedy chose {row['greedy_set']}")


def _plain(value):
    """numpy scalars and arrays as JSON numbers and lists (for ``--json`` output)."""
    import numpy as np

    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _certify_options(args: argparse.Namespace) -> dict | None:
    if not args.certify:
        return None
    if args.certify_time <= 0:
        raise CmbaError(f"--certify-time must be > 0 seconds, got {args.certify_time:g}")
    methods = tuple(m.strip() for m in args.certify_methods.split(",") if m.strip())
    from cmba_opt.certify.certify import METHODS

    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise CmbaError(f"--certify-methods {args.certify_methods!r}: choose from {', '.join(METHODS)}")
    return {"methods": methods, "time_limit": args.certify_time, "milp_time_limit": args.certify_milp_time}


def cmd_reproduce(args: argparse.Namespace) -> int:
    from cmba_opt.report import reproduce

    tasks = tuple(t.strip() for t in args.tasks.split(",")) if args.tasks else None
    summary = reproduce(args.name, episodes=args.episodes, quick=args.quick, out_dir=args.out, db=args.db,
                        workers=args.workers, progress=not args.no_progress, tasks=tasks,
                        batch_rows=args.batch_rows, run=not args.report_only, horizon=args.horizon,
                        preset=args.solver_options, device=args.device)  # fmt: skip
    keep = {k: v for k, v in summary.items() if k not in ("rows", "results")}
    print(json.dumps(keep, default=str))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from cmba_opt.report.robustness import robustness_report
    from cmba_opt.tasks import get_task

    try:
        eps = [float(e) for e in args.eps.split(",") if e.strip()]
    except ValueError:
        raise CmbaError(f"--eps {args.eps!r} is not a comma-separated list of numbers (e.g. 0.05,0.1)") from None
    if not eps or args.episodes < 1:
        raise CmbaError("cmba report needs at least one eps and --episodes >= 1")
    if args.critic_steps < 1:
        raise CmbaError(f"--critic-steps must be >= 1, got {args.critic_steps}")
    if args.bound_states < 1:
        raise CmbaError(f"--bound-states must be >= 1, got {args.bound_states}")
    if args.batch_rows is not None and args.batch_rows < 1:
        raise CmbaError(f"--batch-rows must be >= 1, got {args.batch_rows}")
    path = robustness_report(get_task(args.task), agents=args.agents, dynamics=args.dynamics, eps=eps,
                             episodes=args.episodes, max_steps=args.max_steps, preset=args.solver_options,
                             out=args.out, store_path=args.db, workers=args.workers, train_steps=args.train_steps,
                             collect_steps=args.collect_steps, epochs=args.epochs, target=args.target,
                             critic=args.critic, critic_steps=args.critic_steps, baseline=args.baseline,
                             bound_states=args.bound_states, batch_rows=args.batch_rows,
                             run=not args.report_only, progress=not args.no_progress, device=args.device)  # fmt: skip
    print(f"report: {path}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from cmba_opt.experiments.store import ResultStore
    from cmba_opt.experiments.sweep import load_spec, run_sweep

    spec = load_spec(args.spec)
    if args.device != "cpu" or "device" not in spec.get("sweep", {}):
        spec.setdefault("sweep", {})["device"] = args.device
    store = ResultStore(args.db)
    try:
        counts = run_sweep(spec, store, executor=args.executor, workers=args.workers, progress=not args.no_progress,
                           batch_rows=args.batch_rows)  # fmt: skip
        print(json.dumps({"db": str(args.db), **counts, "episodes_in_store": store.count()}))
        if args.csv:
            store.export_csv(args.csv)
        if counts["failed"]:
            raise CmbaError(f"{counts['failed']} cell(s) failed, each listed above with its reason; the "
                            f"{counts['run'] + counts['skipped']} others are in {args.db}: fix the cause and run "
                            "the sweep again (it computes only the missing cells)")  # fmt: skip
    finally:
        store.close()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from cmba_opt.experiments.store import ResultStore

    if not Path(args.db).exists():
        raise CmbaError(f"results store {args.db} does not exist")
    store = ResultStore(args.db)
    try:
        print(f"wrote {store.export_csv(args.csv)} ({store.count()} episodes)")
    finally:
        store.close()
    return 0


def _device_parent() -> argparse.ArgumentParser:
    """``--device``, on every command that runs torch."""
    d = argparse.ArgumentParser(add_help=False)
    d.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:N or mps")
    return d


def _add_tasks(sub, device: argparse.ArgumentParser) -> None:
    t = sub.add_parser("tasks", help="list tasks with agents, observation/action sizes and target")
    t.add_argument("task", nargs="*", help="task names (default: the four paper tasks)")
    t.add_argument("--obsk", type=int, default=1, help="agent_obsk: observed neighbour depth (default 1)")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_tasks)


def _add_evaluate(sub, device: argparse.ArgumentParser) -> None:
    from cmba_opt.attacks.registry import ATTACKS

    e = sub.add_parser("evaluate", parents=[device], help="run episodes under an attack and report returns and budget use")
    e.add_argument("--task", required=True)
    e.add_argument("--agents", default="zoo", help="random | zoo | PATH of a team checkpoint | DIR of TorchScript "
                   "agent_{i}.pt | PATTERN with {i} | package.module:function | torchrl:PATH | skrl:PATH (default zoo)")
    e.add_argument("--act", default="mean", choices=("mean", "sample"),
                   help="how a stochastic team acts: by its mean action (default) or by seeded samples")
    e.add_argument("--attack", default="none", help=" | ".join(ATTACKS))
    e.add_argument("--solver", default="pgd", help="cmba solver backend: pgd | casadi | miqp (default pgd)")
    e.add_argument("--selection", default="fixed", help="cmba victim selection: fixed | random | greedy | learned | exact")
    e.add_argument("--n-victims", type=int, default=None, help="victims per step for random/greedy/learned/exact")
    e.add_argument("--dynamics", default="zoo", help="cmba dynamics model: zoo | PATH (default zoo)")
    e.add_argument("--solver-options", default=None,
                   help='a pgd preset (paper, default, default-l1, default-action, default-drawn, reference; default means '
                        'default-l1 under l1 and default-target on Ant-4x2) or options as JSON, e.g. {"preset": "paper", "steps": 50}')
    e.add_argument("--eps", type=float, default=0.1, help="budget eps >= 0 (default 0.1)")
    e.add_argument("--norm", default="inf", help="budget norm: inf, 1 or 2 (default inf)")
    e.add_argument(
        "--budget", default="shared", choices=("shared", "per_agent"), help="one budget for all victims or one each"
    )
    e.add_argument("--victims", default="0", help="comma-separated victim agent indices (default 0)")
    e.add_argument("--episodes", type=int, default=16)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's 1000)")
    e.add_argument("--obsk", type=int, default=1)
    e.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    e.add_argument("--no-progress", action="store_true")
    e.add_argument("--attack-options", default=None,
                   help="mad, critic, adversarial-policy: their search, a pgd preset (mad, critic, action-match, "
                        'reference, ...) or overrides of the family\'s preset as JSON, e.g. {"restarts": 16}')
    e.add_argument("--target", default=None,
                   help="cmba target state (default paper): paper (Appendix A), data (cMBA-D's failure state) or KEY=VALUE pairs, KEY a state index or a name "
                        "of `cmba tasks`, e.g. 8=0 or torso_angle=3.14")
    e.add_argument("--horizon", type=int, default=1,
                   help="cmba: predicted steps the target distance is summed over (default 1, the paper's; pgd or casadi; "
                        "T > 1 warm-starts each step from the previous answer)")
    e.add_argument("--adversary", default="zoo", help="adversarial-policy attack: zoo | PATH of an adversary")
    e.add_argument("--critic", default="zoo", help="critic attack: zoo | PATH of a critic made by `cmba fit-critic`")
    e.add_argument("--fraction", type=float, default=None,
                   help="cmba, mad, critic, adversarial-policy: attack only this fraction of each episode's steps, "
                        "chosen online by the predicted decrease of the attack's objective (the timed attack; default: "
                        "every step)")
    e.add_argument("--timing", default="decrease", choices=("decrease", "random"),
                   help="with --fraction: choose the steps by the predicted decrease, or at random (the baseline)")
    e.set_defaults(func=cmd_evaluate)


def _add_bounds(sub, device: argparse.ArgumentParser) -> None:
    b = sub.add_parser("bounds", help="derive a task's observation box from rollouts")
    b.add_argument("--task", required=True)
    b.add_argument("--steps", type=int, default=20000)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--write", action="store_true", help="write cmba_opt/data/bounds/<task>.json")
    b.set_defaults(func=cmd_bounds)


def _add_config_flags(parser: argparse.ArgumentParser, config: type, defaults: object | None = None) -> None:
    """One ``--<field>`` flag per field of the dataclass ``config``, with its default (``defaults``'
    value where an instance is given; the one place a trainer's hyper-parameters become flags)."""
    import dataclasses

    group = parser.add_argument_group(f"{config.__name__} (training hyper-parameters)")
    for f in dataclasses.fields(config):
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        flag = "--" + f.name.replace("_", "-")
        text = f.metadata.get("help")  # a field's own help text, where its dataclass gives one
        text = None if text is None else f"{text} (default {default!r})".replace("%", "%%")
        if isinstance(default, bool):
            group.add_argument(flag, type=_boolean, default=default, metavar="{true,false}", help=text)
        elif isinstance(default, tuple):
            group.add_argument(flag, type=int, nargs="+", default=list(default), help=text)
        else:
            group.add_argument(flag, type=type(default), default=default, help=text)


def _boolean(text: str) -> bool:
    if text.lower() in ("1", "true", "yes"):
        return True
    if text.lower() in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not true or false")


def _config_from_args(args: argparse.Namespace, config: type):
    import dataclasses

    return config.from_dict({f.name: getattr(args, f.name) for f in dataclasses.fields(config)})


def _add_train_flags(tr: argparse.ArgumentParser, what: str, defaults: object | None = None) -> None:
    """The flags ``train-agents``, ``train-adversary`` and ``harden`` share: the run, and :class:`TrainConfig`'s
    (with ``defaults``' values where given)."""
    from cmba_opt.training.maddpg import TrainConfig

    tr.add_argument("--task", required=True)
    tr.add_argument("--steps", type=int, default=1_000_000)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--out", required=True)
    tr.add_argument("--resume", action="store_true")
    tr.add_argument("--time-limit", type=float, default=None, help="stop cleanly (checkpoint) after this many seconds")
    tr.add_argument("--ship", action="store_true", help=f"after training, copy the best {what} into the zoo")
    tr.add_argument("--ship-only", action="store_true", help=f"don't train: ship the best {what} of --out")
    tr.add_argument("--plot", type=Path, default=None, help="don't train: plot --out/curve.csv to this PNG")
    tr.add_argument("--obsk", type=int, default=1)
    tr.add_argument("--no-progress", action="store_true")
    _add_config_flags(tr, TrainConfig, defaults)


def _add_train_agents(sub, device: argparse.ArgumentParser) -> None:
    tr = sub.add_parser("train-agents", parents=[device], help="train c-MARL agents with MADDPG (TD3 refinements)")
    _add_train_flags(tr, "team")
    tr.set_defaults(func=cmd_train_agents)


def _add_train_adversary(sub, device: argparse.ArgumentParser) -> None:
    ta = sub.add_parser("train-adversary", parents=[device], help="train an adversarial policy for one agent's seat (Lin et al. 2020)")
    ta.add_argument("--agent", type=int, default=0, help="the seat the adversary takes (default 0)")
    ta.add_argument("--team", default="zoo", help="the frozen team: zoo | PATH (default zoo)")
    ta.add_argument("--eps", type=float, default=None,
                    help="train a budget-aware adversary: its targets realised within this budget (default: none, Lin et al.'s)")
    ta.add_argument("--norm", default="inf", help="the budget's norm (with --eps; default inf)")
    ta.add_argument("--realise", default="action-match-5", help="the pgd preset that realises its targets (with --eps)")
    ta.add_argument("--init", default=None, help="start the actor from this adversary of the same seat: zoo | PATH")
    ta.add_argument("--critic-warmup", type=int, default=5000, help="critic-only updates first (with --init; default 5000)")
    _add_train_flags(ta, "adversary")
    ta.set_defaults(func=cmd_train_adversary)


def _add_harden(sub, device: argparse.ArgumentParser) -> None:
    from cmba_opt.training.harden import HardenConfig, default_config

    h = sub.add_parser("harden", parents=[device], help="fine-tune a team against observation perturbations "
                       "(SA regulariser or adversarial training)")  # fmt: skip
    h.add_argument("--agents", default="zoo", help="the team to harden: zoo | PATH (default zoo)")
    h.add_argument("--amend", action="append", default=[], metavar="KEY=VALUE",
                   help="with --resume: change one setting of the run first (a hardening or trainer setting, e.g. "
                        "rollout_attack=mad,cmba or actor_lr=3e-4; repeatable), recorded in its config.json history; "
                        "a changed hardening setting resets the kept team's score")  # fmt: skip
    _add_train_flags(h, "hardened team", default_config())
    _add_config_flags(h, HardenConfig)
    h.set_defaults(func=cmd_harden, steps=100_000)


def _add_collect(sub, device: argparse.ArgumentParser) -> None:
    c = sub.add_parser("collect", parents=[device], help="collect transitions for the dynamics model (Algorithm 2)")
    c.add_argument("--task", required=True)
    c.add_argument("--policy", default="zoo", help="zoo | random | PATH of a team checkpoint")
    c.add_argument("--steps", type=int, required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", required=True)
    c.add_argument("--action-noise", type=float, default=0.1, help="Gaussian action noise std for a trained policy")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=cmd_collect)


def _add_fit_critic(sub, device: argparse.ArgumentParser) -> None:
    fc = sub.add_parser("fit-critic", help="fit the Q-function of the frozen team (the critic attack's critic)")
    fc.add_argument("--task", required=True)
    fc.add_argument("--agents", default="zoo", help="zoo | PATH of a team checkpoint (default zoo)")
    fc.add_argument("--episodes", type=int, default=16, help="episodes per observation-noise level (default 16)")
    fc.add_argument("--holdout", type=int, default=4, help="held-out clean episodes for the check (default 4)")
    fc.add_argument("--steps", type=int, default=100_000, help="FQE gradient steps (default 100000)")
    fc.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's)")
    fc.add_argument("--seed", type=int, default=0)
    fc.add_argument("--out", default=None, help="checkpoint stem (default: the zoo's critic of the task); the fit's "
                    "partial work stays in OUT.partial until it ends, so the same command run again resumes it")
    fc.add_argument("--under", default=None, help="fit the value of the team under this per-step attack (mad, "
                    "critic, cmba, ...): Q^A, the attacker's policy improvement over A (docs/experiments.md)")
    fc.add_argument("--eps", default=None, help="--under's linf budget; several, comma-separated, fit one critic "
                    "conditioned on the cell (victims, eps)")
    fc.add_argument("--victims", default=None, help="--under's victims, comma-separated (default 0); 'each': every "
                    "single victim, one cell each")
    fc.add_argument("--under-options", default=None, help="--under's attack options (a pgd preset name or JSON; "
                    "default: the family's)")
    fc.add_argument("--cell-copies", type=int, default=1, help="with several cells: the cells each noise transition "
                    "is bootstrapped for (default 1)")
    fc.add_argument("--no-progress", action="store_true")
    fc.set_defaults(func=cmd_fit_critic)


def _add_failure_state(sub, device: argparse.ArgumentParser) -> None:
    fs = sub.add_parser("failure-state", help="derive cMBA-D's data-driven failure state (--target data) from rollouts")
    fs.add_argument("--task", required=True)
    fs.add_argument("--episodes", type=int, default=16, help="episodes per observation-noise level (default 16)")
    fs.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's)")
    fs.add_argument("--seed", type=int, default=0)
    fs.add_argument("--write", action="store_true", help="write cmba_opt/data/failure/<task>.json")
    fs.set_defaults(func=cmd_failure_state)


def _add_train_dynamics(sub, device: argparse.ArgumentParser) -> None:
    d = sub.add_parser("train-dynamics", parents=[device], help="fit the dynamics model f_d on collected transitions")
    d.add_argument("--task", required=True)
    d.add_argument("--data", nargs="+", required=True, help="one or more directories made by `cmba collect`")
    d.add_argument("--out", required=True)
    d.add_argument("--epochs", type=int, default=5)
    d.add_argument("--batch", type=int, default=256)
    d.add_argument("--test-size", type=int, default=20_000)
    d.add_argument("--limit", type=int, default=None, help="use at most this many transitions of each directory")
    d.add_argument("--absolute", action="store_true", help="predict s' itself instead of s' - s")
    d.add_argument("--target-weight", type=float, default=1.0, help="loss weight of the target indices (default 1)")
    d.add_argument("--lr-decay", choices=("none", "cosine"), default="none", help="anneal the rate to 0 over the run")
    d.add_argument("--init", default=None, help="fine-tune this saved model (keeps its normalisation)")
    d.add_argument("--lrs", type=float, nargs="+", default=None, help="learning rates to choose from (default the grid)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--resume", action="store_true")
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=cmd_train_dynamics)


def _add_dynamics_report(sub, device: argparse.ArgumentParser) -> None:
    r = sub.add_parser("dynamics-report", parents=[device], help="test error of a dynamics model next to the persistence baseline")
    r.add_argument("--task", required=True)
    r.add_argument("--dynamics", default="zoo", help="zoo | PATH")
    r.add_argument("--samples", type=int, default=20_000, help="fresh held-out transitions (half zoo, half random)")
    r.add_argument("--ablation", action="store_true", help="also the paper's ablation models (first epoch, 200K)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_dynamics_report)


def _add_gap(sub, device: argparse.ArgumentParser) -> None:
    g = sub.add_parser("gap", parents=[device], help="optimality gaps of the solver backends on real states")
    g.add_argument("--task", required=True)
    g.add_argument("--states", type=int, default=200)
    g.add_argument("--eps", type=float, default=0.1)
    g.add_argument("--norm", default="inf")
    g.add_argument("--victims", default="0", help="agent indices (0,2) for problem (1), or choose:K for problem (5)")
    g.add_argument("--agents", default="zoo")
    g.add_argument("--dynamics", default="zoo")
    g.add_argument("--objective", default="target",
                   help="the attack family's objective: target (cMBA, problem (1)), deviation (MAD), value (the "
                        "critic attack), action-match (Lin et al.); pgd runs the family's preset")
    g.add_argument("--critic", default="zoo", help="the critic of --objective value")
    g.add_argument("--adversary", default="zoo", help="the adversary of --objective action-match")
    g.add_argument("--backends", default=None,
                   help="comma-separated; pgd takes a preset as pgd:NAME (default: pgd, pgd:paper, casadi, miqp)")
    g.add_argument("--no-reference", action="store_true", help="skip the reference solve (shares are then against the best backend)")
    g.add_argument("--options", default=None, help='per-backend options as JSON, e.g. {"pgd": {"steps": 30}}')
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--json", action="store_true")
    g.add_argument("--certify", action="store_true",
                   help="add certified lower bounds per row (interval, linear, action-space branch and bound, MILP)")
    g.add_argument("--certify-methods", default="interval,linear,split,milp")
    g.add_argument("--certify-time", type=float, default=30.0, help="seconds of branch and bound per pass")
    g.add_argument("--certify-milp-time", type=float, default=5.0, help="seconds per MILP of an action's range")
    g.set_defaults(func=cmd_gap)


def _add_sweep(sub, device: argparse.ArgumentParser) -> None:
    sw = sub.add_parser("sweep", parents=[device], help="run a TOML sweep spec into a SQLite results store (resumable)")
    sw.add_argument("spec")
    sw.add_argument("--db", default="results.sqlite")
    sw.add_argument("--executor", default="local", choices=("local", "ray"))
    sw.add_argument("--workers", type=int, default=2)
    sw.add_argument("--csv", default=None, help="also export the store to this CSV")
    sw.add_argument("--batch-rows", type=int, default=None,
                    help="episode rows batched in one job (default: the spec's batch_rows or 1024)")
    sw.add_argument("--no-progress", action="store_true")
    sw.set_defaults(func=cmd_sweep)


def _add_reproduce(sub, device: argparse.ArgumentParser) -> None:
    from cmba_opt.report.reproduce import NAMES

    rp = sub.add_parser("reproduce", parents=[device], help="run one of the paper's experiments into the store and write its report")
    rp.add_argument("name", choices=NAMES)
    rp.add_argument("--episodes", type=int, default=16)
    rp.add_argument("--quick", action="store_true", help="2 episodes of 30 steps into a store of its own (a smoke run)")
    rp.add_argument("--out", type=Path, default=None, help="report directory (default docs/results, quick: docs/results/quick)")
    rp.add_argument("--db", type=Path, default=None, help="results store (default OUT/store.sqlite)")
    rp.add_argument("--workers", type=int, default=2)
    rp.add_argument("--tasks", default=None, help="comma-separated subset of the paper tasks (grid and figures)")
    rp.add_argument("--batch-rows", type=int, default=None,
                    help="episode rows per job (default 1024; smaller jobs lose less when killed)")
    rp.add_argument("--report-only", action="store_true", help="compute nothing: report the cells the store has")
    rp.add_argument("--horizon", type=int, default=1,
                    help="linf-grid only: cMBA's target over T predicted steps (default 1, the paper's)")
    rp.add_argument("--solver-options", default="paper", choices=("paper", "default"),
                    help="the cmba attack's pgd preset: the authors' settings (paper, the default here) or the engine's default")
    rp.add_argument("--no-progress", action="store_true")
    rp.set_defaults(func=cmd_reproduce)


def _add_report(sub, device: argparse.ArgumentParser) -> None:
    rr = sub.add_parser("report", parents=[device], help="how robust is a team? attacks over an eps grid into a Markdown + PNG report")
    rr.add_argument("--task", required=True)
    rr.add_argument("--agents", default="zoo", help="zoo | PATH | DIR of TorchScript agent_{i}.pt | PATTERN with {i} | "
                    "package.module:function | torchrl:PATH | skrl:PATH")
    rr.add_argument("--dynamics", default="zoo", help="zoo (fitted here when the zoo has none) | PATH")
    rr.add_argument("--eps", default="0.05,0.1,0.2", help="linf budgets, comma-separated")
    rr.add_argument("--episodes", type=int, default=8)
    rr.add_argument("--max-steps", type=int, default=None)
    rr.add_argument("--target", default=None, help="cMBA target: paper (default where the paper has one) or KEY=VALUE")
    rr.add_argument("--solver-options", default="default", choices=("paper", "default"), help="the cmba pgd preset")
    rr.add_argument("--out", type=Path, default=Path("out/report"))
    rr.add_argument("--db", type=Path, default=None, help="results store (default OUT/store.sqlite)")
    rr.add_argument("--workers", type=int, default=2)
    rr.add_argument("--batch-rows", type=int, default=None,
                    help="episode rows per job (default 1024; 64 with 64 episodes stores each cell as it ends)")
    rr.add_argument("--train-steps", type=int, default=0,
                    help="train a team here (MATD3) for this many steps when --agents zoo has none for the task")
    rr.add_argument("--collect-steps", type=int, default=50_000, help="transitions for a dynamics model fitted here")
    rr.add_argument("--epochs", type=int, default=5, help="epochs of a dynamics model fitted here")
    rr.add_argument("--critic", default="zoo",
                    help="the critic attack's and the strongest attack's critic: zoo (the zoo team's; fitted here for "
                         "another team) | PATH of `cmba fit-critic`")  # fmt: skip
    rr.add_argument("--critic-steps", type=int, default=30_000, help="FQE steps of a critic fitted here")
    rr.add_argument("--baseline", default=None,
                    help="another team (as --agents takes it, e.g. zoo) run through the same cells on the same reset "
                         "seeds: the report compares the two (worst over the suite, recovered share, certified "
                         "deviation bounds), as for a team from `cmba harden`")  # fmt: skip
    rr.add_argument("--bound-states", type=int, default=100,
                    help="with --baseline: clean states of the baseline team the deviation bounds are taken over")
    rr.add_argument("--report-only", action="store_true",
                    help="run no cell (and fit nothing): write the report from the cells the store (--db) has")
    rr.add_argument("--no-progress", action="store_true")
    rr.set_defaults(func=cmd_report)


def _add_export(sub, device: argparse.ArgumentParser) -> None:
    ex = sub.add_parser("export", help="export a results store to CSV")
    ex.add_argument("--db", required=True)
    ex.add_argument("--csv", required=True)
    ex.set_defaults(func=cmd_export)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cmba", description="Model-based adversarial attacks on cooperative multi-agent MuJoCo agents.")
    device = _device_parent()
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: small batches, two jobs side by side)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (
        _add_tasks,
        _add_evaluate,
        _add_bounds,
        _add_train_agents,
        _add_train_adversary,
        _add_harden,
        _add_collect,
        _add_fit_critic,
        _add_failure_state,
        _add_train_dynamics,
        _add_dynamics_report,
        _add_gap,
        _add_sweep,
        _add_reproduce,
        _add_report,
        _add_export,
    ):
        add(sub, device)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.threads < 1:
            raise CmbaError(f"--threads must be >= 1, got {args.threads}")
        if getattr(args, "device", None) is not None:
            from cmba_opt.device import resolve_device

            args.device = str(resolve_device(args.device))  # an unavailable device is refused before any work
        import torch

        torch.set_num_threads(args.threads)
        return int(args.func(args) or 0)
    except CmbaError as exc:
        print(f"cmba: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cmba: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
