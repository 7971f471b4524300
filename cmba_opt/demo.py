"""``make demo``: the main job, ``cmba report``, on the shipped defaults.

HalfCheetah-2x3 with the zoo team, dynamics model and critic: no attack; Uniform and Gaussian
noise, cMBA (the engine's ``default`` pgd preset), MAD, the critic attack and the strongest attack
on each agent; cMBA with greedy victim selection; Lin et al.'s attack on agent 0 (the zoo's
adversary); at linf eps 0.1, 4 episodes of 500 steps per cell, seed 0 (one eps and half-length
episodes keep it under 10 minutes on 2 cores: 8 min 36 s here on 2026-12-22, nothing else running).
Writes ``out/report/report.md`` and
``out/report/returns.png`` (:mod:`cmba_opt.report.robustness`); a second run reuses the store.
"""

from __future__ import annotations

import sys

from cmba_opt.cli import main as cli_main

DEMO = ["report", "--task", "HalfCheetah-2x3", "--episodes", "4", "--eps", "0.1", "--max-steps", "500", "--out", "out/report"]


def main(argv: list[str] | None = None) -> int:
    """``cmba report`` with the demo's arguments; ``argv`` adds or overrides flags."""
    return cli_main([*DEMO, *(argv or [])])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
