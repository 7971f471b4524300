"""The ``cmba`` command.

Every error a user can cause is printed as one line ``cmba: error: ...`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from cmba_opt.errors import CmbaError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2
        raise CmbaError(f"{self.prog.split()[-1]}: {message}")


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
            }
        )
    if args.json:
        print(json.dumps([get_task(n, agent_obsk=args.obsk).describe() for n in names]))
        return 0
    cols = [("task", "task", "s"), ("agents", "agents", "d"), ("obs", "obs dims", "s"), ("act", "act dims", "s")]
    _print_table(rows, [*cols, ("state", "state", "d"), ("target", "target (Appendix A)", "s")])
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.evaluation import evaluate
    from cmba_opt.formulations import check_eps, parse_norm
    from cmba_opt.tasks import get_task

    task = get_task(args.task, agent_obsk=args.obsk)
    eps = check_eps(args.eps)
    norm = parse_norm(args.norm)
    victims = task.check_victims(_victims(args.victims))
    team = load_agents(args.agents, task, seed=args.seed)
    attack = make_attack(args.attack, task, eps=eps, norm=norm, victims=victims, budget=args.budget)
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
    summary = {"agents": args.agents, **res.summary()}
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
    from cmba_opt.agents.maddpg import train
    from cmba_opt.tasks import get_task

    task = get_task(args.task, agent_obsk=args.obsk)
    path = train(
        task,
        steps=args.steps,
        seed=args.seed,
        out=Path(args.out),
        resume=args.resume,
        progress=not args.no_progress,
        time_limit_s=args.time_limit,
    )
    print(f"final team: {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cmba", description="Model-based adversarial attacks on cooperative multi-agent MuJoCo agents.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("tasks", help="list tasks with agents, observation/action sizes and target")
    t.add_argument("task", nargs="*", help="task names (default: the four paper tasks)")
    t.add_argument("--obsk", type=int, default=1, help="agent_obsk: observed neighbour depth (default 1)")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_tasks)

    e = sub.add_parser("evaluate", help="run episodes under an attack and report returns and budget use")
    e.add_argument("--task", required=True)
    e.add_argument("--agents", default="zoo", help="random | zoo | PATH of a team checkpoint (default zoo)")
    e.add_argument("--attack", default="none", help="none | uniform | gaussian | uniform-proj | gaussian-proj")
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
    e.set_defaults(func=cmd_evaluate)

    b = sub.add_parser("bounds", help="derive a task's observation box from rollouts")
    b.add_argument("--task", required=True)
    b.add_argument("--steps", type=int, default=20000)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--write", action="store_true", help="write cmba_opt/data/bounds/<task>.json")
    b.set_defaults(func=cmd_bounds)

    tr = sub.add_parser("train-agents", help="train c-MARL agents with MADDPG (TD3 refinements)")
    tr.add_argument("--task", required=True)
    tr.add_argument("--steps", type=int, default=1_000_000)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--out", required=True)
    tr.add_argument("--resume", action="store_true")
    tr.add_argument(
        "--time-limit", type=float, default=None, help="stop cleanly (with a checkpoint) after this many seconds"
    )
    tr.add_argument("--obsk", type=int, default=1)
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=cmd_train_agents)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except CmbaError as exc:
        print(f"cmba: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cmba: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
