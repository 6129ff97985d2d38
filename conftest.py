"""Doctest namespace for the docstring examples of the package (run by pytest with --doctest-modules)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
    torch.manual_seed(0)
