"""``cmba harden``: the SA regulariser lowers the action deviation an attack finds on a short real run,
a resumed run equals an uninterrupted one, and bad input gets one line and exit 2 before any work."""

from __future__ import annotations

import pytest
import torch

from cmba_opt.agents import Team, load_agents
from cmba_opt.cli import main
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.objectives import ActionDeviation
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.presets import pgd_options
from cmba_opt.tasks import get_task
from cmba_opt.training.harden import HardenConfig, HardenRole, default_config, harden, load_grouped
from cmba_opt.training.maddpg import TrainConfig

SMALL = {"learning_starts": 200, "batch_size": 64, "eval_every": 300, "eval_episodes": 1, "checkpoint_every": 300,
         "actor_lr": 1e-3}  # fmt: skip


def _deviation(team, task, obs, st, agent: int) -> float:
    """MAD's answer (``mad-default``) at linf eps 0.1 on one agent: its total squared action deviation."""
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=0.1, victims=(agent,),
                                    objective=ActionDeviation((agent,)))  # fmt: skip
    return float(-get_solver("pgd").solve(prob, **pgd_options("search-32x30")).objective.sum())


def test_sa_regulariser_lowers_the_deviation_an_attack_finds(tmp_path):
    """200 actor updates of the regulariser (weight 10 on agent 0 and 0 on agent 1, no value term) on the
    zoo's Walker2d-2x3 team: the deviation MAD's default search finds on agent 0 over 24 real states
    falls below 0.7 of the starting team's; agent 1, held only by the anchor, stays above 0.85 of it."""
    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 24, seed=0, episodes=1)
    h = HardenConfig(agent_kappa="10,0", alpha=0.0, critic_warmup=0, kappa_ramp=0, eval_attack="sa-inner",
                     eval_victims="each")  # fmt: skip
    harden(task, team, source="zoo", hcfg=h, steps=1000, seed=0, out=tmp_path / "run", config=TrainConfig(**SMALL),
           progress=False)  # fmt: skip
    after = Team.load(tmp_path / "run" / "team_last", task)
    before = [_deviation(team, task, obs, st, i) for i in range(2)]
    dev = [_deviation(after, task, obs, st, i) for i in range(2)]
    assert dev[0] < 0.7 * before[0] and dev[1] > 0.85 * before[1], (before, dev)
    # each single victim evaluated: the best team is the one whose worse victim's attacked return is highest
    import csv

    rows = list(csv.DictReader((tmp_path / "run" / "curve.csv").open()))
    kinds = {r["kind"] for r in rows}
    assert {"eval", "eval-mad-0", "eval-mad-1"} <= kinds and "eval-mad" not in kinds
    from cmba_opt.training.maddpg import clean_returns

    meta = Team.load(tmp_path / "run" / "agents", task).meta
    floor = 0.95 * float(clean_returns(task, team, 1, 1_000_000).mean())  # the starting team on the evaluation seed
    worst = {int(r["step"]): min(float(q["return"]) for q in rows if q["step"] == r["step"] and q["kind"].startswith("eval-mad"))
             for r in rows if r["kind"] == "eval" and float(r["return"]) >= floor}  # fmt: skip
    assert meta["hardening"]["eval_victims"] == "each" and worst
    assert worst[int(meta["steps"])] == max(worst.values()), worst


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    """Adversarial training (MAD-perturbed rollouts and value) for 600 steps at once, and 300 + a resume to
    600 (the checkpoint holds the episode's MuJoCo state): the same actors, bit for bit (one computation
    path twice)."""
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    h = HardenConfig(method="adversarial", critic_warmup=20, eval_attack="sa-inner")
    cfg = TrainConfig(**SMALL)
    harden(task, team, source="zoo", hcfg=h, steps=600, seed=1, out=tmp_path / "a", config=cfg, progress=False)
    harden(task, team, source="zoo", hcfg=h, steps=300, seed=1, out=tmp_path / "b", config=cfg, progress=False)
    harden(task, team, source="zoo", hcfg=h, steps=600, seed=1, out=tmp_path / "b", resume=True, progress=False)
    a, b = (Team.load(tmp_path / k / "team_last", task) for k in "ab")
    for pa, pb in zip((p for m in a.actors for p in m.parameters()), (p for m in b.actors for p in m.parameters())):
        assert torch.equal(pa, pb)
    assert not all(torch.equal(pa, pt) for pa, pt in zip(a.actors[0].parameters(), team.actors[0].parameters()))
    with pytest.raises(CmbaError, match="cannot resume"):  # other settings on the same run
        harden(task, team, source="zoo", hcfg=HardenConfig(method="sa"), steps=700, seed=1, out=tmp_path / "b",
               resume=True, progress=False)  # fmt: skip


def test_a_run_from_scratch_trains_fresh_actors_with_the_regulariser(tmp_path):
    """``start="scratch"``: the actors are not the team's at the first update, the run explores uniformly
    before ``learning_starts`` (the trainer's warm-up), the loss has no anchor and the regulariser is on
    from the first actor update; the team is only the clean floor's reference."""
    from cmba_opt.training.harden import HardenLearner

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    h = HardenConfig(start="scratch", critic="fresh", critic_warmup=0, kappa_ramp=0, eval_attack="sa-inner")
    role = HardenRole(task, h, team, "zoo")
    assert role.random_warmup and role.critic0 is None
    cfg = TrainConfig(**SMALL, hidden=tuple(team.actors[0].hidden))
    learner = role.make_learner(cfg)
    assert isinstance(learner, HardenLearner) and learner.actors0 is None
    fresh = learner.team()
    assert not torch.equal(fresh.actors[0].layers[0].weight, team.actors[0].layers[0].weight)
    obs, st = sample_states(task, team, 32, seed=0, episodes=1)
    s = st.astype("float32")
    a = team.act_numpy(obs).astype("float32")
    r, d = s[:, 0].copy(), s[:, 0] * 0
    out = [learner.update(s, a, r, s, d) for _ in range(learner.delay)][-1]  # the first actor update
    assert out["regulariser"] > 0 and "anchor" not in out and "actor_loss" in out, out
    harden(task, team, source="zoo", hcfg=h, steps=500, seed=0, out=tmp_path / "run", config=TrainConfig(**SMALL),
           progress=False)  # fmt: skip
    assert Team.load(tmp_path / "run" / "agents", task).meta["hardening"]["start"] == "scratch"


def test_the_value_inner_solve_is_a_feasible_critic_attack_on_one_victim():
    """``inner_objective="value"``: ``dx*_i`` moves victim ``i``'s observation alone, inside the ball, and
    lowers the learning critic's value of the team's action on every row (never above ``dx = 0``)."""
    import dataclasses

    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    role = HardenRole(task, HardenConfig(method="adversarial", inner_objective="value"), team, "zoo")
    cfg = dataclasses.replace(default_config(), hidden=tuple(team.actors[0].hidden),
                              critic_hidden=tuple(role.critic0.hidden))  # fmt: skip
    learner = role.make_learner(cfg)
    _, st = sample_states(task, team, 32, seed=0, episodes=1)
    s = torch.as_tensor(st, dtype=torch.float32)
    o = s.index_select(1, learner.obs_cols)
    dx = learner.inner_value(o, s, 1, seed=0)
    cols = torch.zeros(o.shape[1], dtype=torch.bool)
    cols[task.obs_slices[1]] = True
    assert torch.all(dx[:, ~cols] == 0) and dx.abs().max() <= 0.1 + 1e-6
    with torch.no_grad():
        q0, q = learner.q1(s, learner.view(o)), learner.q1(s, learner.view(o + dx))
    assert torch.all(q <= q0 + 1e-3) and (q0 - q).mean() > 1.0, (q0 - q)


def test_the_fitted_critic_starts_the_twin_critics_exactly():
    """The zoo critic's function, normalisation folded in, in both groups of the trainer's twin critic."""
    from cmba_opt.agents.batched import TwinCritic
    from cmba_opt.agents.critic import load_critic

    task = get_task("Walker2d-2x3")
    critic = load_critic("zoo", task)
    twin = TwinCritic(task.state_dim, task.act_dim, critic.q.hidden)
    load_grouped(twin.net, critic.q)
    g = torch.Generator().manual_seed(0)
    s, a = torch.randn(16, task.state_dim, generator=g), torch.rand(16, task.act_dim, generator=g) * 2 - 1
    with torch.no_grad():
        q = twin(s, a)
        torch.testing.assert_close(q[0], critic(s, a), rtol=1e-5, atol=1e-3)
        torch.testing.assert_close(q[0], q[1], rtol=0, atol=0)


@pytest.mark.parametrize("flags, message", [
    (["--method", "bogus"], "unknown hardening method 'bogus'"),
    (["--kappa", "-1"], "kappa must be finite and >= 0"),
    (["--eps", "nan"], "eps must be a finite number"),
    (["--attack-ratio", "1.5"], "attack_ratio must be in [0, 1]"),
    (["--inner", "nope"], "inner 'nope' is not a pgd preset"),
    (["--eval-victims", "some"], "eval_victims must be one of all, each"),
    (["--agent-kappa", "1,x"], "is not comma-separated numbers"),
    (["--agent-kappa", "1,-2"], "agent_kappa must be finite numbers >= 0"),
    (["--agent-kappa", "1,2,3"], "has 3 weights; the task has 2 agents"),
    (["--inner-objective", "q"], "inner_objective must be one of deviation, value"),
    (["--inner-objective", "value"], "inner_objective 'value' is the adversarial method's"),
    (["--agents", "HC"], "was made for task='HalfCheetah-2x3'"),
    (["--start", "zero"], "start must be one of team, scratch"),
    (["--start", "scratch"], "give --critic fresh"),
    (["--method", "adversarial", "--rollout-attack", "mad,pgd"], "rollout_attack 'mad,pgd': give one or more of mad, cmba"),
    (["--rollout-attack", "cmba"], "perturbs the attacked rollouts of the adversarial methods"),
    (["--method", "adversarial", "--rollout-attack", "cmba", "--rollout-options", "fast"], "rollout_options 'fast' is not"),
])  # fmt: skip
def test_bad_input_gets_one_line_and_exit_2(tmp_path, capsys, flags, message):
    if "HC" in flags:  # a team of another task
        load_agents("zoo", get_task("HalfCheetah-2x3")).save(tmp_path / "hc")
        flags = ["--agents", str(tmp_path / "hc")]
    out = tmp_path / "run"
    assert main(["harden", "--task", "Walker2d-2x3", "--out", str(out), "--steps", "10", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()  # caught before any work


def test_every_hardening_flag_has_its_help_text_and_default(capsys, monkeypatch):
    import dataclasses

    monkeypatch.setenv("COLUMNS", "1000")  # argparse would break lines at hyphens
    with pytest.raises(SystemExit):
        main(["harden", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(HardenConfig):
        flag = "--" + f.name.replace("_", "-")
        words = " ".join(f.metadata["help"].split())
        assert f"{flag} {f.name.upper()} {words} (default {f.default!r})" in text, flag


def test_certified_deviation_bound_holds_against_an_attack():
    """The certified bound on ``max ||pi_i(o_i + dx) - pi_i(o_i)||_inf`` (linear and interval relaxations)
    is at least what MAD's default search reaches on 24 real Walker2d-2x3 states at linf eps 0.1, for
    both agents; the linear bound is no looser than the interval one; at eps 0 it is 0."""
    from cmba_opt.certify.deviation import deviation_bound

    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 24, seed=0, episodes=1)
    for i in range(task.n_agents):
        prob = FixedVictimProblem.build(task, team, None, obs, st, eps=0.1, victims=(i,),
                                        objective=ActionDeviation((i,)))  # fmt: skip
        sol = get_solver("pgd").solve(prob, **pgd_options("search-32x30"))
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)
            sl = task.act_slices[i]
            found = (team(o + torch.as_tensor(sol.dx, dtype=torch.float32)) - team(o))[:, sl].abs().amax(-1).numpy()
        lin, ibp = deviation_bound(prob, i), deviation_bound(prob, i, "interval")
        assert (lin >= found - 1e-5).all() and (lin <= ibp + 1e-9).all()
        assert found.mean() > 0
        zero = FixedVictimProblem.build(task, team, None, obs, st, eps=0.0, victims=(i,), objective=ActionDeviation((i,)))
        assert deviation_bound(zero, i).max() < 1e-9


def test_the_combined_method_is_the_adversarial_loss_plus_the_regulariser_on_one_inner_solve():
    """``sa-adversarial`` on one batch of real states (fine-tuning the zoo team): its actor loss is the
    adversarial method's loss plus ``kappa`` times the ``sa`` regulariser, both on MAD's one answer ``dx*``
    (the same generator, so the same ``dx*`` as each method alone), up to float error; its rollouts are
    attacked as the adversarial method's."""
    import dataclasses

    from cmba_opt.training.harden import ATTACKED

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    _, st = sample_states(task, team, 16, seed=0, episodes=1)
    s = torch.as_tensor(st, dtype=torch.float32)
    losses, outs = {}, {}
    for method in ("adversarial", "sa", "sa-adversarial"):
        h = HardenConfig(method=method, kappa=2.0, critic_warmup=0, kappa_ramp=0)
        role = HardenRole(task, h, team, "zoo")
        cfg = dataclasses.replace(default_config(), hidden=tuple(team.actors[0].hidden),
                                  critic_hidden=tuple(role.critic0.hidden))  # fmt: skip
        torch.manual_seed(0)
        learner = role.make_learner(cfg)
        learner.n_updates = 1
        o = s.index_select(1, learner.obs_cols)
        dx = learner.inner(o, 1)
        with torch.no_grad():
            perturbed = learner.view(o + dx)
        moved = (learner.view(o) - perturbed).abs().max().item()
        outs[method] = {}
        losses[method] = float(learner.actor_loss(s, None, outs[method]))
    assert moved > 1e-3
    reg = outs["sa-adversarial"]["regulariser"]
    assert reg > 0 and abs(reg - outs["sa"]["regulariser"]) <= 1e-5 * reg
    assert abs(outs["sa-adversarial"]["attacked_q"] - outs["adversarial"]["attacked_q"]) <= 1e-4
    assert abs(losses["sa-adversarial"] - (losses["adversarial"] + 2.0 * reg)) <= 1e-4 * (1 + abs(losses["adversarial"]))
    assert "sa-adversarial" in ATTACKED and "sa" not in ATTACKED


def test_the_shipped_hardened_teams_load_by_name_with_their_recipe_and_a_tighter_certificate(capsys):
    """Every team ``cmba harden --ship`` put in the zoo loads as ``--agents zoo:hardened``, is not the zoo
    team, records its recipe (method, eps, start, steps) in its sidecar, and its certified bound on
    ``max ||pi_i(o_i + dx) - pi_i(o_i)||_inf`` at the recipe's eps, mean over 24 clean states of the zoo
    team, is below the zoo team's on every agent (the claim of ``docs/hardening.md``); a task the zoo has
    no hardened team for gets one line naming the tasks that have one, and exit 2."""
    import json

    from cmba_opt.agents.zoo import ZOO_DIR
    from cmba_opt.certify.deviation import deviation_bound

    shipped = sorted(p.parent.name for p in ZOO_DIR.glob("*/agents-hardened.safetensors"))
    assert shipped, "no hardened team in the zoo"
    for name in shipped:
        task = get_task(name)
        zoo, hard = load_agents("zoo", task), load_agents("zoo:hardened", task)
        meta = json.loads((ZOO_DIR / name / "agents-hardened.json").read_text())
        recipe = meta["hardening"]
        assert {"method", "eps", "start", "kappa", "attack_ratio"} <= set(recipe) and meta["steps"] > 0
        obs, st = sample_states(task, zoo, 24, seed=0, episodes=1)
        o = torch.as_tensor(obs, dtype=torch.float32)
        with torch.no_grad():
            assert (hard(o) - zoo(o)).abs().max() > 1e-3, f"{name}: zoo:hardened acts as the zoo team"
        for i in range(task.n_agents):
            bounds = [
                deviation_bound(FixedVictimProblem.build(task, team, None, obs, st, eps=recipe["eps"], victims=(i,),
                                                         objective=ActionDeviation((i,))), i).mean()
                for team in (zoo, hard)
            ]  # fmt: skip
            assert bounds[1] < bounds[0], f"{name} agent {i}: certified bound {bounds[1]:.3f} >= zoo's {bounds[0]:.3f}"
    missing = next((t for t in ("Ant-4x2", "HalfCheetah-6x1", "Walker2d-2x3", "HalfCheetah-2x3") if t not in shipped), None)
    if missing is None:
        return
    assert main(["evaluate", "--task", missing, "--agents", "zoo:hardened", "--attack", "none", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'zoo:hardened' is shipped for: " + ", ".join(shipped) in err[0], err


def test_a_cmba_rollout_step_is_a_feasible_single_victim_perturbation_through_the_current_actors():
    """``--rollout-attack cmba``: an attacked rollout step perturbs one agent's observation inside its
    linf ball of radius eps (the other agents' observations untouched), through the learner's actors as
    they are now; the same generator state gives the same step; with ``mad,cmba`` both kinds of step
    occur (MAD moves every agent's action, cMBA one agent's)."""
    import numpy as np

    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    hcfg = HardenConfig(method="sa-adversarial", attack_ratio=1.0, rollout_attack="mad,cmba",
                        rollout_options="default-16x20", critic="fresh")  # fmt: skip
    role = HardenRole(task, hcfg, team, "zoo")
    learner = role.make_learner(TrainConfig(hidden=tuple(team.actors[0].hidden), critic_hidden=(64, 64)))
    _, st = sample_states(task, team, 3, seed=0, episodes=1)
    state = st[1].astype(np.float32)
    o = torch.from_numpy(state)[None].index_select(1, learner.obs_cols)
    starts = np.cumsum([0] + [len(i) for i in task.obs_index])
    hit, first = set(), None
    for k in range(6):
        dx = role.rollout_dx(learner, o, state, np.random.default_rng(k))
        assert dx.shape == (1, o.shape[1]) and np.abs(dx).max() <= 0.1 + 1e-9
        moved = [i for i in range(task.n_agents) if np.abs(dx[0, starts[i] : starts[i + 1]]).max() > 0]
        assert len(moved) == 1, moved
        hit.add(moved[0])
        assert np.array_equal(dx, role.rollout_dx(learner, o, state, np.random.default_rng(k)))
        first = dx if first is None else first
    assert hit == set(range(task.n_agents))
    with torch.no_grad():
        clean = learner.view(o)[0].numpy()
    kinds = set()
    rng = np.random.default_rng(0)
    for _ in range(8):
        a = role.act(learner, state, rng)
        kinds.add(sum(np.abs(a[sl] - clean[sl]).max() > 1e-6 for sl in task.act_slices))
    assert kinds == {1, task.n_agents}, kinds
    with torch.no_grad():  # move the actors: the answer is solved through them as they are now
        for p in learner.actors.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert not np.array_equal(first, role.rollout_dx(learner, o, state, np.random.default_rng(0)))


def test_an_amended_resume_changes_the_runs_settings_records_them_and_rescores_the_kept_team(tmp_path, capsys):
    """``cmba harden --resume --amend KEY=VALUE``: bad amendments get one line and exit 2 and leave the run
    as it was; a good one writes the new settings and a history entry at the checkpoint's step into
    ``config.json``, the resumed run steps with the amended learning rate, and a changed hardening setting
    makes the next evaluation's team the kept one (here over a kept score that nothing could beat)."""
    import json

    task = get_task("HalfCheetah-2x3")
    out = tmp_path / "run"
    h = HardenConfig(method="adversarial", critic_warmup=20, eval_attack="sa-inner")
    harden(task, load_agents("zoo", task), source="zoo", hcfg=h, steps=300, seed=1, out=out,
           config=TrainConfig(**SMALL), progress=False)  # fmt: skip
    state = out / "checkpoint" / "state.pt"
    payload = torch.load(state, weights_only=True)
    info = json.loads(payload["info"])
    assert info["step"] == 300
    payload["info"] = json.dumps({**info, "best_eval": 1e18})  # a kept team scored by the old settings, unbeatable
    torch.save(payload, state)
    before = {p.name: p.read_bytes() for p in (out / "config.json", state, out / "agents.json")}
    run = ["harden", "--task", "HalfCheetah-2x3", "--out", str(out), "--steps", "600", "--seed", "1", "--no-progress",
           "--method", "adversarial", "--critic-warmup", "20", "--eval-attack", "sa-inner"]  # fmt: skip
    for flags, message in [(["--amend", "clean_floor=0.5"], "give --resume"),
                           (["--resume", "--amend", "clean_floor"], "give KEY=VALUE"),
                           (["--resume", "--amend", "method=sa"], "keeps its method"),
                           (["--resume", "--amend", "hidden=64"], "keeps its hidden"),
                           (["--resume", "--amend", "nonsense=1"], "not a setting of the run; give one of"),
                           (["--resume", "--amend", "kappa=abc"], "--amend kappa=abc: not a float"),
                           (["--resume", "--amend", "kappa=-1"], "kappa must be finite and >= 0"),
                           (["--resume", "--amend", "clean_floor=0.5", "--alpha", "3"], "was trained with alpha=2.5"),
                           (["--resume", "--amend", "clean_floor=0.5", "--eval-victims", "each"],
                            "was trained with eval_victims='all'"),
                           (["--resume", "--amend", "clean_floor=0.5", "--agents", "HC"], "was trained from the team 'zoo'"),
                           (["--resume", "--amend", "alpha=2.5"], "--amend changes nothing")]:  # fmt: skip
        if "HC" in flags:  # the same task's team, saved elsewhere: another source
            load_agents("zoo", task).save(tmp_path / "hc")
            flags = [str(tmp_path / "hc") if f == "HC" else f for f in flags]
        assert main([*run, *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (flags, err)
        assert {p.name: p.read_bytes() for p in (out / "config.json", state, out / "agents.json")} == before, flags
    assert main([*run, "--resume", "--amend", "clean_floor=0.5", "--amend", "actor-lr=3e-4"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["hardening"]["clean_floor"] == 0.5 and cfg["config"]["actor_lr"] == 3e-4
    entry = cfg["history"][-1]
    assert entry["at_step"] == 300 and entry["rescore_at_step"] == 300
    assert "clean_floor 0.95 -> 0.5" in entry["change"] and "actor_lr 0.001 -> 0.0003" in entry["change"]
    payload = torch.load(state, weights_only=True)
    assert json.loads(payload["info"])["step"] == 600
    assert {g["lr"] for g in payload["learner"]["actor_opt"]["param_groups"]} == {3e-4}
    assert json.loads((out / "agents.json").read_text())["steps"] == 600  # the unbeatable old score was forgotten
