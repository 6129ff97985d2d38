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


# The scheduling units of the whole suite under ``--dist loadgroup`` (README's test command). A test file is one unit
# (its module fixtures, a tiny trained run or a synthetic tree, are built once, on one worker), except the files whose
# tests share nothing (each test exports its own model or runs its own process): there each test is a unit, so that no
# worker is left with 100 s of one file at the end. The heavy units start first, in this order, so the workers end
# together on small units (measured CPU seconds from a fresh clone at 03e8ce6, 2-core EPYC: docs/testing.md).
_ONE_TEST_A_UNIT = ("tests/test_export.py", "tests/test_docs_snippets.py")
_HEAVY_FIRST = ("tests/test_train_ms2.py", "tests/test_export.py", "tests/test_docs_snippets.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist, each test of a file outside :data:`_ONE_TEST_A_UNIT` gets the file's ``xdist_group``, and
    the files of :data:`_HEAVY_FIRST` come first. ``--dist loadgroup`` then hands out whole groups, and single tests
    of the other files, in this order; ``--no-loadscope-reorder`` keeps it (by default xdist >= 3.5 sorts the units
    by their number of tests, which put the 4 tests of test_export.py, 112 s, last, on one worker). The sort is stable
    and the same in every worker, as xdist requires. A serial run keeps pytest's order and groups nothing."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    root = config.rootpath

    def path(item: pytest.Item) -> str:
        return item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else str(item.path)

    for item in items:
        if path(item) not in _ONE_TEST_A_UNIT:
            item.add_marker(pytest.mark.xdist_group(path(item)))

    def rank(item: pytest.Item) -> int:
        return _HEAVY_FIRST.index(path(item)) if path(item) in _HEAVY_FIRST else len(_HEAVY_FIRST)

    items.sort(key=rank)


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
    torch.manual_seed(0)
