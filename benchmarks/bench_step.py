"""One training step of MSCRF and of RGB-HS at MS^2 size: eager against ``torch.compile``, float32 against bf16.

The step is ``train_ms2.py``'s own: the networks come from ``rgbhs.build`` (``build_student``, ``build_teacher``,
``build_supervision``, ``TrainNet``) with the flags of a real run, and one step is the loop's function
``rgbhs.step.train_step``: ``TrainNet`` forward under ``rgbhs.build.autocast``, backward, AdamW step, gradients
freed. Per mode (mono at the paper's batch 6, stereo at batch 4) and in
one process, every variant of

- ``plain``: the MSCRF student with its depth loss (the baseline, no teacher), or ``rgbhs``: the same student with
  the frozen teacher and the hierarchical supervision on every block (teacher forward + alignment loss + its
  backward on top);
- ``eager``, or ``compiled``: ``torch.compile`` (inductor) of the whole ``TrainNet`` forward (student, teacher,
  alignment loss; backward by AOT autograd; the optimizer step stays eager);
- ``fp32``, or ``bf16``: autocast in bfloat16 (``--amp bf16``; losses in float32 either way),

runs in interleaved rounds (each round runs every variant once, in an order rotated by one each round, so that a
change of the machine's load falls on all alike). Printed per variant: ms a step (median over rounds), images a
second (a stereo pair counts as one image), the peak memory of a step beyond what was live before it (CUDA:
``max_memory_allocated``; CPU: the profiler's record of its allocations and frees; ``_measure.peak_bytes``), what
the variant holds between steps ("resident": weights, the frozen teacher, optimizer state, the batch), the step
time as a ratio of the plain fp32 eager step (median of the ratio within each round)
and, for ``rgbhs``, the alignment's share of the step: ``1 - plain / rgbhs`` of the same execution and precision
(median within rounds): what the teacher forward, the loss and its backward (and the projectors' update) add.
The first (compiling) call of each variant is timed apart ("first step"); then every compiled variant's losses
are checked against the eager ones on the same weights and batch (1e-4 relative in fp32, 2e-2 in bf16).

Sizes (``--size``): ``ms2`` is the paper's: ViT-B/16 student and teacher (``vit_base_patch16_dinov3``, preset
``vit_b``) at 256 x 640, max disparity 192; ``small`` is the ``tiny`` preset (a 4-block 64-wide ViT/16, decoder
dims 64/64/32/32, teacher of the same architecture) at 64 x 160, max disparity 32, the same batch sizes: it fits a
CPU of 2 cores (its eager variants, both modes, ran in about a minute with ``--threads 1``; inductor's first
compiles of the mono fp32 pair did not finish in 5 minutes there: use ``--no-compile`` on such a machine, or
``--compile-backend aot_eager`` to check the compiled path). The default is ``ms2`` on CUDA, ``small`` on the
CPU. Weights are random (no download).

Usage::

    python benchmarks/bench_step.py                          # CPU: --size small; CUDA: --size ms2
    python benchmarks/bench_step.py --device cuda --repeats 20
    python benchmarks/bench_step.py --no-compile --threads 1         # a shared CPU (docs/benchmarks.md's run)
    python benchmarks/bench_step.py --modes mono --compile-backend aot_eager --repeats 1
    torchrun --nproc_per_node=8 benchmarks/bench_step.py --no-compile --teacher-dtype bfloat16 --shard-teacher
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
from typing import Any

import torch

import _examples  # noqa: F401  (puts examples/ on sys.path for rgbhs)
from _measure import human_bytes, machine_description, peak_bytes, print_table_header
from bench_supervision import interleaved, paired_ratio, timer
from rgbhs import build, cli
from rgbhs.data.transforms import normalize_rgb
from rgbhs.step import train_step

SIZES: dict[str, list[str]] = {
    "ms2": ["--backbone", "vit_base_patch16_dinov3", "--preset", "vit_b", "--img-size", "256", "640"],
    "small": ["--backbone", "vit_small_patch16_dinov3", "--preset", "tiny", "--img-size", "64", "160"],
}
MAX_DISP = {"ms2": 192, "small": 32}
REFERENCE = ("plain", "eager", "fp32")


def run_args(size: str, mode: str, teacher_dtype: str, extra: list[str] | None = None) -> argparse.Namespace:
    """The resolved flags of a train_ms2 run of this size and mode (its batch size is the paper's); ``extra``: more
    train_ms2 flags (--teacher-backbone, --shard-teacher)."""
    with tempfile.TemporaryDirectory() as root:  # --data-root must exist; nothing is read from it
        argv = ["--data-root", root, "--mode", mode, *SIZES[size], "--max-disp", str(MAX_DISP[size]), *(extra or [])]
        return cli.resolve_args(cli.build_parser().parse_args([*argv, "--teacher-dtype", teacher_dtype]))


def random_batch(args: argparse.Namespace, device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch shaped as the MS^2 loader's: normalized thermal and RGB images, confidences, depth in metres (with
    baseline and fx so that every disparity lies inside ``max_disp``)."""
    g = torch.Generator().manual_seed(seed)
    b, (h, w) = args.batch_size, args.img_size
    views = ("", "_right") if args.mode == "stereo" else ("",)
    batch = {}
    for view in views:
        batch["thermal" + view] = torch.randn(b, 3, h, w, generator=g)
        batch["rgb" + view] = normalize_rgb(255.0 * torch.rand(b, 3, h, w, generator=g))  # as the reader's
        batch["confidence" + view] = torch.rand(b, generator=g)
    batch["depth"] = 2.0 + 48.0 * torch.rand(b, 1, h, w, generator=g)
    if args.mode == "stereo":  # disparity = baseline * fx / depth <= 0.3 * 0.4 w / 2 m = 0.06 w < max_disp
        batch["baseline"] = torch.full((b,), 0.3)
        batch["fx"] = torch.full((b,), 0.4 * w)
    return {k: v.to(device) for k, v in batch.items()}


def tensor_bytes(tensors: Any) -> int:
    seen: dict[int, int] = {}
    for t in tensors:
        if isinstance(t, torch.Tensor):
            t = t.to_local() if hasattr(t, "to_local") else t  # an FSDP2 shard (DTensor): what this rank holds
            seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
    return sum(seen.values())


class Variant:
    """One way of running the step: a network (eager or compiled), its optimizer, the autocast flags; ``held`` are
    the tensors it keeps between steps besides the optimizer state (weights, the frozen teacher's, the batch)."""

    def __init__(self, net, optimizer: torch.optim.Optimizer, amp: str, batch: dict, held: list, device) -> None:
        self.net, self.optimizer, self.batch, self.held, self.device = net, optimizer, batch, held, device
        self.amp_args = argparse.Namespace(amp="bf16" if amp == "bf16" else "off")

    def resident_bytes(self) -> int:
        state = [v for s in self.optimizer.state.values() for v in s.values()]
        return tensor_bytes([*self.held, *state, *self.batch.values()])

    def __call__(self) -> None:
        # the loop's step: it frees the gradients before its forward and at its end, so between steps only what
        # resident_bytes counts is held
        train_step(self.net, self.batch, self.optimizer, self.amp_args, self.device)


def build_variants(
    args: argparse.Namespace, device: torch.device, backend: str | None, precisions: list[str]
) -> dict[tuple, Variant]:
    """Every (step, execution, precision) of one mode. Plain and RGB-HS students start from the same weights;
    eager and compiled, fp32 and bf16 variants share the modules (compiled modules read the same parameters).
    ``backend``: torch.compile's backend of the compiled variants (None: no compiled variants)."""
    torch.manual_seed(args.seed)
    stereo = args.mode == "stereo"
    student_plain = build.build_student(args).to(device)
    student_hs = copy.deepcopy(student_plain)
    teacher = build.build_teacher(args, student_hs.config).to(device)
    if args.shard_teacher:  # under torchrun: FSDP2 over the ranks, as train_ms2.py --shard-teacher
        teacher = build.shard_teacher(args, teacher, device)
    hs = build.build_supervision(args, teacher, student_hs).to(device)
    nets = {"plain": build.TrainNet(student_plain, None, stereo), "rgbhs": build.TrainNet(student_hs, hs, stereo)}
    held = {"plain": list(student_plain.parameters()), "rgbhs": [*nets["rgbhs"].parameters(), *teacher.parameters()]}
    batch = random_batch(args, device, seed=args.seed)
    variants = {}
    for step, net in nets.items():
        net.train()
        # lr 1e-7: the weights hardly move over the benchmark's steps (a timing, not a training)
        optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-7)
        executions = {"eager": net}
        if backend is not None:
            executions["compiled"] = torch.compile(net, backend=backend)
        for execution, module in executions.items():
            for amp in precisions:
                variants[(step, execution, amp)] = Variant(module, optimizer, amp, batch, held[step], device)
    return variants


# Compiled against eager losses, same weights and batch: float32 to this relative difference, bf16 (whose rounding
# differs between fused and unfused kernels) to a looser one.
COMPILED_TOLERANCE = {"fp32": 1e-4, "bf16": 2e-2}


def check_compiled(variants: dict[tuple, Variant]) -> list[str]:
    """Every loss of each compiled variant's forward against the eager one's (the same modules, weights and batch),
    before anything is timed. Raises when one differs by more than :data:`COMPILED_TOLERANCE`."""
    lines = []
    for (step, execution, precision), variant in variants.items():
        if execution != "compiled":
            continue
        eager = variants[(step, "eager", precision)]
        with build.autocast(variant.amp_args, variant.device):
            want = {k: float(v.detach()) for k, v in eager.net(variant.batch).items()}
            got = {k: float(v.detach()) for k, v in variant.net(variant.batch).items()}
        worst = max(abs(got[k] - want[k]) / max(abs(want[k]), 1e-12) for k in want)
        if not worst <= COMPILED_TOLERANCE[precision]:
            raise RuntimeError(f"{step} {precision}: compiled losses {got} differ from eager {want} (rel {worst:.2g})")
        lines.append(f"{step} {precision}: compiled and eager losses agree (largest relative difference {worst:.1e})")
    return lines


def measure_mode(args: argparse.Namespace, device: torch.device, opts: argparse.Namespace) -> list[dict[str, Any]]:
    # Dynamo does not guard module hooks by default: the plain student's compiled graph (no hooks) would then serve
    # the wrapped student of the same class too, and the wrapper would capture nothing. Guard them; and start each
    # mode with empty caches (eight graphs a code object at most, else dynamo falls back to eager).
    torch._dynamo.config.skip_nnmodule_hook_guards = False
    torch._dynamo.reset()
    backend = None if opts.no_compile else opts.compile_backend
    variants = build_variants(args, device, backend, precisions=opts.precisions)
    run = timer(device)
    first = {}
    for key, variant in variants.items():  # the first call compiles (compiled variants) and allocates state
        first[key] = run(variant)
    for line in check_compiled(variants):
        print(line, flush=True)
    samples = interleaved({" ".join(k): v for k, v in variants.items()}, opts.repeats, opts.warmup, run)
    reference = " ".join(REFERENCE)
    rows = []
    for key, variant in variants.items():
        name = " ".join(key)
        step_s = statistics.median(samples[name])
        peak = peak_bytes(variant, device=device)  # beyond all that is live (every variant's modules are)
        row = {
            "mode": args.mode,
            "batch": args.batch_size,
            "step": key[0],
            "execution": key[1],
            "precision": key[2],
            "first_s": first[key],
            "ms": step_s * 1e3,
            "images_s": args.batch_size / step_s,
            "resident": variant.resident_bytes(),
            "peak": peak,
            "vs_reference": paired_ratio(samples, name, (reference,)),
            "align_share": None,
        }
        if key[0] == "rgbhs":
            plain = " ".join(("plain", *key[1:]))
            row["align_share"] = 1.0 - 1.0 / paired_ratio(samples, name, (plain,))
        rows.append(row)
    for row in rows:
        ref = next(r for r in rows if (r["step"], r["execution"], r["precision"]) == REFERENCE)
        row["peak_vs_reference"] = row["peak"] / ref["peak"] if ref["peak"] else float("nan")
    return rows


def print_rows(rows: list[dict[str, Any]]) -> None:
    print_table_header(
        "| mode (batch) | step | execution | precision | ms / step | images / s | vs plain fp32 eager | "
        "alignment share | step peak | peak vs plain fp32 eager | resident | first step s |"
    )
    for r in rows:
        share = "-" if r["align_share"] is None else f"{100 * r['align_share']:.0f} %"
        print(
            f"| {r['mode']} ({r['batch']}) | {r['step']} | {r['execution']} | {r['precision']} | {r['ms']:.1f} | "
            f"{r['images_s']:.2f} | {r['vs_reference']:.2f}x | {share} | {human_bytes(r['peak'])} | "
            f"{r['peak_vs_reference']:.2f}x | {human_bytes(r['resident'])} | {r['first_s']:.1f} |",
            flush=True,
        )


def describe(device: torch.device) -> str:
    gpu = ""
    if device.type == "cuda":
        gpu = (
            f"{torch.cuda.get_device_name(device)} (TF32 matmul {torch.backends.cuda.matmul.allow_tf32}, "
            f"cuDNN TF32 {torch.backends.cudnn.allow_tf32}); "
        )
    return gpu + machine_description()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--size", choices=sorted(SIZES), default=None, help="[ms2 on CUDA, small on the CPU]")
    p.add_argument("--modes", nargs="+", choices=("mono", "stereo"), default=["mono", "stereo"])
    p.add_argument("--repeats", type=int, default=None, help="timed rounds [5 on the CPU, 20 on CUDA]")
    p.add_argument("--warmup", type=int, default=2, help="untimed rounds after the first call [2]")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads of torch [torch's default]; on a machine shared with other jobs 1 gives steadier times: "
        "two threads that wait on each other at every parallel region slow down many-fold when one is descheduled",
    )
    p.add_argument("--no-compile", action="store_true", help="eager variants only")
    p.add_argument(
        "--compile-backend",
        default="inductor",
        help="torch.compile backend of the compiled variants [inductor]; aot_eager (no code generation, so no speed-up "
        "to expect) checks the compiled path in a minute where inductor's compiles would take far longer",
    )
    p.add_argument("--precisions", nargs="+", choices=("fp32", "bf16"), default=["fp32", "bf16"], help="[fp32 bf16]")
    p.add_argument("--teacher-dtype", choices=("float32", "bfloat16", "float16"), default="float32", help="[float32]")
    p.add_argument("--teacher-backbone", default=None, help="timm teacher, e.g. vit_7b_patch16_dinov3 [the student's]")
    p.add_argument(
        "--shard-teacher",
        action="store_true",
        help="under torchrun: the teacher sharded over the ranks with FSDP2 (train_ms2.py --shard-teacher); every rank "
        "runs the same steps, rank 0 prints; peak memory is per GPU",
    )
    opts = p.parse_args(argv)
    if "fp32" not in opts.precisions:
        p.error("--precisions must include fp32 (the reference is the plain fp32 eager step)")
    device = torch.device(opts.device)
    if opts.shard_teacher or int(os.environ.get("WORLD_SIZE", "1")) > 1:
        from rgbhs.runtime import init_runtime

        rt = init_runtime()  # torchrun: the process group (NCCL on GPUs), this rank's device
        device = rt.device
        if rt.rank != 0:  # the other ranks run the same steps (the teacher's all-gathers are collectives), silently
            sys.stdout = open(os.devnull, "w")  # closed at exit
    extra = [*(["--teacher-backbone", opts.teacher_backbone] if opts.teacher_backbone else [])]
    extra += ["--shard-teacher"] if opts.shard_teacher else []
    if opts.threads is not None:
        if opts.threads < 1:
            p.error(f"--threads must be >= 1, got {opts.threads}")
        torch.set_num_threads(opts.threads)
    size = opts.size or ("ms2" if device.type == "cuda" else "small")
    opts.repeats = opts.repeats or (20 if device.type == "cuda" else 5)
    if opts.repeats < 1 or opts.warmup < 0:
        raise SystemExit(f"--repeats must be >= 1 and --warmup >= 0, got {opts.repeats} and {opts.warmup}")
    print(f"machine: {describe(device)}")
    started = time.perf_counter()
    all_rows = []
    for mode in opts.modes:
        args = run_args(size, mode, opts.teacher_dtype, extra)
        h, w = args.img_size
        print(
            f"\n{mode}: --size {size}: student {args.backbone} preset {args.preset}, teacher {args.teacher_backbone}, "
            f"{h}x{w}, batch {args.batch_size}, teacher {opts.teacher_dtype}"
            + (" sharded over the ranks (FSDP2)" if opts.shard_teacher else "")
            + f", {opts.repeats} rounds after "
            f"{opts.warmup} warm-up, on {device}, "
            + ("eager only" if opts.no_compile else f"compiled: torch.compile(backend={opts.compile_backend!r})"),
            flush=True,
        )
        rows = measure_mode(args, device, opts)
        print_rows(rows)
        all_rows += rows
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
