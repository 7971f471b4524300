"""The torch device of a command: ``cpu`` (the default), ``cuda``, ``cuda:N`` or ``mps``.

Every command that runs torch takes ``--device``. The models are moved there once, and every tensor
of a solve, a training step or a fit is made on the device of the models it uses
(:func:`module_device`), so one solve never mixes devices. On ``cpu`` nothing is moved and the
results are those of the engine without the option, bit for bit.
"""

from __future__ import annotations

import torch

from cmba_opt.errors import CmbaError


def resolve_device(name: str | torch.device | None) -> torch.device:
    """The ``torch.device`` named ``name`` (``None``: ``cpu``); an error if this machine has none."""
    if name is None:
        return torch.device("cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise CmbaError(f"device {name!r} is not a torch device: use cpu, cuda, cuda:N or mps") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise CmbaError(f"device {name!r}: this machine has no CUDA device (torch.cuda.is_available() is False, "
                            f"torch {torch.__version__}): use --device cpu")  # fmt: skip
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CmbaError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return dev
    if dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise CmbaError(f"device {name!r}: this machine has no MPS device: use --device cpu")
        return dev
    raise CmbaError(f"device {name!r} is not supported: use cpu, cuda, cuda:N or mps")


def module_device(module) -> torch.device:
    """The device of a module's first parameter or buffer (``cpu`` for one with neither)."""
    for t in (*module.parameters(), *module.buffers()) if isinstance(module, torch.nn.Module) else ():
        return t.device
    return torch.device("cpu")
