"""Fit f_d (paper eq. (4)): min_w sum_i ||f_d(s_i, a_i; w) - s'_i||^2 with AdamW.

The loss is taken in the model's normalised output space (each output dimension scaled by the
training-set std of its target), so every state dimension counts alike; ``target_weight > 1``
weights the task's target indices more (the attack's objective reads only those), which Ant-4x2's
shipped model uses because its 78 contact-force dimensions otherwise take the capacity. Procedure:

1. shuffle the pooled data (D_train ∪ D_random) with ``seed`` and hold out ``test_size`` samples;
2. choose the learning rate from ``{1, 5} x {1e-5, 1e-4, 1e-3}`` (the paper's grid) by held-out
   error after a short run on ``select_samples`` samples, the same initial weights for each rate;
   (``init``: start from a saved model instead, keeping its normalisation, to fine-tune it);
3. train ``epochs`` epochs at that rate (``lr_decay="cosine"`` anneals it to 0 over the whole run),
   evaluate after each, keep the best epoch; the state after the first epoch is kept too (the
   paper's "first epoch" ablation).

A checkpoint after every epoch (``fit_state.pt``, tensors only, loaded with ``weights_only=True``)
lets ``--resume`` continue a killed fit.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from cmba_opt.device import resolve_device
from cmba_opt.dynamics.model import PAPER_HIDDEN, DynamicsModel
from cmba_opt.dynamics.report import prediction_errors
from cmba_opt.nn import portable_path
from cmba_opt.tasks import TaskSpec

LR_GRID = (1e-5, 5e-5, 1e-4, 5e-4, 1e-3, 5e-3)


@dataclass
class FitConfig:
    epochs: int = 5
    batch: int = 256
    test_size: int = 20_000
    select_samples: int = 30_000
    lrs: tuple[float, ...] = LR_GRID
    weight_decay: float = 1e-2
    predict_delta: bool = True
    hidden: tuple[int, ...] = PAPER_HIDDEN
    seed: int = 0
    target_weight: float = 1.0  # weight of the task's target indices in the loss (1 = the paper's plain MSE)
    lr_decay: str = "none"  # "cosine": lr_k = lr * (1 + cos(pi * k / K)) / 2 over the K batches of all epochs
    init: str | None = None  # warm start: a saved model (its weights and normalisation) instead of a fresh one


def _targets(model: DynamicsModel, s: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
    return s2 - s if model.predict_delta else s2


def _normalise(model: DynamicsModel, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> None:
    x = np.concatenate([s, a], 1)
    y = s2 - s if model.predict_delta else s2
    model.net.set_normalization(x.mean(0), x.std(0), y.mean(0), y.std(0))


def _loss(model: DynamicsModel, s, a, s2, weight: torch.Tensor | None = None) -> torch.Tensor:
    pred = model.net(torch.cat([s, a], -1))
    err = ((pred - _targets(model, s, s2)) / model.net.out_std) ** 2
    return (err * weight).mean() if weight is not None else err.mean()


def _run_epoch(model, opt, data, idx, batch, bar=None, weight=None, lr_at=None, step0: int = 0) -> float:
    model.train()
    total, n = 0.0, 0
    for j, k in enumerate(range(0, len(idx), batch)):
        b = idx[k : k + batch]
        if lr_at is not None:
            for group in opt.param_groups:
                group["lr"] = lr_at(step0 + j)
        loss = _loss(model, data["s"][b], data["a"][b], data["s2"][b], weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += loss.item() * len(b)
        n += len(b)
        if bar is not None:
            bar.update(len(b))
    model.eval()
    return total / max(n, 1)


@torch.no_grad()
def _test_loss(model, data, idx, batch=4096, weight=None) -> float:
    tot = 0.0
    for k in range(0, len(idx), batch):
        b = idx[k : k + batch]
        tot += float(_loss(model, data["s"][b], data["a"][b], data["s2"][b], weight)) * len(b)
    return tot / len(idx)


def fit(
    task: TaskSpec,
    data: dict[str, np.ndarray],
    out: Path,
    config: FitConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    data_info: dict[str, Any] | None = None,
    device: str | None = None,
) -> DynamicsModel:
    """Fit f_d on ``data`` (``s``, ``a``, ``s2``); writes ``out/dynamics.*`` and ``out/first_epoch.*``.

    ``device`` (default cpu) holds the model and the data during the fit; the saved and returned
    model is on the CPU."""
    dev = resolve_device(device)
    cfg = config or FitConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    N = len(data["s"])
    perm = np.random.default_rng(cfg.seed).permutation(N)
    test_size = min(cfg.test_size, N // 5)
    test_idx, train_idx = perm[:test_size], perm[test_size:]
    t = {k: torch.as_tensor(data[k], dtype=torch.float32, device=dev) for k in ("s", "a", "s2")}

    weight = None
    if cfg.target_weight != 1.0:
        weight = torch.ones(task.state_dim)
        weight[list(task.target_indices)] = float(cfg.target_weight)
        weight = weight.to(dev)
    if cfg.init is not None:  # fine-tune: keep the model's normalisation so its weights stay meaningful
        base = DynamicsModel.load(Path(cfg.init), task)
        if base.predict_delta != cfg.predict_delta or tuple(base.net.hidden) != tuple(cfg.hidden):
            raise ValueError(f"--init {cfg.init} has predict_delta={base.predict_delta}, hidden={base.net.hidden}; "
                             f"the fit asks for {cfg.predict_delta}, {cfg.hidden}")  # fmt: skip
        base.requires_grad_(True)
    else:
        base = DynamicsModel.for_task(task, cfg.hidden, cfg.predict_delta)
        _normalise(base, data["s"][train_idx], data["a"][train_idx], data["s2"][train_idx])
    base = base.to(dev)
    state_path = out / "fit_state.pt"
    saved = torch.load(state_path, weights_only=True, map_location=dev) if resume and state_path.exists() else None

    if saved is None:
        sweep = {}
        sel = train_idx[: cfg.select_samples]
        for lr in cfg.lrs:
            m = copy.deepcopy(base)
            opt = torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=cfg.weight_decay)
            _run_epoch(m, opt, t, sel, cfg.batch, weight=weight)
            sweep[lr] = _test_loss(m, t, test_idx, weight=weight)
            if progress:
                print(f"  lr {lr:g}: held-out normalised MSE {sweep[lr]:.4f} after {len(sel)} samples", flush=True)
        lr = min(sweep, key=sweep.get)
        model = copy.deepcopy(base)
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        history: list[dict[str, float]] = []
        best = (float("inf"), -1)
        start_epoch = 0
    else:
        lr = float(saved["lr"])
        sweep = {float(k): float(v) for k, v in json.loads(saved["sweep_json"]).items()}
        model = copy.deepcopy(base)
        model.load_state_dict(saved["model"])
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        opt.load_state_dict(saved["opt"])
        history = json.loads(saved["history_json"])
        best = (float(saved["best_loss"]), int(saved["best_epoch"]))
        start_epoch = int(saved["epoch"])
        torch.set_rng_state(saved["torch_rng"].cpu())

    rng = np.random.default_rng([cfg.seed, 1])
    for _ in range(start_epoch):
        rng.permutation(len(train_idx))  # keep the shuffling sequence of an uninterrupted run
    meta_common = {
        "data": data_info or {},
        "train_samples": int(len(train_idx)),
        "test_samples": int(len(test_idx)),
        "fit": {**asdict(cfg), "init": portable_path(cfg.init) if cfg.init else None, "lr": lr,
                "lr_sweep": {str(k): v for k, v in sweep.items()}},
    }
    if cfg.lr_decay not in ("none", "cosine"):
        raise ValueError(f"lr_decay {cfg.lr_decay!r} is not 'none' or 'cosine'")
    per_epoch = -(-len(train_idx) // cfg.batch)
    total_steps = per_epoch * cfg.epochs

    def cosine(k: int) -> float:
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(k, total_steps) / total_steps))

    lr_at = cosine if cfg.lr_decay == "cosine" else None
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.time()
        order = train_idx[rng.permutation(len(train_idx))]
        bar = tqdm(total=len(order), desc=f"fit {task.name} epoch {epoch + 1}/{cfg.epochs}", disable=not progress)
        train_loss = _run_epoch(model, opt, t, order, cfg.batch, bar, weight=weight, lr_at=lr_at, step0=epoch * per_epoch)
        bar.close()
        test_loss = _test_loss(model, t, test_idx, weight=weight)
        history.append({"epoch": epoch + 1, "train": train_loss, "test": test_loss, "seconds": time.time() - t0})
        if progress:
            print(f"  epoch {epoch + 1}: train {train_loss:.4f}  held-out {test_loss:.4f}", flush=True)
        errs = prediction_errors(model, {k: data[k][test_idx] for k in ("s", "a", "s2")}, task)
        meta = {**meta_common, "epoch": epoch + 1, "history": history, "holdout_errors": errs}
        if epoch == 0:
            model.save(out / "first_epoch", {**meta, "selected": "first epoch"})
        if test_loss < best[0]:
            best = (test_loss, epoch + 1)
            model.save(out / "dynamics", {**meta, "selected": f"best epoch ({epoch + 1} of {cfg.epochs})"})
        torch.save(
            {
                "model": model.state_dict(),
                "opt": opt.state_dict(),
                "epoch": epoch + 1,
                "lr": lr,
                "best_loss": best[0],
                "best_epoch": best[1],
                "history_json": json.dumps(history),
                "sweep_json": json.dumps({str(k): v for k, v in sweep.items()}),
                "torch_rng": torch.get_rng_state(),
            },
            state_path,
        )
    return DynamicsModel.load(out / "dynamics", task)
