"""Top-level aten ops, CPU time and peak memory of ``hierarchical_loss`` against its straightforward form.

On a GPU every op the host dispatches is a kernel launch of ~5-10 us, so the number of ops of one forward and
backward is the loss's fixed cost there whatever the map size. This script counts them, at the paper's size by
default (12 layers of ViT-B/16 maps (6, 768, 16, 40) at 256 x 640, a confidence per sample, the default options),
with a ``TorchDispatchMode`` that records every aten op that reaches the dispatcher from Python-level code (the
ops the autograd engine runs for the backward included; ops called inside another op's kernel are not seen). It
counts them for:

- ``ours``: ``thermo_distill.functional.hierarchical_loss``;
- ``straightforward``: the same losses as plainly written: per layer, normalize each channel map, build both Gram
  matrices, subtract, square and sum; max-pool, cosine, log-softmax KL; weight by the confidence and average;
- ``previous`` (with ``--previous FILE``): ``hierarchical_loss`` of another ``functional.py``, e.g. the one on
  ``main`` (``git show main:thermo_distill/functional.py > /tmp/previous.py``), loaded as a module of its own.

It prints, per form and ``corr_mode``: the ops of the forward and of the backward, their total, how many of those
are not views (a view launches nothing), and each total over the straightforward form's, all from the same run. The
``positions`` straightforward form, which builds (B, C, HW, HW) Grams (7.5 GiB a layer here), is counted on
``meta`` tensors (same ops, no memory, no data). Then, unless ``--counts-only``: the median forward+backward time
of each form over interleaved rounds (``columns``, the default mode; wall time, or the process's CPU time with
``--cpu-time``), the median and range of its ratio to ours within a round, and the peak memory of one
forward+backward beyond its inputs (CPU: the profiler's record of every allocation and free; CUDA: the
allocator's peak).

    python bench_ops.py                                  # from benchmarks/, the paper's size on the CPU
    python bench_ops.py --previous /tmp/previous.py --repeats 7
    python bench_ops.py --device cuda
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time
from collections.abc import Callable, Sequence

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from _measure import human_bytes, machine_description, peak_bytes, print_table_header
from bench_losses import interleaved_rounds, load_functional
from thermo_distill.functional import hierarchical_loss

PAPER_SIZE = (6, 768, 16, 40)
LAYERS = 12
MODES = ("columns", "rows", "positions")
LAMBDA_MAP, LAMBDA_COS, LAMBDA_KL, TEMPERATURE = 0.5, 1.0, 0.1, 1.0  # hierarchical_loss's defaults


class OpCounter(TorchDispatchMode):
    """Counts the aten ops dispatched while active, and which of them are views."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: collections.Counter[str] = collections.Counter()
        self.views = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket)] += 1
        self.views += int(func.is_view)
        return func(*args, **(kwargs or {}))


def straightforward_loss(
    student_maps: Sequence[torch.Tensor], teacher_maps: Sequence[torch.Tensor], confidence: torch.Tensor, mode: str
) -> torch.Tensor:
    """Eq. 2, 4-7 and 11-12 as plainly written, one layer at a time, with explicit Gram matrices."""
    per_layer = []
    for s, t in zip(student_maps, teacher_maps, strict=True):
        s_unit = s / s.flatten(2).norm(dim=-1)[..., None, None]
        t_unit = t / t.flatten(2).norm(dim=-1)[..., None, None]
        if mode == "columns":
            gram_s, gram_t = s_unit.transpose(-2, -1) @ s_unit, t_unit.transpose(-2, -1) @ t_unit
        elif mode == "rows":
            gram_s, gram_t = s_unit @ s_unit.transpose(-2, -1), t_unit @ t_unit.transpose(-2, -1)
        else:
            fs, ft = s_unit.flatten(2).unsqueeze(-1), t_unit.flatten(2).unsqueeze(-1)
            gram_s, gram_t = fs @ fs.transpose(-2, -1), ft @ ft.transpose(-2, -1)
        correlation = (gram_s - gram_t).square().sum(dim=(-2, -1)).mean(dim=1)
        s_pooled, t_pooled = s.flatten(2).amax(dim=-1), t.flatten(2).amax(dim=-1)
        cosine = 1 - (s_pooled * t_pooled).sum(dim=-1) / (s_pooled.norm(dim=-1) * t_pooled.norm(dim=-1))
        log_p_t = torch.log_softmax(t_pooled / TEMPERATURE, dim=-1)
        log_p_s = torch.log_softmax(s_pooled / TEMPERATURE, dim=-1)
        kl = (log_p_t.exp() * (log_p_t - log_p_s)).sum(dim=-1)
        per_layer.append(((LAMBDA_MAP * correlation + LAMBDA_COS * cosine + LAMBDA_KL * kl) * confidence).mean())
    return torch.stack(per_layer).mean()


def library_loss(function: Callable) -> Callable:
    def loss(student_maps, teacher_maps, confidence, mode):
        return function(student_maps, teacher_maps, confidence=confidence, corr_mode=mode).loss

    return loss


def make_inputs(size, layers, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    students = [torch.randn(size, generator=g).to(device).requires_grad_(True) for _ in range(layers)]
    teachers = [s.detach() + 0.1 * torch.randn(size, generator=g).to(device) for s in students]  # no grad, as trained
    confidence = torch.rand(size[0], generator=g).to(device)
    return students, teachers, confidence


def count_ops(loss_fn, students, teachers, confidence, mode) -> tuple[int, int, int]:
    """(forward ops, backward ops, of which not views) of one forward and backward, after a warm-up one."""
    step(loss_fn, students, teachers, confidence, mode)
    with OpCounter() as forward:
        loss = loss_fn(students, teachers, confidence, mode)
    with OpCounter() as backward:
        loss.backward()
    for s in students:
        s.grad = None
    total = forward.ops.total() + backward.ops.total()
    return forward.ops.total(), backward.ops.total(), total - forward.views - backward.views


def step(loss_fn, students, teachers, confidence, mode) -> None:
    for s in students:
        s.grad = None
    loss_fn(students, teachers, confidence, mode).backward()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--size", default="x".join(map(str, PAPER_SIZE)), help="B x C x H x W of every layer")
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--previous", help="a functional.py whose hierarchical_loss is measured too")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--counts-only", action="store_true", help="only the op counts")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--cpu-time", action="store_true", help="time by the process's CPU time (use --threads 1)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device, size = torch.device(args.device), tuple(int(v) for v in args.size.split("x"))
    forms = {"ours": library_loss(hierarchical_loss)}
    if args.previous:
        forms["previous"] = library_loss(load_functional(args.previous).hierarchical_loss)
    forms["straightforward"] = straightforward_loss
    print(f"machine: {machine_description()}; device {device}")
    print(f"{args.layers} layers of {size}, confidence weighting, teacher without grad")
    print_table_header(
        "| corr_mode | form | forward ops | backward ops | total | not views | total / straightforward |"
    )
    inputs = make_inputs(size, args.layers, device)
    with torch.no_grad():  # the forms compute the same loss (positions: the straightforward one needs C HW^2 memory)
        for mode in MODES[:2]:
            values = {name: float(fn(*inputs, mode)) for name, fn in forms.items()}
            if any(abs(v / values["straightforward"] - 1) > 1e-4 for v in values.values()):
                raise RuntimeError(f"the forms disagree in {mode} mode: {values}")
    for mode in MODES:
        counts = {}
        for name, fn in forms.items():
            on_meta = mode == "positions" and name == "straightforward"
            counts[name] = count_ops(fn, *(make_inputs(size, args.layers, "meta") if on_meta else inputs), mode)
        base = counts["straightforward"][0] + counts["straightforward"][1]
        for name, (fwd, bwd, not_views) in counts.items():
            note = " (meta)" if mode == "positions" and name == "straightforward" else ""
            cells = [mode, name + note, fwd, bwd, fwd + bwd, not_views, f"{(fwd + bwd) / base:.2f}"]
            print("| " + " | ".join(map(str, cells)) + " |", flush=True)
    if args.counts_only:
        return
    print()
    print(
        f"forward+backward, columns mode, {args.repeats} interleaved rounds: median ms "
        f"({'CPU time' if args.cpu_time else 'wall time'}), and the median (range) of the ratio to ours within a "
        "round; peak beyond the inputs"
    )
    print_table_header("| form | ms | ms / ours (range) | ms / straightforward | peak | peak / straightforward |")
    steps = {name: (lambda fn=fn: step(fn, *inputs, "columns")) for name, fn in forms.items()}
    clock = time.process_time if args.cpu_time else time.perf_counter
    rounds = interleaved_rounds(steps, device=device, repeats=args.repeats, clock=clock)
    peaks = {name: peak_bytes(fn, device=device) for name, fn in steps.items()}
    times = {name: statistics.median(values) for name, values in rounds.items()}
    for name in forms:
        ratios = sorted(t / o for t, o in zip(rounds[name], rounds["ours"], strict=True))
        cells = [
            name,
            f"{times[name] * 1e3:.1f}",
            f"{statistics.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f})",
            f"{times[name] / times['straightforward']:.2f}",
            human_bytes(peaks[name]),
            f"{peaks[name] / peaks['straightforward']:.2f}",
        ]
        print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
