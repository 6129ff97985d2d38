"""Memory and time of the stereo L1 cost volume's backward, against autograd through the plain loop.

``examples/mscrf.py``'s ``build_cost_volume`` uses a custom autograd function when its inputs need a gradient: the
forward is the plain per-disparity loop (``_l1_cost_volume``), and the backward recomputes one disparity plane at a
time, so autograd keeps the two feature maps instead of one ``|difference|`` map per disparity. For each size (the
decoder batch is 2 x the stereo batch: the stereo and the left-left path run together) it measures, in the same
run, the median forward+backward time, the peak memory of one forward+backward and the bytes saved for backward
(beyond the inputs), of both, and prints the ratios plain / ours. It checks that the volumes and gradients agree first.

    python bench_cost_volume.py                  # run from benchmarks/; CPU
    python bench_cost_volume.py --device cuda
"""

from __future__ import annotations

import argparse

import torch

import _examples  # noqa: F401  (examples/ on sys.path: the rgbhs package)
from _measure import (
    human_bytes,
    interleaved_medians,
    machine_description,
    peak_bytes,
    print_table_header,
    ratio_cell,
    saved_bytes,
)
from rgbhs.models.stereo import _l1_cost_volume, build_cost_volume

# (B, C, H, W, bins): the vit_b stereo defaults at 256 x 640, batch 4 (decoder batch 8; stem dims 32, 32, 48),
# and the --synthetic run at 64 x 160, batch 8 (decoder batch 16; stem dims 16, 16, 24; max_disp 32).
SIZES = {
    "MS^2 fine (stride 2)": (8, 32, 128, 320, 96),
    "MS^2 1/4": (8, 32, 64, 160, 48),
    "MS^2 1/8": (8, 48, 32, 80, 24),
    "synthetic fine (stride 2)": (16, 16, 32, 80, 16),
    "synthetic 1/4": (16, 16, 16, 40, 8),
}


def step_of(fn, left, right, weight):
    def step():
        left.grad = right.grad = None
        (fn(left, right) * weight).sum().backward()

    return step


def row(name, size, device, repeats):
    b, c, h, w, bins = size
    left = torch.randn(b, c, h, w, device=device, requires_grad=True)
    right = torch.randn(b, c, h, w, device=device, requires_grad=True)
    weight = torch.randn(b, bins, h, w, device=device)  # a loss that weighs every cost differently
    ours = lambda x, y: build_cost_volume(x, y, bins)  # noqa: E731
    plain = lambda x, y: _l1_cost_volume(x, y, bins)  # noqa: E731
    grads = {}
    for label, fn in (("ours", ours), ("plain", plain)):
        step_of(fn, left, right, weight)()
        grads[label] = (left.grad.clone(), right.grad.clone())
    for got, want in zip(grads["ours"], grads["plain"], strict=True):
        torch.testing.assert_close(got, want)  # the same terms, summed in another order
    steps = {"ours": step_of(ours, left, right, weight), "plain": step_of(plain, left, right, weight)}
    times = interleaved_medians(steps, device=device, repeats=repeats, warmup=1)
    cells = [name, f"{size[:4]}", str(bins), f"{times['ours'] * 1e3:.1f}", f"{times['plain'] * 1e3:.1f}"]
    cells.append(f"{times['plain'] / times['ours']:.2f}x")
    with torch.no_grad():
        torch.testing.assert_close(ours(left, right), plain(left, right), rtol=0, atol=0)
    memory = {}
    for label, fn in (("ours", ours), ("plain", plain)):
        peak = peak_bytes(steps[label], device=device)
        memory[label] = (peak, saved_bytes(lambda fn=fn: fn(left, right), exclude=(left, right)))
    for i in range(2):
        cells += [human_bytes(memory["ours"][i]), human_bytes(memory["plain"][i])]
        cells.append(ratio_cell(memory["plain"][i], memory["ours"][i]))
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    print(f"machine: {machine_description()}; device {device}")
    header = (
        "| volume | (B, C, H, W) | bins | ours ms | plain ms | speed-up | ours peak | plain peak "
        "| peak ratio | ours saved | plain saved | saved ratio |"
    )
    print_table_header(header)
    for name, size in SIZES.items():
        print(row(name, size, device, args.repeats), flush=True)


if __name__ == "__main__":
    main()
