"""What the running torch is doing, read through its private APIs: every such probe of the core in one place.

Each function here reads a torch internal that has no public equivalent (or none in every supported release), so
that a torch upgrade that moves one is mended here alone:

- :func:`is_compiling`: whether dynamo is tracing (``torch.compiler.is_compiling``; ``torch._dynamo`` before 2.3);
- :func:`in_backward`: whether the autograd engine runs a backward pass (``torch._C._current_graph_task_id``), where
  activation checkpointing recomputes forwards;
- :func:`compiled_before`: whether ``torch.compile`` built a graph in this process (dynamo's counters), to explain a
  capture that a compiled model's hookless graph made impossible;
- :func:`drop_hook_entries`: remove chosen hooks from a module's hook dicts and torch's side tables of hook ids.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["is_compiling", "in_backward", "compiled_before", "has_data", "drop_hook_entries", "HOOK_DICTS"]

# The dicts of nn.Module that hold forward hooks, and the side tables torch keys by the same hook ids.
HOOK_DICTS = ("_forward_hooks", "_forward_pre_hooks")
_HOOK_ID_TABLES = ("_forward_hooks_with_kwargs", "_forward_hooks_always_called", "_forward_pre_hooks_with_kwargs")


def is_compiling() -> bool:
    """Whether this code runs under dynamo's tracing (no data may be read, no Python side effect relied on)."""
    compiler = getattr(torch, "compiler", None)
    if compiler is not None and hasattr(compiler, "is_compiling"):
        return bool(compiler.is_compiling())
    return bool(torch._dynamo.is_compiling())  # torch < 2.3


def in_backward() -> bool:
    """True while the autograd engine runs a backward pass (activation-checkpoint recomputation happens there)."""
    if is_compiling():
        return False
    return torch._C._current_graph_task_id() != -1


def compiled_before() -> bool:
    """Whether torch.compile has built any graph in this process (without importing dynamo when it never ran)."""
    utils = sys.modules.get("torch._dynamo.utils")
    try:
        return utils is not None and int(utils.counters["stats"]["unique_graphs"]) > 0
    except (AttributeError, KeyError, TypeError):
        return False


def has_data(x: Tensor) -> bool:
    """Whether data-dependent checks can run on ``x``: not while compiling, not on a meta tensor."""
    return not is_compiling() and x.device.type != "meta"


def drop_hook_entries(module: nn.Module, test: Callable[[Any], bool]) -> int:
    """Delete the forward (pre-)hooks of ``module`` for which ``test(hook)`` holds, with their ids in torch's side
    tables; returns how many were deleted."""
    count = 0
    for name in HOOK_DICTS:
        hooks = module.__dict__.get(name)
        if not hooks:
            continue
        for key in [k for k, h in hooks.items() if test(h)]:
            del hooks[key]
            count += 1
            for table in _HOOK_ID_TABLES:
                ids = module.__dict__.get(table)
                if isinstance(ids, dict):
                    ids.pop(key, None)
                elif isinstance(ids, set):
                    ids.discard(key)
    return count
