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


# The files that cost most CPU (docs/testing.md: 166, 143 and 117 s of the suite's ~620 on a loaded 2-core host).
_LONGEST_FIRST = ("tests/test_export.py", "tests/test_docs_snippets.py", "tests/test_train_ms2.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``--dist loadfile`` hands out whole files in collection order), the longest files start
    first, so that no worker is left with one of them at the end while the others idle (measured: the whole suite's
    last 3 minutes on one worker with test_train_ms2.py). A serial run keeps pytest's order. The sort is stable and
    the same in every worker, as xdist requires."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    root = config.rootpath

    def rank(item: pytest.Item) -> int:
        path = item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else ""
        return _LONGEST_FIRST.index(path) if path in _LONGEST_FIRST else len(_LONGEST_FIRST)

    items.sort(key=rank)


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
    torch.manual_seed(0)
