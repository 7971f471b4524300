"""Silencing C libraries that write to the process's file descriptors (not through Python)."""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def quiet_c_stream(name: str = "stderr") -> Iterator[None]:
    """Point file descriptor 1 (``name="stdout"``) or 2 (``"stderr"``) at ``/dev/null`` for the block:
    MuJoCo's compiler warnings on stderr, HiGHS's internal messages on stdout (which would corrupt
    ``--json`` output)."""
    stream = getattr(sys, name)
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, io.UnsupportedOperation):
        yield
        return
    stream.flush()
    saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    try:
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
