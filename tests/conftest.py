"""Shared fixtures. Tests marked ``slow`` are skipped when CI=true unless RUN_SLOW=1."""

from __future__ import annotations

import os

import pytest
import torch

torch.set_num_threads(1)

PAPER_TASKS = ("Walker2d-2x3", "HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-4x2")


def pytest_collection_modifyitems(config, items):
    if os.environ.get("CI", "").lower() == "true" and os.environ.get("RUN_SLOW") != "1":
        skip = pytest.mark.skip(reason="slow end-to-end test: skipped under CI=true (set RUN_SLOW=1 to run)")
        for item in items:
            if "slow" in item.keywords:
                item.add_marker(skip)


@pytest.fixture(params=PAPER_TASKS)
def paper_task(request):
    from cmba_opt.tasks import get_task

    return get_task(request.param)
