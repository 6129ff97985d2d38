"""Shared test set-up: the example modules (``examples/*.py``) importable, and a one-thread fixture."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

_EXAMPLES = str(Path(__file__).resolve().parent.parent / "examples")
if _EXAMPLES not in sys.path:
    sys.path.insert(0, _EXAMPLES)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models: intra-op threads only add synchronization (and stall badly on a loaded 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
