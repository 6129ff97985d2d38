"""Suite-wide set-up: one intra-op thread everywhere, and the doctest namespace of the package's docstring examples
(run by pytest with --doctest-modules)."""

from __future__ import annotations

import os

import pytest
import torch


def pytest_configure(config: pytest.Config) -> None:
    """Every model of the suite is tiny: a second intra-op thread only adds synchronization, and on a loaded 2-core
    machine it stalls (a tiny MSCRF training step measured 5.6 s of CPU with 2 threads against 0.04 s with 1). Under
    pytest-xdist each worker is one process of its own, so one thread each keeps the workers from fighting over the
    cores. Processes the tests start (DDP ranks, snippets, scripts) inherit OMP_NUM_THREADS=1."""
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
    torch.manual_seed(0)
