"""Figure 11 of the paper (Appendix B): attacks on Ant-4x2 agent 0 under an linf budget, return vs eps.

For every attack in :data:`ATTACKS` and every ``eps`` in :data:`EPS` the shipped team
(``cmba_opt/zoo/Ant-4x2/agents``) is run by the project's evaluator with agent 0 as the victim:

- ``uniform``, ``gaussian``: the model-free baselines of :mod:`cmba_opt.attacks.noise`;
- ``adversarial-policy``: Lin et al. (2020), continuous version, with the shipped adversary
  (:mod:`cmba_opt.attacks.adversarial_policy`);
- ``cmba``: the model-based attack with the shipped dynamics model, PGD started from a signed
  point with step ``10 eps`` (``{"init": "sign", "step": 10.0}``).

The figure is the mean team return (line) +- its std over episodes (shaded) against eps, one line
per attack, with the clean return as a dashed reference; ``figure11.csv`` / ``figure11.md`` hold the
same numbers. ``quick=True`` runs :data:`QUICK_EPS`, 2 episodes of at most
:data:`QUICK_MAX_STEPS` steps (a smoke run, not a result).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

TASK = "Ant-4x2"
VICTIMS = (0,)
NORM = "inf"
EPS = (0.025, 0.05, 0.075, 0.1)
QUICK_EPS = (0.05, 0.1)
QUICK_EPISODES = 2
QUICK_MAX_STEPS = 100
ATTACKS = ("uniform", "gaussian", "adversarial-policy", "cmba")
CMBA_OPTIONS = {"init": "sign", "step": 10.0}
LABELS = {"uniform": "Uniform", "gaussian": "Gaussian", "adversarial-policy": "Lin et al. (2020)", "cmba": "cMBA"}


def _cell(task, team, attack, *, episodes: int, max_steps: int | None) -> dict[str, Any]:
    """One (attack, eps) cell: the project's evaluator, seed 0. (The one place to route through a store.)"""
    from cmba_opt.evaluation import evaluate

    res = evaluate(task, team, attack, episodes=episodes, seed=0, max_steps=max_steps)
    s = res.summary()
    return {
        "mean_return": res.mean_return,
        "std_return": res.std_return,
        "mean_length": s["mean_length"],
        "max_budget_violation": s["max_budget_violation"],
        "max_linf": s["max_linf"],
        "returns": s["returns"],
    }


def figure11(*, out_dir: Path, episodes: int = 16, quick: bool = False, store_path: Path | None = None) -> dict:
    """Run Figure 11's grid, write ``figure11.png|csv|md`` under ``out_dir`` and return the numbers.

    ``store_path`` is accepted for a results-store backed run and is not used yet (every cell is
    evaluated afresh with :func:`cmba_opt.evaluation.evaluate`, ``seed=0``).
    """
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.tasks import get_task

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    task = get_task(TASK)
    team = load_agents("zoo", task)
    dyn = load_dynamics("zoo", task)
    eps_list = tuple(QUICK_EPS if quick else EPS)
    episodes = QUICK_EPISODES if quick else int(episodes)
    max_steps = QUICK_MAX_STEPS if quick else None

    clean = _cell(task, team, None, episodes=episodes, max_steps=max_steps)
    results: dict[str, list[dict[str, Any]]] = {}
    for name in ATTACKS:
        results[name] = []
        for e in eps_list:
            kw: dict[str, Any] = {"eps": e, "norm": NORM, "victims": VICTIMS, "team": team}
            if name == "cmba":
                kw.update(dynamics=dyn, solver_options=dict(CMBA_OPTIONS))
            attack = make_attack(name, task, **kw)
            cell = _cell(task, team, attack, episodes=episodes, max_steps=max_steps)
            results[name].append({"eps": e, **cell, "config": attack.config()})

    out = {
        "task": TASK,
        "victims": list(VICTIMS),
        "norm": NORM,
        "eps": list(eps_list),
        "episodes": episodes,
        "max_steps": max_steps,
        "quick": quick,
        "store_path": None if store_path is None else str(store_path),
        "clean": clean,
        "results": results,
    }
    out["files"] = _write(out, out_dir)
    return out


def _write(out: dict[str, Any], out_dir: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    csv_path, md_path, png_path = (out_dir / f"figure11.{x}" for x in ("csv", "md", "png"))
    fields = ["attack", "eps", "mean_return", "std_return", "mean_length", "max_budget_violation", "episodes"]
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        c = out["clean"]
        w.writerow({"attack": "none", "eps": 0.0, "mean_return": f"{c['mean_return']:.2f}",
                    "std_return": f"{c['std_return']:.2f}", "mean_length": f"{c['mean_length']:.1f}",
                    "max_budget_violation": 0.0, "episodes": out["episodes"]})  # fmt: skip
        for name, rows in out["results"].items():
            for r in rows:
                w.writerow({"attack": name, "eps": r["eps"], "mean_return": f"{r['mean_return']:.2f}",
                            "std_return": f"{r['std_return']:.2f}", "mean_length": f"{r['mean_length']:.1f}",
                            "max_budget_violation": f"{r['max_budget_violation']:.3g}",
                            "episodes": out["episodes"]})  # fmt: skip

    steps = "1000" if out["max_steps"] is None else str(out["max_steps"])
    lines = [
        f"Figure 11: {out['task']}, victim agent {out['victims'][0]}, linf budget; team return mean (std) over "
        f"{out['episodes']} episodes (seed 0, at most {steps} steps){' - QUICK smoke run' if out['quick'] else ''}.",
        "",
        "| attack | " + " | ".join(f"eps = {e:g}" for e in out["eps"]) + " |",
        "| --- | " + " | ".join("---:" for _ in out["eps"]) + " |",
    ]
    for name, rows in out["results"].items():
        lines.append(
            f"| {LABELS.get(name, name)} | "
            + " | ".join(f"{r['mean_return']:.1f} ({r['std_return']:.1f})" for r in rows)
            + " |"
        )
    c = out["clean"]
    lines += ["", f"No attack: {c['mean_return']:.1f} ({c['std_return']:.1f}), mean length {c['mean_length']:.0f}."]
    adv = out["results"].get("adversarial-policy")
    if adv:
        lines.append(
            f"Adversary: `{adv[0]['config'].get('adversary')}` (sha256 {adv[0]['config'].get('adversary_sha256')})."
        )
    md_path.write_text("\n".join(lines) + "\n")

    fig, ax = plt.subplots(figsize=(6.0, 3.8), dpi=120)
    eps = np.asarray(out["eps"])
    colors = {"uniform": "tab:blue", "gaussian": "tab:orange", "adversarial-policy": "tab:green", "cmba": "tab:red"}
    for name, rows in out["results"].items():
        m = np.array([r["mean_return"] for r in rows])
        s = np.array([r["std_return"] for r in rows])
        col = colors.get(name)
        ax.plot(eps, m, "-o", ms=4, color=col, label=LABELS.get(name, name))
        ax.fill_between(eps, m - s, m + s, color=col, alpha=0.18)
    ax.axhline(c["mean_return"], color="k", ls="--", lw=1, label="no attack")
    ax.set_xlabel(r"budget $\epsilon$ ($\|\Delta s\|_\infty \leq \epsilon$)")
    ax.set_ylabel("team return")
    ax.set_title(f"{out['task']}, attacks on agent {out['victims'][0]}" + (" (quick)" if out["quick"] else ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
    (out_dir / "figure11.json").write_text(json.dumps(out, indent=1, default=str))
    return {"png": str(png_path), "csv": str(csv_path), "md": str(md_path), "json": str(out_dir / "figure11.json")}
