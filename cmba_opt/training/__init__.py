"""Trainers and fits that roll out a team to learn from it, above the evaluator: MADDPG / MATD3
(:mod:`.maddpg`), Lin et al.'s adversary (:mod:`.adversary`) and the critic attack's critic
(:mod:`.critic`); their evaluation and data collection go through :func:`cmba_opt.evaluation.evaluate`.
The models they produce and their loaders are in :mod:`cmba_opt.agents`."""
