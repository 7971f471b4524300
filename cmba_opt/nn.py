"""The MLP used everywhere (actors, critics, dynamics models, the victim-weight network W).

    y = out_std * g(h_L) + out_mean,   h_{k+1} = act(W_k h_k + b_k),   h_0 = (x - in_mean) / in_std

where ``g`` is the output activation (identity, ``tanh`` for actors, ``softmax`` for W). The
normalisation is part of the model, so every consumer (torch PGD, the CasADi export, the MIQP
linearisation) sees the same function of raw inputs.

Weights are stored as safetensors plus a JSON sidecar (``<stem>.json``) holding the architecture,
the task, shapes and any training metadata. Loading reads tensors only (never unpickles) and checks
the sidecar against what the caller expects.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cmba_opt.errors import CmbaError

ACTIVATIONS = ("relu", "tanh", "elu", "silu")
OUTPUT_ACTIVATIONS = ("identity", "tanh", "softmax")
FORMAT_VERSION = 1


def _act(name: str) -> nn.Module:
    return {"relu": nn.ReLU(), "tanh": nn.Tanh(), "elu": nn.ELU(), "silu": nn.SiLU()}[name]


class MLP(nn.Module):
    """Fully connected network with built-in input/output normalisation (see module docstring)."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (256, 256),
        activation: str = "relu",
        output_activation: str = "identity",
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise CmbaError(f"activation {activation!r} is not one of {ACTIVATIONS}")
        if output_activation not in OUTPUT_ACTIVATIONS:
            raise CmbaError(f"output activation {output_activation!r} is not one of {OUTPUT_ACTIVATIONS}")
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation, self.output_activation = activation, output_activation
        dims = (self.in_dim, *self.hidden, self.out_dim)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self._act = _act(activation)
        self.register_buffer("in_mean", torch.zeros(self.in_dim))
        self.register_buffer("in_std", torch.ones(self.in_dim))
        self.register_buffer("out_mean", torch.zeros(self.out_dim))
        self.register_buffer("out_std", torch.ones(self.out_dim))

    def config(self) -> dict[str, Any]:
        return {
            "in_dim": self.in_dim,
            "out_dim": self.out_dim,
            "hidden": list(self.hidden),
            "activation": self.activation,
            "output_activation": self.output_activation,
        }

    @torch.no_grad()
    def set_normalization(
        self,
        in_mean: np.ndarray | torch.Tensor | None = None,
        in_std: np.ndarray | torch.Tensor | None = None,
        out_mean: np.ndarray | torch.Tensor | None = None,
        out_std: np.ndarray | torch.Tensor | None = None,
        min_std: float = 1e-6,
    ) -> None:
        for name, value in (("in_mean", in_mean), ("in_std", in_std), ("out_mean", out_mean), ("out_std", out_std)):
            if value is None:
                continue
            t = torch.as_tensor(np.asarray(value), dtype=torch.float32)
            buf = getattr(self, name)
            if t.shape != buf.shape:
                raise CmbaError(f"{name} has shape {tuple(t.shape)}, expected {tuple(buf.shape)}")
            if name.endswith("std"):
                t = t.clamp_min(min_std)
            buf.copy_(t)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = (x - self.in_mean) / self.in_std
        for layer in self.layers[:-1]:
            h = self._act(layer(h))
        h = self.layers[-1](h)
        if self.output_activation == "tanh":
            h = torch.tanh(h)
        elif self.output_activation == "softmax":
            h = torch.softmax(h, dim=-1)
        return h * self.out_std + self.out_mean

    # ---------------------------------------------------------------- CasADi export
    def to_casadi(self, x):
        """The same function as :meth:`forward` on a CasADi ``SX``/``MX`` column vector ``x``."""
        import casadi as ca

        params = [
            (layer.weight.detach().cpu().double().numpy(), layer.bias.detach().cpu().double().numpy())
            for layer in self.layers
        ]
        h = (x - self.in_mean.cpu().double().numpy()) / self.in_std.cpu().double().numpy()
        act = {
            "relu": lambda z: ca.fmax(z, 0),
            "tanh": ca.tanh,
            "elu": lambda z: ca.if_else(z > 0, z, ca.exp(z) - 1),
            "silu": lambda z: z / (1 + ca.exp(-z)),
        }[self.activation]
        for k, (w, b) in enumerate(params):
            h = ca.mtimes(ca.DM(w), h) + ca.DM(b)
            if k < len(params) - 1:
                h = act(h)
        if self.output_activation == "tanh":
            h = ca.tanh(h)
        elif self.output_activation == "softmax":
            e = ca.exp(h - ca.mmax(h))
            h = e / ca.sum1(e)
        return h * self.out_std.cpu().double().numpy() + self.out_mean.cpu().double().numpy()


# -------------------------------------------------------------------- safetensors I/O
ARTIFACT_SUFFIXES = (".safetensors", ".json")


def model_stem(path: str | Path) -> Path:
    """The stem of a saved artifact: ``path`` without a ``.safetensors`` or ``.json`` suffix. Any other
    dot is part of the name (``critic-eps0.1`` is ``critic-eps0.1.safetensors``, not ``critic-eps0.safetensors``)."""
    p = Path(path)
    return p.with_suffix("") if p.suffix in ARTIFACT_SUFFIXES else p


def sidecar_path(path: str | Path) -> Path:
    stem = model_stem(path)
    return stem.with_name(stem.name + ".json")


def weights_path(path: str | Path) -> Path:
    stem = model_stem(path)
    return stem.with_name(stem.name + ".safetensors")


def file_sha256(path: str | Path) -> str:
    """The SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def portable_path(path: str | Path) -> str:
    """A path as a sidecar records it: relative to the working directory when inside it, else its
    last two components (``data/HalfCheetah-2x3/train`` -> ``HalfCheetah-2x3/train``), never the
    absolute path of the machine that made the file."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(Path(*p.parts[-2:])) if len(p.parts) >= 2 else p.name


def save_models(
    path: str | Path, models: dict[str, MLP], meta: dict[str, Any], dtype: torch.dtype = torch.float32
) -> Path:
    """Save named MLPs to ``<stem>.safetensors`` and their configs plus ``meta`` to ``<stem>.json``."""
    from cmba_opt import __version__

    wpath = weights_path(path)
    wpath.parent.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for name, model in models.items():
        for key, value in model.state_dict().items():
            tensors[f"{name}.{key}"] = value.detach().to("cpu", dtype).contiguous()
    save_file(tensors, str(wpath))
    sidecar = {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "dtype": str(dtype).replace("torch.", ""),
        "models": {name: m.config() for name, m in models.items()},
        **meta,
        "weights_sha256": file_sha256(wpath),  # after meta (a model's meta may carry an old one); checked on load
    }
    sidecar_path(path).write_text(json.dumps(sidecar, indent=1, sort_keys=True))
    return wpath


def read_sidecar(path: str | Path) -> dict[str, Any]:
    spath = sidecar_path(path)
    if not spath.exists():
        raise CmbaError(f"no sidecar {spath}: a checkpoint is a .safetensors file with a .json beside it")
    try:
        return json.loads(spath.read_text())
    except json.JSONDecodeError as exc:
        raise CmbaError(f"sidecar {spath} is not valid JSON ({exc.msg} at line {exc.lineno})") from None


def load_models(path: str | Path, expect: dict[str, Any] | None = None) -> tuple[dict[str, MLP], dict[str, Any]]:
    """Load the MLPs saved by :func:`save_models`; each key of ``expect`` must match the sidecar."""
    meta = read_sidecar(path)
    for key, want in (expect or {}).items():
        got = meta.get(key)
        if got != want:
            raise CmbaError(
                f"checkpoint {weights_path(path)} was made for {key}={got!r}, but {key}={want!r} was asked for"
            )
    wpath = weights_path(path)
    if not wpath.exists():
        raise CmbaError(f"weights file {wpath} is missing (its sidecar {sidecar_path(path)} exists)")
    want = meta.get("weights_sha256")
    if want is not None and file_sha256(wpath) != want:
        raise CmbaError(f"weights file {wpath} does not match the SHA-256 in its sidecar: the file is corrupted "
                        "or was changed; restore it (or retrain and save it again)")  # fmt: skip
    try:
        tensors = load_file(str(wpath))
    except Exception as exc:  # safetensors raises its own error type for a truncated or garbled file
        raise CmbaError(f"weights file {wpath} is not a readable safetensors file "
                        f"({str(exc).splitlines()[0]}): it is truncated or corrupted") from None  # fmt: skip
    models = {}
    for name, cfg in meta["models"].items():
        model = MLP(cfg["in_dim"], cfg["out_dim"], cfg["hidden"], cfg["activation"], cfg["output_activation"])
        state = {k[len(name) + 1 :]: v.float() for k, v in tensors.items() if k.startswith(name + ".")}
        try:
            model.load_state_dict(state)
        except RuntimeError as exc:
            raise CmbaError(f"weights in {wpath} do not fit model {name!r}: {str(exc).splitlines()[0]}") from None
        model.eval()
        models[name] = model
    return models, meta
