"""Shared measuring helpers for the benchmark scripts: median wall time, peak memory, saved-for-backward bytes.

Peak memory is what the measured callable holds at once on top of its inputs: on CUDA from the allocator's peak
statistics, on the CPU from the profiler's record of every allocation and free (see ``peak_bytes``).
Saved-for-backward bytes are the distinct storages that autograd keeps for the backward pass, counted with
``torch.autograd.graph.saved_tensors_hooks`` (inputs, kept alive anyway, are excluded: the number is what the loss
adds).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved_medians(
    fns: dict[str, Callable[[], object]], *, device: torch.device, repeats: int, warmup: int = 2
) -> dict[str, float]:
    """Median seconds of each callable, run in turns (a, b, a, b, ...) so that a change in the machine's load
    during the measurement falls on all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    sync(device)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def peak_bytes(fn: Callable[[], object], *, device: torch.device) -> int:
    """Most memory ``fn()`` allocates and holds at once beyond what was live before it (its inputs), in bytes.

    CUDA: ``torch.cuda.max_memory_allocated`` around the call. CPU: every allocation and free of the call, recorded
    by the profiler (``profile_memory=True``), in time order; the peak of their running sum. Frees of memory
    allocated before the call are not counted.
    """
    fn()  # warm up: one-time allocations (thread pools, caches) are not the call's memory
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        sync(device)
        return torch.cuda.max_memory_allocated(device) - before
    from torch._C._profiler import _EventType

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    records, stack = [], list(prof.profiler.kineto_results.experimental_event_tree())
    while stack:
        node = stack.pop()
        stack.extend(node.children)
        if node.tag == _EventType.Allocation and node.extra_fields.device.type == torch.device("cpu").type:
            records.append((node.start_time_ns, node.extra_fields.alloc_size))
    running = peak = 0
    for _, size in sorted(records):
        running += size
        peak = max(peak, running)
    return peak


def saved_bytes(forward: Callable[[], torch.Tensor], *, exclude: tuple[torch.Tensor, ...]) -> int:
    """Bytes of the distinct storages autograd saves for backward during ``forward()``, not counting ``exclude``."""
    excluded = {t.untyped_storage().data_ptr() for t in exclude}
    seen: dict[int, int] = {}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in excluded:
            seen[storage.data_ptr()] = storage.nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss = forward()
    del loss
    return sum(seen.values())


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GiB"


def print_table_header(header: str) -> None:
    """Print a markdown table's header line and its ``|---|`` separator (one cell per column of ``header``)."""
    print(header)
    print("|---" * (header.count("|") - 1) + "|")


def ratio_cell(numerator: float, denominator: float) -> str:
    """``"N.Nx"`` for numerator / denominator, ``"-"`` where the denominator is 0 (nothing to compare with)."""
    return f"{numerator / denominator:.1f}x" if denominator else "-"


def machine_description() -> str:
    import os
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    threads = torch.get_num_threads()
    return (
        f"{cpu}, {os.cpu_count()} cores visible, torch {torch.__version__} ({threads} threads), "
        f"Python {platform.python_version()}"
    )
