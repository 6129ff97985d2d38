"""The training loop's peak memory over a few steps: the loop's step (``rgbhs.step.train_step``, which frees the
gradients before the forward and again at the end of each step) against the order the loop had before it
(``zero_grad`` after the forward: the previous step's gradients held through the next forward, as
``examples/rgbhs/train.py`` did up to fc1e028).

Per mode (mono at batch 6, stereo at batch 4) and step (``plain``: the MSCRF student and its depth loss;
``rgbhs``: with the frozen teacher and the hierarchical supervision on every block), the networks, flags and batch
of ``bench_step.py`` (``--size``: ``small`` on the CPU, ``ms2`` on CUDA), float32, eager. Each order runs
``--steps`` steps on a network of its own built from the same seed; printed per row:

- loop peak: the most memory held at once during steps 2..N (step 1 allocates AdamW's state), beyond what was held
  before step 1 (weights, the frozen teacher, the batch) and beyond the optimizer state; the same quantity as
  ``bench_step.py``'s "step peak" column;
- bench_step's step peak of the same network and step (``_measure.peak_bytes`` of one ``train_step``);
- one set of gradients: the bytes of the trainable parameters (student and projectors), what the old order holds
  on top.

Memory on the CPU: the profiler's record of every allocation and free over the N steps (each step marked with
``record_function``), their running sum; on CUDA: ``max_memory_allocated`` over steps 2..N. Weights are random (no
download); the learning rate is 1e-7 (a measurement, not a training).

Usage::

    python benchmarks/bench_loop_memory.py --threads 1            # the CPU: --size small (docs/benchmarks.md's run)
    python benchmarks/bench_loop_memory.py --device cuda          # --size ms2
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable

import torch

import _examples  # noqa: F401  (puts examples/ on sys.path for rgbhs)
from _measure import human_bytes, machine_description, peak_bytes, print_table_header, sync
from bench_step import SIZES, random_batch, run_args, tensor_bytes
from rgbhs import build
from rgbhs.step import train_step

FLOAT32 = argparse.Namespace(amp="off")


def step_zero_grad_after_forward(net, batch, optimizer, args, device) -> dict[str, torch.Tensor]:
    """The loop's step up to fc1e028, the straightforward reference: forward, then ``zero_grad``, backward, step."""
    with build.autocast(args, device):
        losses = net(batch)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return losses


# where zero_grad sits -> the step
ORDERS: dict[str, Callable] = {
    "before the forward and at the end (train_step)": train_step,
    "after the forward (fc1e028)": step_zero_grad_after_forward,
}


def build_net(args: argparse.Namespace, device: torch.device, distill: bool):
    """The network, its AdamW and the supervision of bench_step's variant ``rgbhs`` (``distill``) or ``plain``."""
    torch.manual_seed(args.seed)
    student = build.build_student(args).to(device)
    hs = None
    if distill:
        teacher = build.build_teacher(args, student.config).to(device)
        hs = build.build_supervision(args, teacher, student).to(device)
    net = build.TrainNet(student, hs, args.mode == "stereo").train()
    optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-7)
    return net, optimizer, hs


def loop_peak(step: Callable[[], object], steps: int, device: torch.device) -> int:
    """Most bytes held at once during calls 2..``steps`` of ``step()`` beyond what was held before call 1."""
    if device.type == "cuda":
        sync(device)
        before = torch.cuda.memory_allocated(device)
        step()
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)
        for _ in range(steps - 1):
            step()
        sync(device)
        return torch.cuda.max_memory_allocated(device) - before
    from torch._C._profiler import _EventType

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        for index in range(steps):
            with torch.profiler.record_function(f"loop step {index + 1}"):
                step()
    records, window, stack = [], {}, list(prof.profiler.kineto_results.experimental_event_tree())
    while stack:
        node = stack.pop()
        stack.extend(node.children)
        if node.tag == _EventType.Allocation and node.extra_fields.device.type == "cpu":
            records.append((node.start_time_ns, node.extra_fields.alloc_size))
        elif node.name.startswith("loop step "):
            window[int(node.name.rsplit(" ", 1)[1])] = (node.start_time_ns, node.end_time_ns)
    start, end = window[2][0], window[steps][1]
    running = peak = 0
    for when, size in sorted(records):
        running += size
        if start <= when <= end:
            peak = max(peak, running)
    return peak


def measure(args: argparse.Namespace, device: torch.device, steps: int) -> list[dict]:
    rows = []
    batch = random_batch(args, device, seed=args.seed)
    for name, distill in (("plain", False), ("rgbhs", True)):
        for order, fn in ORDERS.items():
            net, optimizer, hs = build_net(args, device, distill)
            one_step = functools.partial(fn, net, batch, optimizer, FLOAT32, device)
            peak = loop_peak(one_step, steps, device)
            state = tensor_bytes(v for s in optimizer.state.values() for v in s.values())
            grads = sum(p.numel() * p.element_size() for p in net.parameters() if p.requires_grad)
            row = {"mode": args.mode, "batch": args.batch_size, "step": name, "order": order, "grads": grads}
            row["peak"] = peak - state
            if fn is train_step:  # bench_step's measurement of the same step, on the same network
                row["bench_step"] = peak_bytes(one_step, device=device)
            rows.append(row)
            if hs is not None:
                hs.remove()
            del net, optimizer, hs
    return rows


def print_rows(rows: list[dict]) -> None:
    print_table_header(
        "| mode (batch) | step | zero_grad | loop peak, steps 2-N | vs train_step's | bench_step step peak | "
        "one set of gradients | difference / gradients |"
    )
    for row in rows:
        new = next(r for r in rows if (r["mode"], r["step"]) == (row["mode"], row["step"]) and "bench_step" in r)
        bench = human_bytes(row["bench_step"]) if "bench_step" in row else "-"
        print(
            f"| {row['mode']} ({row['batch']}) | {row['step']} | {row['order']} | {human_bytes(row['peak'])} | "
            f"{row['peak'] / new['peak']:.2f}x | {bench} | {human_bytes(row['grads'])} | "
            f"{(row['peak'] - new['peak']) / row['grads']:.2f} |",
            flush=True,
        )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--size", choices=sorted(SIZES), default=None, help="[ms2 on CUDA, small on the CPU]")
    p.add_argument("--modes", nargs="+", choices=("mono", "stereo"), default=["mono", "stereo"])
    p.add_argument("--steps", type=int, default=4, help="steps of each loop; the peak is of steps 2..N [4]")
    p.add_argument("--threads", type=int, default=None, help="CPU threads of torch [torch's default]")
    opts = p.parse_args(argv)
    if opts.steps < 2:
        p.error(
            f"--steps must be >= 2 (step 1 allocates the optimizer state; the peak is of steps 2..N), got {opts.steps}"
        )
    if opts.threads is not None:
        if opts.threads < 1:
            p.error(f"--threads must be >= 1, got {opts.threads}")
        torch.set_num_threads(opts.threads)
    device = torch.device(opts.device)
    size = opts.size or ("ms2" if device.type == "cuda" else "small")
    print(
        f"machine: {machine_description()}"
        + (f"; {torch.cuda.get_device_name(device)}" if device.type == "cuda" else "")
    )
    started = time.perf_counter()
    rows = []
    for mode in opts.modes:
        args = run_args(size, mode, "float32")
        print(
            f"{mode}: --size {size}, batch {args.batch_size}, {opts.steps} steps a loop, fp32 eager, {device}",
            flush=True,
        )
        rows += measure(args, device, opts.steps)
    print_rows(rows)
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
