"""Shared measuring helpers for the benchmark scripts: median wall time, peak memory, saved-for-backward bytes.

Peak memory is what the measured callable holds at once on top of its inputs: on CUDA from the allocator's peak
statistics, on the CPU from the process's peak resident set (see ``peak_bytes``). Saved-for-backward bytes are the
distinct storages that autograd keeps for the backward pass, counted with ``torch.autograd.graph.saved_tensors_hooks``
(inputs, kept alive anyway, are excluded, so the number is what the loss adds).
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


_MMAP_FIXED = False


def _fix_malloc_mmap_threshold() -> None:
    """Make glibc serve every allocation of 64 KiB or more with its own mmap, returned to the system when freed.

    By default glibc raises its mmap threshold after large frees and keeps such memory in the heap, so the resident
    set would not fall when tensors are freed; with the threshold fixed, resident memory follows live tensors.
    """
    global _MMAP_FIXED
    if not _MMAP_FIXED:
        import ctypes

        M_MMAP_THRESHOLD = -3
        ctypes.CDLL("libc.so.6").mallopt(M_MMAP_THRESHOLD, 64 * 1024)
        _MMAP_FIXED = True


def _proc_status_bytes(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{key} not in /proc/self/status")


def peak_bytes(fn: Callable[[], object], *, device: torch.device) -> int:
    """Most memory ``fn()`` holds at once beyond what was live before it (its inputs), in bytes.

    CUDA: ``torch.cuda.max_memory_allocated`` around the call. CPU (Linux): the peak resident set (``VmHWM``, reset
    through ``/proc/self/clear_refs``) minus the resident set before the call, with glibc's mmap threshold fixed so
    freed tensors leave the resident set at once.
    """
    fn()  # warm up: one-time allocations (thread pools, caches) are not the call's memory
    if device.type == "cuda":
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        sync(device)
        return torch.cuda.max_memory_allocated(device) - before
    _fix_malloc_mmap_threshold()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident set
    before = _proc_status_bytes("VmRSS")
    fn()
    return max(_proc_status_bytes("VmHWM") - before, 0)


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
