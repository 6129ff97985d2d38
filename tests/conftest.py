"""Shared test set-up: a one-thread fixture. (``examples/`` and ``benchmarks/`` are importable through pytest's
``pythonpath`` setting in pyproject.toml: the reference application is ``rgbhs``.)"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models: intra-op threads only add synchronization (and stall badly on a loaded 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
