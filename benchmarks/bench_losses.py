"""Speed and memory of ``correlation_loss`` against the straightforward einsum form of the printed equation.

For each (B, C, H, W) and mode it measures, in the same run, the median forward+backward time, the peak memory of
one forward+backward and the bytes saved for backward, of ``thermo_distill.functional.correlation_loss`` and of the
naive implementation (normalize each channel map, build both Gram matrices with einsum, subtract, square, sum), and
prints the ratios naive / ours. The naive ``positions`` form builds a (B, C, HW, HW) tensor; where that would not fit
in ``--naive-budget-gib`` it runs on fewer channels (same B, H, W) and says so, and ours is measured at that size too.

A second table gives the precision of both float32 forms against the naive form run in float64 on the same inputs,
for a teacher that agrees with the student to a relative 1e-4 after normalization but is ``ratio`` times larger
(real teachers and students differ in token norm by large factors): the relative error of the loss and of the
student's gradient, in both argument orders (the worse one).

    python benchmarks/bench_losses.py                 # the three sizes of the issue, CPU
    python benchmarks/bench_losses.py --device cuda   # on a GPU
    python benchmarks/bench_losses.py --precision-only
    python benchmarks/bench_losses.py --previous /tmp/previous.py  # also time another functional.py's loss

``--previous FILE`` loads the ``correlation_loss`` of another ``functional.py`` (e.g. ``git show
main:thermo_distill/functional.py > /tmp/previous.py``) as a module of its own and adds its median time, in the
same interleaved rounds, the median (and range) of the ratio previous / ours within a round, and its peak memory
to every row. ``--threads 1`` times without OpenMP thread wake-ups (steadier on a shared machine), ``--cpu-time``
by the process's CPU time instead of wall time.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time

import torch

from _measure import (
    human_bytes,
    machine_description,
    peak_bytes,
    print_table_header,
    ratio_cell,
    saved_bytes,
    sync,
)
from thermo_distill.functional import correlation_loss

SIZES = [(2, 768, 16, 40), (8, 384, 16, 40), (2, 768, 32, 80)]
MODES = ("columns", "rows", "positions")
PRECISION_SIZE = (2, 16, 16, 40)
SCALE_RATIOS = (1e-6, 1e-3, 1e-2, 1.0, 3.1, 1e2, 1e3, 1e6)


def naive_correlation(student: torch.Tensor, teacher: torch.Tensor, mode: str) -> torch.Tensor:
    """Eq. 2 as printed (after the per-channel Frobenius normalization), with explicit Gram matrices."""
    s = student / student.flatten(2).norm(dim=-1)[..., None, None]
    t = teacher / teacher.flatten(2).norm(dim=-1)[..., None, None]
    if mode == "columns":
        gram_s, gram_t = torch.einsum("bchw,bchv->bcwv", s, s), torch.einsum("bchw,bchv->bcwv", t, t)
    elif mode == "rows":
        gram_s, gram_t = torch.einsum("bchw,bcgw->bchg", s, s), torch.einsum("bchw,bcgw->bchg", t, t)
    else:
        fs, ft = s.flatten(2), t.flatten(2)
        gram_s, gram_t = torch.einsum("bci,bcj->bcij", fs, fs), torch.einsum("bci,bcj->bcij", ft, ft)
    return (gram_s - gram_t).square().sum(dim=(-2, -1)).mean(dim=1).mean()


def naive_positions_bytes(b: int, c: int, h: int, w: int) -> int:
    # gram_s, gram_t, their difference and its square at (B, C, HW, HW) float32 (measured: 9.4 GiB at (2, 768, 16, 40))
    return 4 * b * c * (h * w) ** 2 * 4


def step_of(fn, student, teacher):
    def step():
        student.grad = None
        fn(student, teacher).backward()

    return step


def memory_of(fn, student, teacher, device):
    peak = peak_bytes(step_of(fn, student, teacher), device=device)
    saved = saved_bytes(lambda: fn(student, teacher), exclude=(student, teacher))
    return peak, saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--naive-budget-gib", type=float, default=16.0, help="largest naive positions run")
    parser.add_argument("--precision-only", action="store_true", help="only the precision table")
    parser.add_argument("--previous", help="a functional.py whose correlation_loss is timed too")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--cpu-time", action="store_true", help="time by the process's CPU time (use --threads 1)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    previous = load_functional(args.previous).correlation_loss if args.previous else None
    device = torch.device(args.device)
    torch.manual_seed(0)
    print(f"machine: {machine_description()}; device {device}")
    precision_table(device)
    if args.precision_only:
        return
    print()
    header = (
        "| (B, C, H, W) | mode | ours ms | naive ms | speed-up | ours peak | naive peak | peak ratio "
        "| ours saved | naive saved | saved ratio |"
    )
    if previous is not None:
        header += " previous ms | previous / ours (range) | previous peak |"
    print_table_header(header)
    for full_size in SIZES:
        for mode in MODES:
            sizes = [full_size]
            if mode == "positions":
                size, budget = full_size, args.naive_budget_gib * 2**30
                while naive_positions_bytes(*size) > budget and size[1] > 1:
                    size = (size[0], size[1] // 2, size[2], size[3])
                if size != full_size and naive_positions_bytes(*size) <= budget:  # (--naive-budget-gib 0: none)
                    sizes = [full_size, size]
            for size in sizes:
                run_naive = mode != "positions" or naive_positions_bytes(*size) <= args.naive_budget_gib * 2**30
                print(row(size, mode, device, args.repeats, run_naive, previous, args.cpu_time), flush=True)


def interleaved_rounds(steps, *, device: torch.device, repeats: int, clock=time.perf_counter) -> dict[str, list[float]]:
    """Seconds of every round per step after one warm-up round; each round runs every step once, in turn.
    ``clock=time.process_time``: CPU time of the process (with one thread, time spent descheduled by other load
    does not count)."""
    times = {name: [] for name in steps}
    for round_index in range(repeats + 1):
        for name, step in steps.items():
            sync(device)
            start = clock()
            step()
            sync(device)
            if round_index:
                times[name].append(clock() - start)
    return times


def load_functional(path: str):
    """Another ``functional.py`` (e.g. the one on main) as a module of its own, ``previous_functional``."""
    spec = importlib.util.spec_from_file_location("previous_functional", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _loss_and_grad(fn, student, teacher):
    student = student.detach().clone().requires_grad_(True)
    value = fn(student, teacher)
    (grad,) = torch.autograd.grad(value, student)
    return value.detach().double(), grad.double()


def precision_table(device: torch.device) -> None:
    """Relative error against the float64 naive form, at a relative difference of 1e-4 and a scale ratio."""
    print(f"precision at {PRECISION_SIZE}, relative difference 1e-4 after normalization, teacher = ratio x student")
    print_table_header(
        "| scale ratio | mode | ours loss error | naive f32 loss error | ours grad error | naive f32 grad error |"
    )
    g = torch.Generator().manual_seed(1)
    base = torch.randn(PRECISION_SIZE, generator=g, dtype=torch.float64)
    other = base + 1e-4 * base.abs().mean() * torch.randn(PRECISION_SIZE, generator=g, dtype=torch.float64)
    for ratio in SCALE_RATIOS:
        for mode in MODES:
            worst = {"ours": [0.0, 0.0], "naive": [0.0, 0.0]}
            pairs = ((base, other * ratio), (other * ratio, base))
            for s64, t64 in pairs:
                s32, t32 = s64.float().to(device), t64.float().to(device)
                s64, t64 = s32.double(), t32.double()  # the float32 inputs, exactly, in float64
                ref_value, ref_grad = _loss_and_grad(lambda a, b: naive_correlation(a, b, mode), s64, t64)  # noqa: B023
                forms = {
                    "ours": lambda a, b: correlation_loss(a, b, mode=mode),  # noqa: B023
                    "naive": lambda a, b: naive_correlation(a, b, mode),  # noqa: B023
                }
                for name, fn in forms.items():
                    value, grad = _loss_and_grad(fn, s32, t32)
                    loss_err = abs(float(value / ref_value) - 1)
                    grad_err = float((grad - ref_grad).norm() / ref_grad.norm())
                    worst[name] = [max(worst[name][0], loss_err), max(worst[name][1], grad_err)]
            cells = [f"{ratio:g}", mode, *(f"{worst[k][i]:.1e}" for i in (0, 1) for k in ("ours", "naive"))]
            cells = [cells[0], cells[1], cells[2], cells[3], cells[4], cells[5]]
            print("| " + " | ".join(cells) + " |", flush=True)


def row(size, mode, device, repeats, run_naive, previous=None, cpu_time=False):
    student = torch.randn(size, device=device, requires_grad=True)
    teacher = student.detach() + 0.1 * torch.randn(size, device=device)
    ours = lambda s, t: correlation_loss(s, t, mode=mode)  # noqa: E731
    naive = lambda s, t: naive_correlation(s, t, mode)  # noqa: E731
    steps = {"ours": step_of(ours, student, teacher)}
    if run_naive:
        steps["naive"] = step_of(naive, student, teacher)
    if previous is not None:
        steps["previous"] = step_of(lambda s, t: previous(s, t, mode=mode), student, teacher)
    rounds = interleaved_rounds(
        steps,
        device=device,
        repeats=repeats if not (run_naive and mode == "positions") else 3,
        clock=time.process_time if cpu_time else time.perf_counter,
    )
    times = {name: statistics.median(values) for name, values in rounds.items()}
    p_ours, s_ours = memory_of(ours, student, teacher, device)
    cells = [f"{size}", mode, f"{times['ours'] * 1e3:.2f}"]
    tail = []
    if previous is not None:  # the ratio within each round: a change of load between rounds cancels out
        ratios = sorted(p / o for p, o in zip(rounds["previous"], rounds["ours"], strict=True))
        p_previous = peak_bytes(steps["previous"], device=device)
        tail = [
            f"{times['previous'] * 1e3:.2f}",
            f"{statistics.median(ratios):.2f}x ({ratios[0]:.2f}-{ratios[-1]:.2f})",
            human_bytes(p_previous),
        ]
    if not run_naive:
        need = human_bytes(naive_positions_bytes(*size))
        cells += [f"not run (needs ~{need})", "-", human_bytes(p_ours), "-", "-", human_bytes(s_ours), "-", "-"]
        return "| " + " | ".join(cells + tail) + " |"
    p_naive, s_naive = memory_of(naive, student, teacher, device)
    with torch.no_grad():
        mismatch = abs(float(ours(student, teacher)) / float(naive(student, teacher)) - 1)
    if mismatch > 1e-4:
        raise RuntimeError(f"ours and naive disagree by {mismatch:.2e} at {size} {mode}")
    cells += [
        f"{times['naive'] * 1e3:.2f}",
        f"{times['naive'] / times['ours']:.1f}x",
        human_bytes(p_ours),
        human_bytes(p_naive),
        ratio_cell(p_naive, p_ours),
        human_bytes(s_ours),
        human_bytes(s_naive),
        ratio_cell(s_naive, s_ours),
    ]
    return "| " + " | ".join(cells + tail) + " |"


if __name__ == "__main__":
    main()
