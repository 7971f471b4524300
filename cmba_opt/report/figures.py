"""Return-vs-eps figures from the store: Figure 1 (attacks on agent 0) and Figure 4 (victim selection).

Each panel is one task; a line is the mean team return over a cell's episodes, the band +- one std;
eps = 0 is the clean return.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.report.tables import lookup


def _axes(n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(n, 4)
    fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 3.4), squeeze=False)
    return plt, fig, axes[0]


def _line(ax, records, task, lab, eps, name, clean):
    xs, ms, ss = [], [], []
    if clean is not None:
        xs.append(0.0), ms.append(clean["mean"]), ss.append(clean["std"])
    for e in eps:
        r = lookup(records, task, lab, e)
        if r is not None:
            xs.append(e), ms.append(r["mean"]), ss.append(r["std"])
    if len(xs) > (clean is not None):
        _band(ax, xs, ms, ss, name)


def _band(ax, xs, means, stds, name) -> None:
    """One line: the means with markers, a band of +- one std."""
    m, s = np.asarray(means), np.asarray(stds)
    ax.plot(xs, m, marker="o", label=name)
    ax.fill_between(xs, m - s, m + s, alpha=0.2)


def _finish(ax, title: str) -> None:
    ax.set_title(title)
    ax.set_xlabel("eps")
    ax.set_ylabel("team return")
    ax.legend(fontsize=8)


def _save(plt, fig, out: Path) -> Path:
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def figure1(records: list[dict[str, Any]], out: Path, tasks, eps_of: dict[str, list[float]]) -> Path:
    plt, fig, axes = _axes(len(tasks))
    for ax, task in zip(axes, tasks):
        clean = lookup(records, task, "No attack", 0.0)
        for lab, name in (("Uniform noise (agent 0)", "Uniform"), ("Gaussian noise (agent 0)", "Gaussian"),
                          ("cMBA (agent 0)", "cMBA")):  # fmt: skip
            _line(ax, records, task, lab, eps_of[task], name, clean)
        _finish(ax, f"{task}, agent 0, linf")
    return _save(plt, fig, out)


def figure11(records: list[dict[str, Any]], out: Path, eps: list[float]) -> Path:
    plt, fig, axes = _axes(1)
    ax = axes[0]
    clean = lookup(records, "Ant-4x2", "No attack", 0.0)
    for lab, name in (("Uniform noise (agent 0)", "Uniform"), ("Gaussian noise (agent 0)", "Gaussian"),
                      ("Lin et al. (2020) (agent 0)", "Lin et al. (2020)"), ("cMBA (agent 0)", "cMBA")):  # fmt: skip
        _line(ax, records, "Ant-4x2", lab, eps, name, clean)
    _finish(ax, "Ant-4x2, agent 0, linf")
    return _save(plt, fig, out)


def best_fixed(records: list[dict[str, Any]], task: str, n_agents: int, eps: float) -> dict[str, Any] | None:
    """The paper's best fixed agent: the single fixed victim with the lowest mean return at this eps."""
    got = [lookup(records, task, f"cMBA (agent {i})", eps) for i in range(n_agents)]
    got = [g for g in got if g is not None]
    return min(got, key=lambda r: r["mean"]) if got else None


def figure4(records: list[dict[str, Any]], out: Path, tasks, eps_of, n_agents: dict[str, int]) -> tuple[Path, list]:
    plt, fig, axes = _axes(len(tasks))
    rows = []
    for ax, task in zip(axes, tasks):
        bf = [(e, best_fixed(records, task, n_agents[task], e)) for e in eps_of[task]]
        bf = [(e, r) for e, r in bf if r is not None]
        if bf:
            _band(ax, [e for e, _ in bf], [r["mean"] for _, r in bf], [r["std"] for _, r in bf], "Best fixed agent")
            rows += [{"task": task, "variant": f"Best fixed agent ({r['label']})", "eps": e, "mean": r["mean"],
                      "std": r["std"], "episodes": r["episodes"]} for e, r in bf]  # fmt: skip
        for lab, name in (("Random Agent (1 agent)", "Random agent"), ("Greedy (1 agent)", "Greedy"),
                          ("Learned Victim Selection (1 agent)", "Learned victim selection")):  # fmt: skip
            _line(ax, records, task, lab, eps_of[task], name, None)
            rows += [{"task": task, "variant": name, "eps": e, "mean": r["mean"], "std": r["std"], "episodes": r["episodes"]}
                     for e in eps_of[task] if (r := lookup(records, task, lab, e)) is not None]  # fmt: skip
        _finish(ax, f"{task}, 1 victim, linf")
    return _save(plt, fig, out), rows
