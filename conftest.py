"""Suite-wide set-up: one intra-op thread everywhere, the scheduling units under pytest-xdist, a guard against tests
that write into the working folder's ``runs/``, and the doctest namespace of the package's docstring examples (run by
pytest with --doctest-modules)."""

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


# What the working folder's runs/ held when the session started (the main job's caches and runs live there).
_RUNS_BEFORE: set[str] = set()


def _runs(config: pytest.Config) -> set[str]:
    runs = config.rootpath / "runs"
    return {p.relative_to(runs).as_posix() for p in runs.glob("*/*")} if runs.is_dir() else set()


def pytest_sessionstart(session: pytest.Session) -> None:
    _RUNS_BEFORE.update(_runs(session.config))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """A test that leaves something new in the working folder's ``runs/`` fails the session: on a fresh clone such
    a test paid for the synthetic teacher's pretraining (35-53 s of the suite, twice) and left it for the tests after
    it, so their times and their inputs depended on the order. Tests write under ``tmp_path`` (``--output-dir``,
    ``--data-cache``, ``--teacher-cache``), or build no synthetic teacher (``--teacher-kwargs``). Checked once, by
    the process that started the session (not by each xdist worker)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return
    new = sorted(_runs(session.config) - _RUNS_BEFORE)
    if new:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        message = (
            f"the tests wrote into the working folder's runs/ (new: {', '.join(new)}); a test must write under "
            "tmp_path (--output-dir, --data-cache, --teacher-cache) or build no synthetic teacher (--teacher-kwargs)"
        )
        if reporter is not None:
            reporter.write_line(f"\nERROR: {message}", red=True, bold=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
    torch.manual_seed(0)
