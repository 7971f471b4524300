"""``make demo``: the main job, ``cmba report``, on the shipped defaults.

HalfCheetah-2x3 with the zoo team and dynamics model: no attack, Uniform and Gaussian noise, and
cMBA (the engine's ``default`` pgd preset) on each agent and with greedy victim selection, at linf
eps 0.05 and 0.1, 4 episodes per cell, seed 0. Writes ``out/report/report.md`` and
``out/report/returns.png`` (:mod:`cmba_opt.report.robustness`); a second run reuses the store.
"""

from __future__ import annotations

import sys

from cmba_opt.cli import main as cli_main

DEMO = ["report", "--task", "HalfCheetah-2x3", "--episodes", "4", "--eps", "0.05,0.1", "--out", "out/report"]


def main(argv: list[str] | None = None) -> int:
    """``cmba report`` with the demo's arguments; ``argv`` adds or overrides flags."""
    return cli_main([*DEMO, *(argv or [])])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
