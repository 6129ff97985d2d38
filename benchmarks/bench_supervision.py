"""Overhead of HierarchicalSupervision in a training step, and of a removed wrapper at inference.

The same ViT architecture is teacher and student (separate instances with the same weights). Per model and input
size, interleaved in one run (the order rotates every repeat, so drift and warm-up hit every variant alike):

- ``plain``: a student training step without the wrapper (forward, a stand-in task loss, backward, optimizer step);
- ``teacher``: the teacher's forward alone (eval, no_grad) -- the inherent cost of distillation;
- ``distill``: the same training step with HierarchicalSupervision on every block (student forward with hooks,
  ``hs(rgb)``: teacher forward + alignment loss, backward through both, optimizer step);
- ``inference``: an eval forward of a student whose wrapper was ``remove()``-d, against one that never had it (and
  a second never-wrapped copy as the control, whose ratio shows how precisely the machine can time identical work).

Goals: ``distill <= 1.10 x (plain + teacher)`` at 256 x 640, and ``removed / never <= 1.02`` at inference. The
times printed are medians over rounds; the ratios are medians of the ratio within each round (the variants of a
round run back to back, so a change of machine load between rounds cancels out).

Usage::

    python benchmarks/bench_supervision.py                      # ViT-S/16 and ViT-B/16, 256x640 and 128x320
    python benchmarks/bench_supervision.py --device cuda --repeats 30
    python benchmarks/bench_supervision.py --models vit_small_patch16_dinov3 --sizes 128x320 --repeats 3
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch

from _measure import machine_description, sync
from thermo_distill.supervision import HierarchicalSupervision

TRAIN_GOAL, INFERENCE_GOAL = 1.10, 1.02


def machine(device: torch.device) -> str:
    gpu = f"{torch.cuda.get_device_name(device)}; " if device.type == "cuda" else ""
    return gpu + machine_description()


def timer(device: torch.device) -> Callable[[Callable[[], None]], float]:
    def run(fn: Callable[[], None]) -> float:
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        return time.perf_counter() - start

    return run


def interleaved(variants: dict[str, Callable[[], None]], repeats: int, warmup: int, run) -> dict[str, list[float]]:
    """Seconds of every round per variant; each round runs each variant once, in an order rotated by one."""
    names = list(variants)
    for _ in range(warmup):
        for name in names:
            variants[name]()
    samples: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            samples[name].append(run(variants[name]))
    return samples


def paired_ratio(samples: dict[str, list[float]], num: str, den: tuple[str, ...]) -> float:
    """Median over rounds of ``num / sum(den)`` within a round: load that drifts between rounds cancels out."""
    rounds = zip(samples[num], *(samples[d] for d in den), strict=True)
    return statistics.median(n / sum(ds) for n, *ds in rounds)


def train_times(base: torch.nn.Module, thermal, rgb, args, run) -> dict[str, list[float]]:
    teacher_alone, teacher = copy.deepcopy(base).eval(), copy.deepcopy(base)
    student_plain, student_hs = copy.deepcopy(base).train(), copy.deepcopy(base).train()
    hs = HierarchicalSupervision(teacher, student_hs)  # every block, same width: no projectors
    opt_plain = torch.optim.AdamW(student_plain.parameters(), lr=1e-5)
    opt_hs = torch.optim.AdamW([*student_hs.parameters(), *hs.parameters()], lr=1e-5)

    def plain() -> None:
        loss = student_plain(thermal).square().mean()  # stand-in for the depth loss
        opt_plain.zero_grad(set_to_none=True)
        loss.backward()
        opt_plain.step()

    def teacher_forward() -> None:
        with torch.no_grad():
            teacher_alone(rgb)

    def distill() -> None:
        pred = student_hs(thermal)
        loss = pred.square().mean() + hs(rgb).loss
        opt_hs.zero_grad(set_to_none=True)
        loss.backward()
        opt_hs.step()

    times = interleaved(
        {"plain": plain, "teacher": teacher_forward, "distill": distill}, args.repeats, args.warmup, run
    )
    hs.remove()
    return times


def inference_times(base: torch.nn.Module, thermal, args, run) -> dict[str, list[float]]:
    """A student whose wrapper was removed against one that never had it, same weights; a second one that never
    had it is the control: ``control / never`` is the noise floor of the machine for identical work."""
    removed, never, control = (copy.deepcopy(base).eval() for _ in range(3))
    HierarchicalSupervision(copy.deepcopy(base), removed).remove()
    left = sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in removed.modules())
    if left:
        raise RuntimeError(f"{left} hooks left on the student after remove()")

    def infer(model):
        def fn() -> None:
            with torch.no_grad():
                model(thermal)

        return fn

    variants = {"removed": infer(removed), "never": infer(never), "control": infer(control)}
    return interleaved(variants, args.inference_repeats, args.warmup, run)


def bench(model_name: str, size: tuple[int, int], args: argparse.Namespace, device: torch.device) -> dict:
    import timm

    torch.manual_seed(0)
    base = timm.create_model(model_name, pretrained=False, num_classes=0).to(device)
    gen = torch.Generator(device="cpu").manual_seed(1)
    thermal = torch.rand(args.batch, 3, *size, generator=gen).to(device)
    rgb = (torch.rand(args.batch, 3, *size, generator=gen) * 255).to(device)
    run = timer(device)
    train = train_times(base, thermal, rgb, args, run)
    inference = inference_times(base, thermal, args, run)
    ms = {name: statistics.median(values) * 1e3 for name, values in {**train, **inference}.items()}
    return {
        "model": model_name,
        "size": f"{size[0]}x{size[1]}",
        **ms,
        "train_ratio": paired_ratio(train, "distill", ("plain", "teacher")),
        "hs_extra_ms": ms["distill"] - ms["plain"] - ms["teacher"],
        "inference_ratio": paired_ratio(inference, "removed", ("never",)),
        "control_ratio": paired_ratio(inference, "control", ("never",)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["vit_small_patch16_dinov3", "vit_base_patch16_dinov3"])
    parser.add_argument("--sizes", nargs="+", default=["256x640", "128x320"], help="HxW input sizes")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7, help="interleaved rounds of the training variants")
    parser.add_argument("--inference-repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]

    print(f"machine: {machine(device)}")
    print(f"batch {args.batch}, {args.repeats} interleaved repeats (training), {args.inference_repeats} (inference)")
    header = (
        "| model | input | plain step ms | teacher fwd ms | distill step ms | distill / (plain + teacher) "
        "| HS extra ms | infer removed ms | infer never ms | removed / never | control / never |"
    )
    print(header)
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    failures = []
    for model_name in args.models:
        for size in sizes:
            r = bench(model_name, size, args, device)
            print(
                f"| {r['model']} | {r['size']} | {r['plain']:.1f} | {r['teacher']:.1f} | {r['distill']:.1f} "
                f"| {r['train_ratio']:.3f} | {r['hs_extra_ms']:.1f} | {r['removed']:.1f} | {r['never']:.1f} "
                f"| {r['inference_ratio']:.3f} | {r['control_ratio']:.3f} |",
                flush=True,
            )
            if r["size"] == "256x640" and r["train_ratio"] > TRAIN_GOAL:
                failures.append(f"{r['model']} {r['size']}: distill ratio {r['train_ratio']:.3f} > {TRAIN_GOAL}")
            if r["inference_ratio"] > INFERENCE_GOAL:
                failures.append(
                    f"{r['model']} {r['size']}: inference ratio {r['inference_ratio']:.3f} > {INFERENCE_GOAL}"
                )
    print(f"goals: distill <= {TRAIN_GOAL} x (plain + teacher) at 256x640; removed / never <= {INFERENCE_GOAL}")
    print("all goals met" if not failures else "goals missed: " + "; ".join(failures))


if __name__ == "__main__":
    main()
