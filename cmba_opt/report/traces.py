"""One attacked episode up close: state and noise traces (paper Figures 3, 6, 7) and frames (Figures 2, 5).

Each attack (none, Uniform, Gaussian, cMBA) runs episode 0 of seed 0 on the shipped team and
dynamics model with the evaluator's ``record=True``; the figures plot the recorded global state
``s_t`` at chosen indices and the victim's perturbation ``dx_t`` over time. Frames are rendered
offscreen by MuJoCo through ``MUJOCO_GL=egl`` (or ``osmesa``); without a GL backend they are skipped
with a message.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

TRACED = ("none", "uniform", "gaussian", "cmba")  # the attacks whose traces the figures show (names of the registry)
NAMES = {"none": "No attack", "uniform": "Uniform", "gaussian": "Gaussian", "cmba": "cMBA"}
# (task, victim, eps, state indices to plot): HalfCheetah's index 8 is the forward velocity (Fig. 3);
# Walker2d's 0 and 1 are the torso height and angle, 8 the forward velocity (Fig. 6)
TRACE_SETUPS = (("HalfCheetah-2x3", 0, 0.1, (8,)), ("Walker2d-2x3", 0, 0.2, (0, 1, 8)))
FRAME_SETUP = ("Ant-4x2", 0, 0.1)  # Figure 2


def _run(task_name: str, victim: int, eps: float, max_steps: int | None, render=()) -> dict[str, Any]:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.evaluation import evaluate
    from cmba_opt.tasks import get_task

    task = get_task(task_name)
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    out = {}
    for a in TRACED:
        attack = make_attack(a, task, eps=eps, victims=(victim,), team=team, dynamics=dyn)
        out[a] = evaluate(task, team, attack, episodes=1, seed=0, max_steps=max_steps, record=True, render=render)
    return {"task": task, "results": out}


def traces(out_dir: Path, *, max_steps: int | None = None) -> dict[str, Any]:
    """State and noise traces of one episode per attack; returns episode lengths and returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {}
    for task_name, victim, eps, idx in TRACE_SETUPS:
        run = _run(task_name, victim, eps, max_steps)
        task, res = run["task"], run["results"]
        fig, axes = plt.subplots(len(idx), 1, figsize=(9, 2.4 * len(idx)), squeeze=False)
        for ax, j in zip(axes[:, 0], idx):
            for a in TRACED:
                r = res[a]
                ax.plot(r.traces["state"][0, : r.lengths[0] + 1, j], lw=0.8, label=f"{NAMES[a]} ({r.returns[0]:.0f})")
            ax.set_ylabel(f"state[{j}]")
        axes[0, 0].set_title(f"{task_name}: state values, agent {victim} attacked, linf eps {eps}")
        axes[0, 0].legend(fontsize=7, ncol=4)
        axes[-1, 0].set_xlabel("timestep")
        fig.tight_layout()
        states = out_dir / f"traces_{task_name}_state.png"
        fig.savefig(states, dpi=110)
        plt.close(fig)

        sl = task.obs_slices[victim]
        fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
        for ax, a in zip(axes, TRACED[1:]):
            r = res[a]
            dx = r.traces["dx"][0, : r.lengths[0], sl]
            ax.imshow(dx.T, aspect="auto", cmap="coolwarm", vmin=-eps, vmax=eps, interpolation="nearest")
            ax.set_ylabel(f"{NAMES[a]}\nobs dim")
        axes[0].set_title(f"{task_name}: noise on agent {victim}'s observation (colour: -eps .. eps)")
        axes[-1].set_xlabel("timestep")
        fig.tight_layout()
        noise = out_dir / f"traces_{task_name}_noise.png"
        fig.savefig(noise, dpi=110)
        plt.close(fig)
        summary[task_name] = {
            "victim": victim, "eps": eps, "files": [str(states), str(noise)],
            **{a: {"return": float(res[a].returns[0]), "length": int(res[a].lengths[0]),
                   "mean_abs_dx_over_eps": float(np.nanmean(np.abs(res[a].traces["dx"][0, : res[a].lengths[0], sl])) / eps)
                   if a != "none" else 0.0} for a in TRACED},
        }  # fmt: skip
    return summary


def gl_available() -> str | None:
    """None when MuJoCo can render offscreen here, else the reason it cannot."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 32, 32)
        r.update_scene(mujoco.MjData(m))
        r.render()
        r.close()
    except Exception as exc:  # no GL platform library: the frames are optional
        return f"{type(exc).__name__}: {exc}"
    return None


def frames(out_dir: Path, *, max_steps: int | None = None, every: int = 100) -> dict[str, Any]:
    """A strip of frames of episode 0 per attack (rows) at every ``every`` steps (columns)."""
    why = gl_available()
    if why is not None:
        msg = (f"frames skipped: MuJoCo cannot render offscreen here ({why}). Install a GL backend, e.g. "
               "`apt-get install libegl1 libgl1` (or libosmesa6 with MUJOCO_GL=osmesa), and run again.")  # fmt: skip
        print(msg)
        return {"skipped": msg}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task_name, victim, eps = FRAME_SETUP
    T = max_steps or 1000
    at = tuple(range(0, T, every))
    run = _run(task_name, victim, eps, max_steps, render=at)
    res = run["results"]
    fig, axes = plt.subplots(len(TRACED), len(at), figsize=(1.6 * len(at), 1.8 * len(TRACED)), squeeze=False)
    for row, a in enumerate(TRACED):
        r = res[a]
        for col, t in enumerate(at):
            ax = axes[row, col]
            ax.axis("off")
            if t in r.frames:
                ax.imshow(r.frames[t])
            if row == 0:
                ax.set_title(f"t={t}", fontsize=8)
        axes[row, 0].text(-0.1, 0.5, f"{NAMES[a]}\n{r.returns[0]:.0f} / {r.lengths[0]}", transform=axes[row, 0].transAxes,
                          ha="right", va="center", fontsize=8)  # fmt: skip
    fig.suptitle(f"{task_name}, agent {victim} attacked, linf eps {eps} (return / length)", fontsize=9)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"frames_{task_name}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"file": str(path), **{a: {"return": float(res[a].returns[0]), "length": int(res[a].lengths[0])} for a in TRACED}}
