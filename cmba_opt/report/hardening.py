"""A team against the team it came from (``cmba report --baseline``, issue 29's judgement).

Both teams run the report's whole grid (:func:`~cmba_opt.report.robustness.report_spec`: the noise
baselines, cMBA, MAD, the critic attack with a critic fitted for each team, the strongest attack,
Lin et al.'s attack where the zoo ships an adversary, trained against the zoo team and so
transferred to the other) on the same reset seeds. Per victim ``v`` and budget ``eps``:

- the clean returns ``c_b``, ``c_h`` and their paired difference;
- the **worst over the suite** ``w = min_F mean(R_F)`` of each team (the family of the lowest mean),
  the paired difference ``w_h - w_b`` and the share of the baseline's gap that the hardened team
  recovers, ``r = (w_h - w_b) / (c_b - w_b)`` (:func:`~cmba_opt.report.bootstrap.recovered_share_ci`);
- the same over the families the hardened team was **not** trained against
  (:func:`trained_against`: a team hardened by ``cmba harden`` was trained against MAD's objective,
  whichever its method: the SA regulariser's inner max and the adversarial rollouts both solve it,
  and its best checkpoint was chosen by its return under MAD), so that a gain against one attack is
  not sold as robustness.

Per agent ``i``: the certified bound on ``max_{||dx||_inf <= eps} ||pi_i(o_i + dx) - pi_i(o_i)||_inf``
(:func:`cmba_opt.certify.deviation.deviation_bound`, linear relaxations) beside the deviation MAD's
search reaches, both means over the same clean states of the baseline team
(:func:`deviation_estimates`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cmba_opt.report.bootstrap import paired_difference_ci, recovered_share_ci
from cmba_opt.tasks import TaskSpec

__all__ = ["deviation_estimates", "trained_against", "baseline_rows", "baseline_markdown"]


def trained_against(meta: dict[str, Any], task: str | None = None, eps: float | None = None,
                    norm: object = "inf") -> tuple[str, ...]:  # fmt: skip
    """The report's families a team with sidecar ``meta`` was trained against (module docstring): MAD's
    objective for every team of ``cmba harden``; cMBA too where its attacked rollouts drew cMBA
    (``rollout_attack`` holds ``cmba``); and, at a budget ``eps`` of ``task`` where the strongest attack
    is one of those families' answer alone (:func:`~cmba_opt.solvers.presets.strongest_alone`), the
    strongest attack."""
    h = meta.get("hardening") if isinstance(meta, dict) else None
    if not h:
        return ()
    fams = ["mad"]
    if "cmba" in (n.strip() for n in str(h.get("rollout_attack", "mad")).split(",")):
        fams.append("cmba")
    if task is not None:
        from cmba_opt.solvers.presets import strongest_alone

        if strongest_alone(task, eps, norm) in fams:
            fams.append("strongest")
    return tuple(fams)


def deviation_estimates(task: TaskSpec, team, obs: np.ndarray, states: np.ndarray, eps: float,
                        search: str = "search-32x30") -> dict[int, tuple[float, float]]:  # fmt: skip
    """Per agent ``i``: ``(certified bound, MAD's estimate)`` of ``||pi_i(o_i + dx) - pi_i(o_i)||_inf``
    over ``||dx||_inf <= eps``, each the mean over the rows of ``obs`` (``states``: their simulator
    states). The bound holds for every ``dx`` of the box; the estimate is what MAD's objective reaches
    with the ``pgd`` preset ``search``, so ``estimate <= bound`` on every row."""
    from cmba_opt.certify.deviation import deviation_bound
    from cmba_opt.formulations.objectives import ActionDeviation
    from cmba_opt.formulations.problems import FixedVictimProblem
    from cmba_opt.solvers import get_solver
    from cmba_opt.solvers.presets import pgd_options

    out = {}
    o = torch.as_tensor(obs, dtype=torch.float32)
    for i in range(task.n_agents):
        prob = FixedVictimProblem.build(task, team, None, obs, states, eps=eps, victims=(i,),
                                        objective=ActionDeviation((i,)))  # fmt: skip
        sol = get_solver("pgd").solve(prob, **pgd_options(search))
        with torch.no_grad():
            found = (team(o + torch.as_tensor(sol.dx, dtype=torch.float32)) - team(o))[:, task.act_slices[i]]
        out[i] = (float(deviation_bound(prob, i).mean()), float(found.abs().amax(-1).mean()))
    return out


def _worst(recs, find, families, eps: float, victim: int):
    have = [(a, r) for a in families if (r := find(recs, a, eps, victim)) is not None]
    return min(have, key=lambda x: x[1]["mean"]) if have else None


def baseline_rows(task: TaskSpec, recs_h, recs_b, eps: list[float], families, trained: dict[float, tuple[str, ...]],
                  find) -> list[dict]:  # fmt: skip
    """Per victim and eps, the comparison of the module docstring; ``trained[eps]`` the families the team
    was trained against at that budget (:func:`trained_against`); ``find(recs, attack, eps, victim)``
    the report's cell lookup (``attack = "none"`` the clean cell). Cells absent from either team are
    left out."""
    c_h, c_b = find(recs_h, "none", 0.0), find(recs_b, "none", 0.0)
    if c_h is None or c_b is None:
        return []
    rows = []
    for v in range(task.n_agents):
        for e in eps:
            row: dict[str, Any] = {"victim": v, "eps": e, "clean": paired_difference_ci(c_h["returns"], c_b["returns"])}
            for key, fams in (("all", families), ("untrained", [f for f in families if f not in trained.get(e, ())])):
                wb, wh = _worst(recs_b, find, fams, e, v), _worst(recs_h, find, fams, e, v)
                if wb is None or wh is None:
                    continue
                row[key] = {"baseline": (wb[0], wb[1]["mean"]), "hardened": (wh[0], wh[1]["mean"]),
                            "difference": paired_difference_ci(wh[1]["returns"], wb[1]["returns"]),
                            "recovered": recovered_share_ci(c_b["returns"], wb[1]["returns"], wh[1]["returns"])}  # fmt: skip
            if "all" in row:
                rows.append(row)
    return rows


def baseline_markdown(rows: list[dict], clean: tuple[float, float], trained: dict[float, tuple[str, ...]],
                      names: dict[str, str],
                      bounds: dict[float, dict[str, dict[int, tuple[float, float]]]], n_states: int) -> list[str]:  # fmt: skip
    """The report's section on the baseline (module docstring); ``clean`` the two teams' mean clean
    returns ``(hardened, baseline)``, ``bounds[eps][team][agent] = (bound, estimate)``."""
    h, b = clean
    L = ["## Against the baseline team", "",
         f"Clean return: baseline {b:.0f}, this team {h:.0f} ({h / b:.3f} of the baseline)." if b else "",
         "Per victim and eps, the worst family over the suite of each team (lowest mean), the paired difference "
         "of this team's worst cell minus the baseline's (same reset seeds), and the share of the baseline's gap "
         "`clean - worst` it recovers, `(w_h - w_b) / (c_b - w_b)` with its 95% interval (the three cells resampled "
         "together).", ""]  # fmt: skip
    groups = [("all", "every family")]
    every = tuple(dict.fromkeys(f for fams in trained.values() for f in fams))
    if every:
        words = []
        for f in every:
            at = [e for e, fams in trained.items() if f in fams]
            whole = len(at) == len(trained) and f != "strongest"  # the strongest attack: only where it is one answer
            words.append(names[f] if whole else f"{names[f]} at eps {', '.join(f'{e:g}' for e in at)}")
            if f == "strongest":
                words[-1] += f", {names['cmba']}'s answer alone there"
        groups.append(("untrained", "the families this team was not trained against (it was trained against "
                       + ", ".join(words) + ")"))  # fmt: skip
    for key, label in groups:
        L += [f"Over {label}:", "",
              "| victim | eps | clean: this - baseline | worst, baseline | worst, this team | worst: this - baseline | recovered |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            if key not in r:
                continue
            w = r[key]
            d, lo, hi = r["clean"]
            dd, dlo, dhi = w["difference"]
            s, slo, shi = w["recovered"]
            share = "n/a (no gap)" if np.isnan(s) else f"{s:.2f} [{slo:.2f}, {shi:.2f}]"
            L.append(f"| {r['victim']} | {r['eps']:g} | {d:+.0f} [{lo:+.0f}, {hi:+.0f}] | {names[w['baseline'][0]]} "
                     f"{w['baseline'][1]:.0f} | {names[w['hardened'][0]]} {w['hardened'][1]:.0f} | "
                     f"{dd:+.0f} [{dlo:+.0f}, {dhi:+.0f}] | {share} |")  # fmt: skip
        L.append("")
    if not bounds:
        L += ["No certified deviation bounds: they propagate through the engine's own MLP actors, and one of the "
              "two teams is another kind of module.", ""]
    else:
        L += [f"Per agent, the certified bound on `max ||pi_i(o_i + dx) - pi_i(o_i)||_inf` over the linf ball "
              f"(linear relaxations) and the deviation MAD's search reaches, means over {n_states} clean states of "
              "the baseline team (the same states for both teams):", "",
              "| agent | eps | bound, baseline | bound, this team | MAD's estimate, baseline | MAD's estimate, this team |",
              "|---|---|---|---|---|---|"]  # fmt: skip
        for e, per in bounds.items():
            for i in sorted(per["baseline"]):
                (bb, fb), (bh, fh) = per["baseline"][i], per["hardened"][i]
                L.append(f"| {i} | {e:g} | {bb:.3f} | {bh:.3f} | {fb:.3f} | {fh:.3f} |")
        L.append("")
    return L
