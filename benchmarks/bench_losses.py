"""Speed and memory of ``correlation_loss`` against the straightforward einsum form of the printed equation.

For each (B, C, H, W) and mode it measures, in the same run, the median forward+backward time, the peak memory of
one forward+backward and the bytes saved for backward, of ``thermo_distill.functional.correlation_loss`` and of the
naive implementation (normalize each channel map, build both Gram matrices with einsum, subtract, square, sum), and
prints the ratios naive / ours. The naive ``positions`` form builds a (B, C, HW, HW) tensor; where that would not fit
in ``--naive-budget-gib`` it runs on fewer channels (same B, H, W) and says so, and ours is measured at that size too.

    python benchmarks/bench_losses.py                 # the three sizes of the issue, CPU
    python benchmarks/bench_losses.py --device cuda   # on a GPU
"""

from __future__ import annotations

import argparse

import torch
from _measure import (
    human_bytes,
    interleaved_medians,
    machine_description,
    peak_bytes,
    print_table_header,
    ratio_cell,
    saved_bytes,
)

from thermo_distill.functional import correlation_loss

SIZES = [(2, 768, 16, 40), (8, 384, 16, 40), (2, 768, 32, 80)]
MODES = ("columns", "rows", "positions")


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
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    print(f"machine: {machine_description()}; device {device}")
    header = (
        "| (B, C, H, W) | mode | ours ms | naive ms | speed-up | ours peak | naive peak | peak ratio "
        "| ours saved | naive saved | saved ratio |"
    )
    print_table_header(header)
    for full_size in SIZES:
        for mode in MODES:
            sizes = [full_size]
            if mode == "positions":
                size, budget = full_size, args.naive_budget_gib * 2**30
                while naive_positions_bytes(*size) > budget and size[1] > 1:
                    size = (size[0], size[1] // 2, size[2], size[3])
                if size != full_size:
                    sizes = [full_size, size]
            for size in sizes:
                run_naive = mode != "positions" or naive_positions_bytes(*size) <= args.naive_budget_gib * 2**30
                print(row(size, mode, device, args.repeats, run_naive), flush=True)


def row(size, mode, device, repeats, run_naive):
    student = torch.randn(size, device=device, requires_grad=True)
    teacher = student.detach() + 0.1 * torch.randn(size, device=device)
    ours = lambda s, t: correlation_loss(s, t, mode=mode)  # noqa: E731
    naive = lambda s, t: naive_correlation(s, t, mode)  # noqa: E731
    steps = {"ours": step_of(ours, student, teacher)}
    if run_naive:
        steps["naive"] = step_of(naive, student, teacher)
    times = interleaved_medians(steps, device=device, repeats=repeats if mode != "positions" else 3, warmup=1)
    p_ours, s_ours = memory_of(ours, student, teacher, device)
    cells = [f"{size}", mode, f"{times['ours'] * 1e3:.2f}"]
    if not run_naive:
        need = human_bytes(naive_positions_bytes(*size))
        cells += [f"not run (needs ~{need})", "-", human_bytes(p_ours), "-", "-", human_bytes(s_ours), "-", "-"]
        return "| " + " | ".join(cells) + " |"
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
    return "| " + " | ".join(cells) + " |"


if __name__ == "__main__":
    main()
