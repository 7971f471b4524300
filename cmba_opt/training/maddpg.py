"""MADDPG / MATD3 trainer for the c-MARL teams (decentralised actors, one centralised critic).

Agent ``i`` acts with ``pi_i(o_i)`` (an MLP with tanh output, :func:`cmba_opt.agents.team.make_actor`).
The team reward is shared, so the centralised critics of MADDPG (Lowe et al., 2017) are one critic
``Q(s, a_1..a_n)`` on the global state ``s`` and the joint action. One update on a batch from the
replay buffer:

    y      = r + gamma (1 - term) min_g Q'_g(s', a'),   a' = clip(pi'(o') + clip(N(0, sigma~), -c, c), -1, 1)
    L_Q    = sum_g mean (Q_g(s, a) - y)^2
    L_pi   = - mean Q_1(s, pi_1(o_1), ..., pi_n(o_n))                    (actor_grad = "joint")
           = - sum_i mean Q_1(s, a_1, .., pi_i(o_i), .., a_n)           (actor_grad = "maddpg")
    theta' <- tau theta + (1 - tau) theta'

With ``td3=True`` (default) this is MATD3: twin critics (``min_g`` over g = 1, 2), target-policy
smoothing (``sigma~ = 0.2, c = 0.5``) and the actors and targets updated every ``policy_delay = 2``
critic updates (Fujimoto et al., 2018). ``td3=False`` is plain MADDPG: one critic, no smoothing,
``policy_delay = 1``. ``actor_grad="maddpg"`` is the original MADDPG actor gradient (the other
agents' actions from the buffer); ``"joint"`` (default) differentiates Q through all current
actors at once (the centralised policy gradient of FACMAC, Peng et al. 2021), which costs one
critic pass instead of ``n``.

Speed: all actors are one :class:`~cmba_opt.agents.batched.BatchedActors` and the twin critics one
:class:`~cmba_opt.agents.batched.TwinCritic` (one ``baddbmm`` per layer), see ``docs/agents.md``.

Run with ``cmba train-agents --task T --steps N --seed S --out DIR [--resume] [--time-limit SECONDS]``
(every :class:`TrainConfig` field is a flag of it; ``--plot PNG`` draws the curve, ``--ship`` copies
the best team of ``--out`` into the zoo). Evaluation runs through :func:`cmba_opt.evaluation.evaluate`. The run directory holds ``checkpoint/`` (all
networks, optimisers, RNG states, the step counter, the replay buffer as incremental npz chunks),
``curve.csv`` (the learning curve), ``agents.safetensors|json`` (the Team with the best clean
evaluation so far) and ``team_last.safetensors|json`` (the Team at the last step).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import random
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmba_opt.agents.batched import BatchedActors, TwinCritic
from cmba_opt.agents.team import Team
from cmba_opt.device import resolve_device
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.tasks import TaskSpec
from cmba_opt.training.replay import ReplayBuffer

CURVE_FIELDS = ("step", "wall_s", "kind", "episode", "return", "length", "eval_std")


@dataclass
class TrainConfig:
    """Hyper-parameters of :func:`train`. Every field is a ``--<field>`` flag of ``cmba train-agents`` and
    ``cmba train-adversary`` (:func:`cmba_opt.cli`'s flags are built from this dataclass)."""

    td3: bool = True  # twin critics + target-policy smoothing + delayed actor updates (MATD3)
    actor_grad: str = "joint"  # "joint" (centralised policy gradient) or "maddpg" (others' actions from buffer)
    hidden: tuple[int, ...] = (256, 256)  # actor hidden widths
    critic_hidden: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 128
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000  # uniform random actions before this step, no updates
    train_every: int = 2  # every k env steps ...
    updates_per_train: int = 1  # ... run this many updates
    policy_delay: int = 2  # TD3 only (plain MADDPG updates the actors every step)
    target_noise: float = 0.2  # TD3 only
    noise_clip: float = 0.5  # TD3 only
    expl_noise: float = 0.1  # Gaussian exploration noise on actions in [-1, 1]
    eval_every: int = 10_000
    eval_episodes: int = 4
    checkpoint_every: int = 20_000
    threads: int = 1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"], d["critic_hidden"] = list(self.hidden), list(self.critic_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        for k in ("hidden", "critic_hidden"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


# ---------------------------------------------------------------------------- learner
class Learner:
    """Networks, optimisers and the update rule (module docstring)."""

    def __init__(self, task: TaskSpec, cfg: TrainConfig, device: str | torch.device | None = None):
        self.task, self.cfg = task, cfg
        self.device = resolve_device(device)  # every network, batch and target of an update lives there
        self.actors = self._make_actors().to(self.device)
        self.critic = self._make_critic().to(self.device)
        self.actors_t = self._make_actors().to(self.device)
        self.critic_t = self._make_critic().to(self.device)
        self.actors_t.load_state_dict(self.actors.state_dict())
        self.critic_t.load_state_dict(self.critic.state_dict())
        for p in (*self.actors_t.parameters(), *self.critic_t.parameters()):
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actors.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.n_updates = 0
        self.delay = cfg.policy_delay if cfg.td3 else 1
        masks = torch.zeros(task.n_agents, 1, task.act_dim)
        for i, sl in enumerate(task.act_slices):
            masks[i, 0, sl] = 1.0
        self.masks = masks.to(self.device)
        self._online = [*self.actors.parameters(), *self.critic.parameters()]
        self._target = [*self.actors_t.parameters(), *self.critic_t.parameters()]

    def _make_actors(self) -> torch.nn.Module:
        """The trained actors as one module ``state (B, S) -> action (B, A)`` (subclasses may train fewer)."""
        return BatchedActors(self.task, self.cfg.hidden)

    def _make_critic(self) -> TwinCritic:
        return TwinCritic(
            self.task.state_dim, self.task.act_dim, self.cfg.critic_hidden, n_critics=2 if self.cfg.td3 else 1
        )

    def q1(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """First critic with its weights detached (the actor loss must not touch critic gradients)."""
        h = torch.cat([state, action], dim=-1)
        ws, bs = self.critic.net.weights, self.critic.net.biases
        for k, (w, b) in enumerate(zip(ws, bs)):
            h = torch.addmm(b[0].detach(), h, w[0].detach())
            if k < len(ws) - 1:
                h = torch.relu(h)
        return h.squeeze(-1)

    def update(self, s: np.ndarray, a: np.ndarray, r: np.ndarray, s2: np.ndarray, d: np.ndarray) -> dict[str, float]:
        cfg = self.cfg
        s, a, r, s2, d = (torch.from_numpy(x).to(self.device) for x in (s, a, r, s2, d))
        with torch.no_grad():
            a2 = self.actors_t(s2)
            if cfg.td3:
                noise = (torch.randn_like(a2) * cfg.target_noise).clamp_(-cfg.noise_clip, cfg.noise_clip)
                a2 = (a2 + noise).clamp_(-1.0, 1.0)
            q2 = self.critic_t(s2, a2).min(dim=0).values
            y = r + cfg.gamma * (1.0 - d) * q2
        q = self.critic(s, a)
        critic_loss = (q - y).pow(2).mean(dim=1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.n_updates += 1
        out = {"critic_loss": critic_loss.item()}
        if self.n_updates % self.delay == 0:
            actor_loss = self.actor_loss(s, a, out)
            if actor_loss is not None:  # None: the actors do not move in this update (a critic warm-up)
                self.actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                self.actor_opt.step()
                out["actor_loss"] = actor_loss.item()
            with torch.no_grad():
                torch._foreach_lerp_(self._target, self._online, cfg.tau)
        return out

    def actor_loss(self, s: torch.Tensor, a: torch.Tensor, out: dict[str, float]) -> torch.Tensor | None:
        """``L_pi`` of the module docstring on states ``s`` and buffer actions ``a`` (subclasses add terms,
        logging them in ``out``)."""
        pi = self.actors(s)
        if self.cfg.actor_grad == "joint":
            return -self.q1(s, pi).mean()
        # MADDPG: agent i's action from its policy, the others' from the buffer
        mix = self.masks * pi.unsqueeze(0) + (1.0 - self.masks) * a.unsqueeze(0)
        n, b = mix.shape[0], mix.shape[1]
        qs = self.q1(s.unsqueeze(0).expand(n, -1, -1).reshape(n * b, -1), mix.reshape(n * b, -1))
        return -qs.view(n, b).mean(dim=1).sum()

    def state_dict(self) -> dict[str, Any]:
        return {
            "actors": self.actors.state_dict(),
            "critic": self.critic.state_dict(),
            "actors_t": self.actors_t.state_dict(),
            "critic_t": self.critic_t.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        for name in ("actors", "critic", "actors_t", "critic_t", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(sd[name])
        # the run's config wins on resume (a rate changed by hand in config.json): Adam's saved state holds the old one
        for opt, lr in ((self.actor_opt, self.cfg.actor_lr), (self.critic_opt, self.cfg.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = float(lr)
        self.n_updates = int(sd["n_updates"])

    def team(self, meta: dict[str, Any] | None = None) -> Team:
        """A copy of the current actors as a :class:`Team` on the CPU (where teams are evaluated and saved)."""
        return Team(self.task, [m.cpu() for m in self.actors.to_mlps()], meta=meta)


# ---------------------------------------------------------------------------- what is trained
class TeamRole:
    """What :func:`train` learns, how it acts in the env and how it is scored: here the whole team.

    The default role trains every agent to maximise the team reward. Another role (the adversarial
    policy of :mod:`cmba_opt.training.adversary`) overrides the hooks: the learner it builds, the
    joint action sent to the env for the learner's own action, the sign of the reward it learns
    from, and the Team-like object its evaluation runs. ``score = reward_sign * mean team return``
    is what "best" means (higher is better).
    """

    trainer = "cmba_opt.training.maddpg"
    best_stem, last_stem = "agents", "team_last"
    reward_sign = 1.0

    def __init__(self, task: TaskSpec) -> None:
        self.task = task

    @property
    def act_dim(self) -> int:
        """Size of the learner's own action (what the replay buffer stores)."""
        return self.task.act_dim

    def label(self, algo: str) -> str:
        return algo

    def describe(self) -> dict[str, Any]:
        """Extra fields of ``config.json`` and of every saved sidecar (checked on resume)."""
        return {}

    def make_learner(self, cfg: TrainConfig, device: str | torch.device | None = None) -> Learner:
        return Learner(self.task, cfg, device)

    def env_action(self, action: np.ndarray, state: np.ndarray) -> np.ndarray:
        """The joint action ``(A,)`` sent to the env when the learner acts ``action`` in ``state``."""
        return action

    def agents(self, learner: Learner):
        """The Team-like object (``act_numpy``, ``task``) that evaluation runs."""
        return learner.team()

    # uniform random actions before ``learning_starts`` (a run from scratch); a fine-tuning role acts with its policy
    random_warmup = True

    def act(self, learner: Learner, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The learner's noise-free action ``(A,)`` in ``state`` (the loop adds the exploration noise)."""
        with torch.no_grad():
            return learner.actors(torch.from_numpy(state)[None].to(learner.device))[0].cpu().numpy()

    def evaluate(self, task: TaskSpec, agents, episodes: int, seed: int) -> list[tuple[str, np.ndarray]]:
        """The evaluations of ``agents`` as ``(curve kind, returns)`` rows; the first is the score's."""
        return [("eval", clean_returns(task, agents, episodes, seed))]

    def score(self, rows: list[tuple[str, np.ndarray]]) -> float:
        """What "best" means, higher is better: ``reward_sign`` times the first row's mean return."""
        return self.reward_sign * float(rows[0][1].mean())

    def save(self, agents, path: Path, meta: dict[str, Any]) -> Path:
        """Save ``agents`` (what :meth:`agents` returned; built once per save, as building draws on torch's RNG)."""
        return agents.save(path, meta=meta)


# ---------------------------------------------------------------------------- evaluation
def clean_returns(task: TaskSpec, team: Team, episodes: int, seed: int) -> np.ndarray:
    """Noise-free returns of ``team`` over ``episodes`` episodes, from the project's one evaluator."""
    return np.asarray(evaluate(task, team, None, episodes=episodes, seed=seed).returns, dtype=np.float64)


# ---------------------------------------------------------------------------- checkpoints
def _save_checkpoint(ckdir: Path, learner: Learner, buffer: ReplayBuffer, info: dict[str, Any], rng) -> None:
    ckdir.mkdir(parents=True, exist_ok=True)
    buffer.save_new(ckdir / "replay")
    payload = {
        "learner": learner.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "np_rng": json.dumps(rng.bit_generator.state),
        "info": json.dumps(info),
    }
    tmp = ckdir / "state.pt.tmp"
    torch.save(payload, tmp)
    tmp.replace(ckdir / "state.pt")


def _load_checkpoint(ckdir: Path, learner: Learner, buffer: ReplayBuffer, rng) -> dict[str, Any]:
    payload = torch.load(ckdir / "state.pt", weights_only=True, map_location=learner.device)
    learner.load_state_dict(payload["learner"])
    torch.set_rng_state(payload["torch_rng"].cpu())
    rng.bit_generator.state = json.loads(payload["np_rng"])
    info = json.loads(payload["info"])
    buffer.load_chunks(ckdir / "replay", upto=int(info["step"]))
    return info


def _physics(env):
    """The MuJoCo model and data under a MaMuJoCo environment."""
    raw = env.unwrapped if hasattr(env, "unwrapped") else env
    base = raw.single_agent_env.unwrapped
    return base.model, base.data


def _env_snapshot(env) -> list[float]:
    """The episode's full integration state (``mj_getState``), so a resumed run goes on mid-episode."""
    import mujoco

    m, d = _physics(env)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    out = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, out, spec)
    return out.tolist()


def _env_restore(env, snapshot: list[float]) -> None:
    import mujoco

    m, d = _physics(env)
    mujoco.mj_setState(m, d, np.asarray(snapshot, dtype=np.float64), mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(m, d)


def _rewrite_curve(path: Path, upto_step: int) -> None:
    """Drop curve rows logged after the checkpoint we resume from."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= upto_step]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        w.writeheader()
        w.writerows(rows)


# ---------------------------------------------------------------------------- training loop
def train(
    task: TaskSpec,
    *,
    steps: int,
    seed: int,
    out: Path,
    resume: bool = False,
    config: TrainConfig | None = None,
    progress: bool = True,
    time_limit_s: float | None = None,
    role: TeamRole | None = None,
    device: str | None = None,
) -> Path:
    """Train a team on ``task`` for ``steps`` env steps; returns the path (no suffix) of the best Team.

    ``device`` (default cpu) holds the networks and every update; acting in the environment,
    evaluation and the saved teams are on the CPU (a CUDA run is not bit-identical to a CPU run,
    and its resume does not restore the CUDA generator).

    The best Team (highest noise-free mean return over ``eval_episodes`` evaluation episodes,
    checked every ``eval_every`` steps and at the end) is ``out/agents``; the Team at the last step
    is ``out/team_last``. ``resume`` continues from ``out/checkpoint`` (the config saved there wins; a
    ``history`` entry of ``config.json`` with ``rescore_at_step`` equal to the checkpoint's step resets the
    best Team's score, so the next evaluation's Team is kept);
    ``time_limit_s`` stops after that many seconds of this call, writing a checkpoint first; so does
    creating a file ``out/STOP`` (removed when the run stops). ``role`` (default :class:`TeamRole`)
    says what is trained and how it is scored; its ``best_stem`` / ``last_stem`` replace
    ``agents`` / ``team_last``.
    """
    role = role if role is not None else TeamRole(task)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckdir = out / "checkpoint"
    curve_path = out / "curve.csv"
    t_call = time.monotonic()
    resuming = resume and (ckdir / "state.pt").exists()
    if resuming:
        saved_cfg = json.loads((out / "config.json").read_text())
        cfg = TrainConfig.from_dict(saved_cfg["config"])
        for key, want in role.describe().items():
            if saved_cfg.get(key) != want:
                raise CmbaError(f"{out} was trained with {key}={saved_cfg.get(key)!r}, not {want!r}: cannot resume it")
    else:
        cfg = config or TrainConfig()
    if cfg.actor_grad not in ("joint", "maddpg"):
        raise ValueError(f"actor_grad must be 'joint' or 'maddpg', got {cfg.actor_grad!r}")

    # ---- seeding (one block: python, numpy generator, torch; env reset seeds derive from `seed`)
    random.seed(seed)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)

    learner = role.make_learner(cfg, device)
    buffer = ReplayBuffer(min(cfg.buffer_size, steps), task.state_dim, role.act_dim)
    info: dict[str, Any] = {"step": 0, "episode": 0, "wall_s": 0.0, "best_eval": -math.inf, "recent": []}
    if resuming:
        info = _load_checkpoint(ckdir, learner, buffer, rng)
        _rewrite_curve(curve_path, info["step"])
    else:
        (out / "config.json").write_text(
            json.dumps(
                {"task": task.name, "seed": seed, "steps": steps, **role.describe(), "config": cfg.to_dict()}, indent=1
            )
        )
        with curve_path.open("w", newline="") as f:
            csv.DictWriter(f, fieldnames=CURVE_FIELDS).writeheader()
    start_step, episode, wall0 = int(info["step"]), int(info["episode"]), float(info["wall_s"])
    best_eval = float(info["best_eval"])
    if resuming and any(h.get("rescore_at_step") == start_step for h in saved_cfg.get("history", [])):
        best_eval = -math.inf  # the run's score changed at this step (``cmba harden --amend``): keep the next team
    recent: deque[float] = deque(info["recent"], maxlen=10)
    algo = "MATD3" if cfg.td3 else "MADDPG"
    sign = role.reward_sign
    eval_seed = 1_000_000 + seed

    curve_f = curve_path.open("a", newline="")
    curve = csv.DictWriter(curve_f, fieldnames=CURVE_FIELDS)

    def wall() -> float:
        return wall0 + time.monotonic() - t_call

    last_eval_step = -1

    def run_eval(step: int) -> float:
        nonlocal best_eval, last_eval_step
        last_eval_step = step
        agents = role.agents(learner)
        rows = role.evaluate(task, agents, cfg.eval_episodes, eval_seed)
        for kind, rets in rows:
            curve.writerow({"step": step, "wall_s": f"{wall():.1f}", "kind": kind, "episode": episode,
                            "return": f"{float(rets.mean()):.2f}", "length": "", "eval_std": f"{rets.std():.2f}"})  # fmt: skip
        curve_f.flush()
        mean, score = float(rows[0][1].mean()), role.score(rows)
        if score > best_eval:
            best_eval = score
            role.save(agents, out / role.best_stem, meta=_meta(step, mean))
        return mean

    def _meta(step: int, mean: float) -> dict[str, Any]:
        return {
            "trainer": role.trainer,
            "algorithm": algo,
            **role.describe(),
            "seed": seed,
            "steps": step,
            "eval_return": mean,
            "eval_episodes": cfg.eval_episodes,
            "eval_seed": eval_seed,
            "training_config": cfg.to_dict(),
        }

    env = task.make_env()
    obs, _ = env.reset(seed=seed + 7919 * episode)
    ep_ret, ep_len = 0.0, 0
    if resuming and "env" in info:  # the episode the checkpoint was written in goes on where it was
        _env_restore(env, info["env"]["physics"])
        ep_ret, ep_len = float(info["env"]["ep_ret"]), int(info["env"]["ep_len"])
    state = np.asarray(env.state(), dtype=np.float32)
    last_eval = float("nan")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=steps,
            initial=start_step,
            desc=f"{role.label(algo)} {task.name}",
            mininterval=2.0 if sys.stderr.isatty() else 30.0,
            dynamic_ncols=True,
            smoothing=0.05,
        )
    act_slices = task.act_slices
    step = start_step
    stopped_early = False
    try:
        while step < steps:
            # ---- act
            if step < cfg.learning_starts and role.random_warmup:
                action = rng.uniform(-1.0, 1.0, size=role.act_dim).astype(np.float32)
            else:
                action = role.act(learner, state, rng)
                action = np.clip(action + cfg.expl_noise * rng.standard_normal(role.act_dim), -1.0, 1.0)
                action = action.astype(np.float32)
            joint = role.env_action(action, state)
            obs, rew, term, trunc, _ = env.step({ag: joint[sl] for ag, sl in zip(task.agents, act_slices)})
            r = float(rew[task.agents[0]])  # the team reward; the curve logs it, the learner gets sign * r
            terminated, truncated = any(term.values()), any(trunc.values())
            next_state = np.asarray(env.state(), dtype=np.float32)
            buffer.add(state, action, sign * r, next_state, terminated)
            state = next_state
            ep_ret += r
            ep_len += 1
            step += 1
            if terminated or truncated or ep_len >= task.max_episode_steps:
                episode += 1
                recent.append(ep_ret)
                curve.writerow(
                    {
                        "step": step,
                        "wall_s": f"{wall():.1f}",
                        "kind": "train",
                        "episode": episode,
                        "return": f"{ep_ret:.2f}",
                        "length": ep_len,
                        "eval_std": "",
                    }
                )
                obs, _ = env.reset(seed=seed + 7919 * episode)
                state = np.asarray(env.state(), dtype=np.float32)
                ep_ret, ep_len = 0.0, 0

            # ---- learn
            if step >= cfg.learning_starts and step % cfg.train_every == 0:
                for _ in range(cfg.updates_per_train):
                    learner.update(*buffer.sample(rng, cfg.batch_size))

            # ---- evaluate / checkpoint / stop
            if step % cfg.eval_every == 0 and step >= cfg.learning_starts:
                last_eval = run_eval(step)
                msg = f"step {step}: eval {last_eval:.1f} (best {sign * best_eval:.1f}), wall {wall():.0f}s"
                (bar.write if bar else print)(msg)
            out_of_time = step % 100 == 0 and (
                (time_limit_s is not None and time.monotonic() - t_call > time_limit_s) or (out / "STOP").exists()
            )
            if step % cfg.checkpoint_every == 0 or out_of_time:
                info = {
                    "step": step,
                    "episode": episode,
                    "wall_s": wall(),
                    "best_eval": best_eval,
                    "recent": list(recent),
                    "env": {"physics": _env_snapshot(env), "ep_ret": ep_ret, "ep_len": ep_len},
                }
                curve_f.flush()
                _save_checkpoint(ckdir, learner, buffer, info, rng)
            if bar is not None:
                bar.update(1)
                if step % 1000 == 0:
                    rec = f"{np.mean(recent):.0f}" if recent else "-"
                    bar.set_postfix_str(f"ret10={rec} eval={last_eval:.0f} best={sign * best_eval:.0f}", refresh=False)
            if out_of_time:
                stopped_early = step < steps
                break
    finally:
        env_snapshot = _env_snapshot(env)
        env.close()
        if bar is not None:
            bar.close()

    # ---- final evaluation, last Team, final checkpoint
    if last_eval_step != step and (step >= cfg.learning_starts or not (out / f"{role.best_stem}.safetensors").exists()):
        last_eval = run_eval(step)
    role.save(role.agents(learner), out / role.last_stem, meta=_meta(step, last_eval))
    info = {"step": step, "episode": episode, "wall_s": wall(), "best_eval": best_eval, "recent": list(recent),
            "env": {"physics": env_snapshot, "ep_ret": ep_ret, "ep_len": ep_len}}
    _save_checkpoint(ckdir, learner, buffer, info, rng)
    curve_f.close()
    (out / "STOP").unlink(missing_ok=True)
    print(
        f"{'stopped at time limit' if stopped_early else 'finished'}: step {step}, best eval {sign * best_eval:.1f}, "
        f"last eval {last_eval:.1f}, wall {wall():.0f}s, updates {learner.n_updates}"
    )
    return out / role.best_stem


# ---------------------------------------------------------------------------- zoo and docs
def ship(
    task: TaskSpec,
    run_dir: Path,
    *,
    episodes: int = 16,
    seed: int = 0,
    candidates: tuple[str, ...] = ("agents", "team_last"),
    stem: str = "agents",
) -> dict[str, Any]:
    """Copy the run's best Team into the zoo (``cmba_opt/zoo/<task>/<stem>``, default ``agents``).

    Each candidate Team of ``run_dir`` (best in-training evaluation, last step) is scored with the
    project's evaluator, clean, over ``episodes`` episodes with ``seed``; the higher mean return is
    shipped, with the training config, its step count and that clean return in the sidecar.
    """
    from cmba_opt.agents.zoo import ZOO_DIR
    from cmba_opt.evaluation import evaluate

    run_dir = Path(run_dir)
    run_cfg = json.loads((run_dir / "config.json").read_text())
    scores = {}
    for c in candidates:
        if not (run_dir / f"{c}.safetensors").exists():
            continue
        team = Team.load(run_dir / c, task)
        res = evaluate(task, team, None, episodes=episodes, seed=seed)
        scores[c] = (res.mean_return, res.std_return, team)
    if not scores:
        raise FileNotFoundError(f"no Team checkpoint in {run_dir}")
    best = max(scores, key=lambda c: scores[c][0])
    mean, std, team = scores[best]
    meta = {k: v for k, v in team.meta.items() if k not in ("models", "format_version", "package_version", "dtype")}
    meta.update(
        {
            "kind": "team",
            "task": task.name,
            "source_checkpoint": best,
            "train_seed": run_cfg["seed"],
            "clean_return": mean,
            "clean_return_std": std,
            "clean_eval": {"episodes": episodes, "seed": seed},
            "candidates_clean_return": {c: v[0] for c, v in scores.items()},
        }
    )
    if run_cfg.get("history"):  # config changes made by hand between resumes
        meta["run_history"] = run_cfg["history"]
    path = Team(task, list(team.actors)).save(ZOO_DIR / task.name / stem, meta=meta)
    return {
        "path": str(path),
        "source": best,
        "steps": meta.get("steps"),
        "clean_return": mean,
        "clean_std": std,
        "candidates": {c: v[0] for c, v in scores.items()},
    }


def plot_curve(
    curve_csv: Path,
    png: Path,
    title: str | None = None,
    label: str = "evaluation, noise-free",
    others: dict[str, Path] | None = None,
) -> Path:
    """Learning curve PNG: training-episode returns (light) and noise-free evaluation returns (+- std).

    ``others`` maps a label to another run's ``curve.csv`` whose evaluation curve is drawn for comparison.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with Path(curve_csv).open() as f:
        rows = list(csv.DictReader(f))
    tr = np.array([(int(r["step"]), float(r["return"])) for r in rows if r["kind"] == "train"]).reshape(-1, 2)
    ev = np.array(
        [(int(r["step"]), float(r["return"]), float(r["eval_std"] or 0)) for r in rows if r["kind"] == "eval"]
    ).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    if len(tr):
        ax.plot(tr[:, 0], tr[:, 1], ".", ms=2, alpha=0.35, color="tab:gray", label="training episode (noisy)")
    if len(ev):
        ax.plot(ev[:, 0], ev[:, 1], "-o", ms=3, color="tab:blue", label=label)
        ax.fill_between(ev[:, 0], ev[:, 1] - ev[:, 2], ev[:, 1] + ev[:, 2], color="tab:blue", alpha=0.2)
    for (name, path), color in zip((others or {}).items(), ("tab:orange", "tab:green", "tab:red")):
        with Path(path).open() as f:
            ev2 = np.array([(int(r["step"]), float(r["return"])) for r in csv.DictReader(f) if r["kind"] == "eval"])
        if len(ev2):
            ax.plot(ev2[:, 0], ev2[:, 1], "-s", ms=3, color=color, label=name)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title or Path(curve_csv).parent.name)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)
    return png


__all__ = ["TrainConfig", "Learner", "TeamRole", "train", "ship", "plot_curve"]
