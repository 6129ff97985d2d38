"""The paper's ablations (Tables 3-5 and the data-limited regime) on the synthetic MS^2, mono; protocol and results
in docs/proxy_study.md.

Every condition starts from the same RGB teacher (``examples/pretrain_teacher.py``, shared with
``train_ms2.py --synthetic`` through its cache) and, per seed, from the same synthetic tree and the same student
initialization (the decoder's random init of that seed; the encoder from the teacher's weights except in A):

- A: student encoder from random weights, no teacher; B: encoder from the teacher, no distillation (Table 3);
- C / D / E: B + map-level only / latent-level only / both, no verification (Table 4);
- F: B + both + verification ``weight`` (Table 5, the Table 1 row); G: ``scale_student``; H: ``scale_teacher``;
- B and F with 1/4 and 1/2 of the thermal training images (every 4th / 2nd frame of every sequence), same steps.

A seed changes the thermal tree, the initialization of everything that is not the teacher, and the batch order.
Each run trains ``--steps`` AdamW steps (cosine to 0), tests the final weights on Day / Night / Rain, and records
the alignment diagnostics: the loss terms early and late, the gradient norm of the alignment and of the depth term
per student block, the linear CKA and cosine between student (thermal) and teacher (RGB) block maps per test set,
and the RGB confidence per test set. Results go to ``<out>/results.json`` run by run (a rerun skips the runs already
there), then ``<out>/tables.md`` and ``<out>/absrel.png``.

    python benchmarks/proxy_study.py --out runs/proxy_study            # the study (resumable; 36 runs, 57 min measured)
    python benchmarks/proxy_study.py --out runs/proxy_study --report   # tables and figure from results.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

if __name__ == "__main__":
    os.environ.setdefault("GOMP_SPINCOUNT", "1000")  # see examples/train_ms2.py

import torch
from torch import Tensor, nn
from torch.utils.data import DistributedSampler, Subset

import _examples  # noqa: F401  (examples/ on sys.path: the rgbhs package)
from _study import load_results, mean_std, parse_conditions, save_json, sign_rule
from rgbhs import build, cli, runtime
from rgbhs import config as run_config
from rgbhs import evaluate as evaluation
from rgbhs.data import loader as data_loader
from rgbhs.models.mscrf import build_mscrf
from rgbhs.step import train_step
from rgbhs.synthetic import prepare
from rgbhs.synthetic import teacher as pretraining
from thermo_distill.weights import load_encoder_weights

__all__ = ["CONDITIONS", "FRACTION_CONDITIONS", "linear_cka", "main", "merge_results", "report", "run_study"]

# The study's step runs in float32 (no autocast), whatever --amp would resolve to on the host.
FLOAT32 = argparse.Namespace(amp="off")

# name -> (description, encoder init, train_ms2 flags)
CONDITIONS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "A": ("random init, no teacher", "random", ("--no-distill",)),
    "B": ("teacher init, no distillation (T3: MSCRF + DINOv3)", "teacher", ("--no-distill",)),
    "C": ("B + map-level only (T4)", "teacher", ("--verification", "none", "--no-latent")),
    "D": ("B + latent-level only (T4)", "teacher", ("--verification", "none", "--no-map")),
    "E": ("B + map + latent, no verification (T4/T5)", "teacher", ("--verification", "none")),
    "F": ("B + map + latent + verification weight (T5/T1)", "teacher", ("--verification", "weight")),
    "G": ("B + map + latent + verification scale_student", "teacher", ("--verification", "scale_student")),
    "H": ("B + map + latent + verification scale_teacher", "teacher", ("--verification", "scale_teacher")),
}
FRACTION_CONDITIONS = ("B", "F")
SPLITS = ("test_day", "test_night", "test_rainy", "avg")
SPLIT_NAMES = {"test_day": "Day", "test_night": "Night", "test_rainy": "Rain", "avg": "Avg"}
METRICS = (("abs_rel", "AbsRel", True), ("rmse", "RMSE", True), ("delta1", "d1", False))  # lower is better?


def run_key(condition: str, fraction: float, seed: int) -> str:
    return f"{condition}@{fraction:g}/seed{seed}"


# ------------------------------------------------------------------------------------------------ measurements
def linear_cka(x: Tensor, y: Tensor) -> float:
    """Linear CKA of two representations of the same n samples: x (n, c), y (n, d) -> [0, 1] (Kornblith et al.).

    Example:
        >>> x = torch.randn(100, 8, dtype=torch.float64)
        >>> round(linear_cka(x, 3.0 * x @ torch.linalg.qr(torch.randn(8, 8, dtype=torch.float64))[0]), 6)
        1.0
    """
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise ValueError(f"expected (n, c) and (n, d) with the same n, got {tuple(x.shape)} and {tuple(y.shape)}")
    x = x.double() - x.double().mean(0)
    y = y.double() - y.double().mean(0)
    cross = (y.T @ x).square().sum()
    denom = (x.T @ x).square().sum().sqrt() * (y.T @ y).square().sum().sqrt()
    return float(cross / denom) if float(denom) > 0 else float("nan")


@torch.no_grad()
def block_maps(encoder: nn.Module, x: Tensor) -> list[Tensor]:
    """(B, C, h, w) patch maps of every block (prefix tokens removed), as the supervision's hooks see them."""
    encoder.eval()
    indices = list(range(len(encoder.blocks)))
    return list(encoder.forward_intermediates(x, indices=indices, output_fmt="NCHW", intermediates_only=True))


def alignment(student: nn.Module, teacher: nn.Module, tests: Mapping[str, Mapping[str, Tensor]]) -> dict[str, Any]:
    """Per test set: linear CKA and mean per-position cosine between student(thermal) and teacher(RGB) block maps
    (one value per block), and the mean RGB luminance confidence."""
    out: dict[str, Any] = {}
    for split, data in tests.items():
        s_maps, t_maps = block_maps(student, data["thermal"]), block_maps(teacher, data["rgb"])
        cka, cos = [], []
        for s, t in zip(s_maps, t_maps, strict=True):
            s_tok, t_tok = s.flatten(2).transpose(1, 2).flatten(0, 1), t.flatten(2).transpose(1, 2).flatten(0, 1)
            cka.append(linear_cka(s_tok, t_tok))
            cos.append(float(nn.functional.cosine_similarity(s_tok.double(), t_tok.double(), dim=1).mean()))
        out[split] = {"cka": cka, "cosine": cos, "confidence": float(data["confidence"].mean())}
    return out


def _grad_norms(loss: Tensor, blocks: Sequence[nn.Module]) -> list[float]:
    params = [[p for p in b.parameters() if p.requires_grad] for b in blocks]
    flat = [p for group in params for p in group]
    grads = torch.autograd.grad(loss, flat, retain_graph=True, allow_unused=True)
    norms, i = [], 0
    for group in params:
        g = [x for x in grads[i : i + len(group)] if x is not None]
        i += len(group)
        norms.append(float(torch.sqrt(sum(x.double().square().sum() for x in g))) if g else 0.0)
    return norms


# ------------------------------------------------------------------------------------------------ one run
def _args(
    root: Path, protocol: Mapping[str, Any], seed: int, flags: Sequence[str], teacher: Path
) -> argparse.Namespace:
    h, w = protocol["img_size"]
    argv = [
        "--synthetic",
        "--data-root",
        str(root),
        "--img-size",
        str(h),
        str(w),
        "--batch-size",
        str(protocol["batch_size"]),
        "--lr",
        str(protocol["lr"]),
        "--seed",
        str(seed),
        "--workers",
        "0",
        "--num-vis",
        "0",
        "--teacher-weights",
        str(teacher),
        *flags,
    ]
    return cli.resolve_args(cli.build_parser().parse_args(argv))


def train_one(
    condition: str,
    fraction: float,
    seed: int,
    *,
    root: Path,
    protocol: Mapping[str, Any],
    teacher_path: Path,
    init_state: Mapping[str, Tensor],
    tests: Mapping[str, Mapping[str, Tensor]],
    rt: runtime.Runtime,
) -> dict[str, Any]:
    """Train one condition on one seed's tree from the seed's shared init; metrics and diagnostics."""
    _, init, flags = CONDITIONS[condition]
    args = _args(root, protocol, seed, flags, teacher_path)
    distill = not args.no_distill
    runtime.seed_everything(seed)
    model = build_mscrf(build.model_config(args))
    model.load_state_dict(init_state)
    if init == "teacher":
        load_encoder_weights(model.encoder, teacher_path)
    hs = None
    if distill:
        teacher = build.build_teacher(args, model.config)
        hs = build.build_supervision(args, teacher, model)
    net = build.TrainNet(model, hs, stereo=False)

    full = data_loader.make_dataset(args, root, "train", train=True, with_rgb=distill)
    step_every = round(1 / fraction)
    train_set = full if step_every == 1 else Subset(full, list(range(0, len(full), step_every)))
    sampler = DistributedSampler(train_set, num_replicas=1, rank=0, shuffle=True, seed=seed, drop_last=True)
    loader = data_loader.make_loader(train_set, args, rt, train=True, sampler=sampler)
    total = int(protocol["steps"])
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * s / total)))
    probe_steps = {0, total // 2, total - 1}
    history: list[dict[str, float]] = []
    grads: dict[str, dict[str, list[float]]] = {}
    step, epoch, start = 0, 0, time.perf_counter()

    def probe(losses: dict[str, Tensor]) -> None:  # each term's gradient per block, before the step's backward
        if distill and step in probe_steps:
            blocks = list(model.encoder.blocks)
            grads[str(step)] = {
                "depth": _grad_norms(losses["depth_loss"], blocks),
                "align": _grad_norms(losses["distill_loss"], blocks),
            }

    while step < total:
        sampler.set_epoch(epoch)
        full.set_epoch(epoch)
        net.train()
        for batch in loader:
            if step >= total:
                break
            losses = train_step(net, batch, optimizer, FLOAT32, rt.device, before_backward=probe)
            schedule.step()
            values = {k: float(v.detach()) for k, v in losses.items()}
            if not math.isfinite(values["loss"]):
                raise FloatingPointError(f"{run_key(condition, fraction, seed)}: loss {values['loss']} at {step}")
            history.append(values)
            step += 1
        epoch += 1
    train_s = time.perf_counter() - start
    if hs is not None:
        hs.remove()
    results, _ = evaluation.evaluate_tests(model, args, rt, root, None, Path(os.devnull))
    tenth = max(1, total // 10)
    curve = {
        k: [statistics.fmean(h[k] for h in history[:tenth]), statistics.fmean(h[k] for h in history[-tenth:])]
        for k in history[0]
    }
    teacher_enc = build.build_teacher(args, model.config) if not distill else hs.teacher
    return {
        "condition": condition,
        "fraction": fraction,
        "seed": seed,
        "train_images": len(train_set),
        "steps": total,
        "epochs": epoch,
        "train_seconds": train_s,
        "metrics": results,
        "loss_first_last_tenth": curve,
        "grad_norms": grads,
        "alignment_after": alignment(model.encoder, teacher_enc, tests),
    }


def _load_tests(args: argparse.Namespace, root: Path, rt: runtime.Runtime) -> dict[str, dict[str, Tensor]]:
    tests = {}
    for split, _ in run_config.TEST_SPLITS:
        ds = data_loader.make_dataset(args, root, split, train=False, with_rgb=True)
        items = [ds[i] for i in range(len(ds))]
        tests[split] = {k: torch.stack([it[k] for it in items]) for k in ("thermal", "rgb", "confidence")}
    return tests


# ------------------------------------------------------------------------------------------------ the study
def run_study(protocol: Mapping[str, Any], out: Path, *, teacher: Path | None = None, log: Any = print) -> Path:
    """Run every (seed, condition, fraction) not yet in ``out/results.json``; returns the JSON path."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    data = load_results(path, protocol, runs={}, init={})
    rt = runtime.Runtime()
    study_start = time.perf_counter()
    if teacher is None:
        config = pretraining.TeacherConfig.from_dict(protocol["teacher"])
        teacher, info = pretraining.cached_teacher(config, protocol["teacher_cache"], log=log)
        data["teacher"] = {"path": str(teacher), "quality": info["quality"], "seconds": info["seconds"]}
    else:
        data["teacher"] = {"path": str(teacher)}
    for seed in protocol["seeds"]:
        runs = [(c, 1.0) for c in protocol["conditions"]]
        runs += [(c, f) for f in protocol["fractions"] for c in FRACTION_CONDITIONS if c in protocol["conditions"]]
        todo = [(c, f) for c, f in runs if run_key(c, f, seed) not in data["runs"]]
        if not todo:
            continue
        root = out / f"tree_seed{seed}"
        base_args = _args(root, protocol, seed, ("--no-distill",), teacher)
        prepare.prepare_synthetic(base_args, rt, frames=protocol["frames"])
        tests = _load_tests(base_args, root, rt)
        runtime.seed_everything(seed)
        init_model = build_mscrf(build.model_config(base_args))
        init_state = {k: v.clone() for k, v in init_model.state_dict().items()}
        if str(seed) not in data["init"]:  # alignment before training, for both encoder inits
            teacher_enc = build.build_teacher(base_args, init_model.config)
            before = {"random": alignment(init_model.encoder, teacher_enc, tests)}
            load_encoder_weights(init_model.encoder, teacher)
            before["teacher"] = alignment(init_model.encoder, teacher_enc, tests)
            data["init"][str(seed)] = before
        for condition, fraction in todo:
            start = time.perf_counter()
            result = train_one(
                condition,
                fraction,
                seed,
                root=root,
                protocol=protocol,
                teacher_path=teacher,
                init_state=init_state,
                tests=tests,
                rt=rt,
            )
            result["wall_seconds"] = time.perf_counter() - start
            data["runs"][run_key(condition, fraction, seed)] = result
            save_json(path, data)
            m = result["metrics"]
            log(
                f"{run_key(condition, fraction, seed):<16} AbsRel day {m['test_day']['abs_rel']:.4f} night "
                f"{m['test_night']['abs_rel']:.4f} rain {m['test_rainy']['abs_rel']:.4f} avg {m['avg']['abs_rel']:.4f}"
                f"  ({result['wall_seconds']:.0f} s; study {time.perf_counter() - study_start:.0f} s)"
            )
    save_json(path, data)
    return path


def merge_results(out: Path, sources: Sequence[Path]) -> None:
    """Copy the runs (and the before-training alignment) of other study folders into ``out/results.json``.

    The protocols must agree on everything but the seeds; the merged protocol lists the union of the seeds.
    """
    path = out / "results.json"
    data = json.loads(path.read_text())
    for source in sources:
        other = json.loads((Path(source) / "results.json").read_text())
        mine = {k: v for k, v in data["protocol"].items() if k != "seeds"}
        theirs = {k: v for k, v in other["protocol"].items() if k != "seeds"}
        if mine != theirs:
            raise ValueError(f"{source}: another protocol than {path} (beyond the seeds); not merged")
        data["runs"].update(other["runs"])
        data["init"].update(other["init"])
        data["protocol"]["seeds"] = sorted(set(data["protocol"]["seeds"]) | set(other["protocol"]["seeds"]))
    save_json(path, data)


# ------------------------------------------------------------------------------------------------ the report
def _groups(data: Mapping[str, Any]) -> dict[tuple[str, float], dict[int, Mapping[str, Any]]]:
    groups: dict[tuple[str, float], dict[int, Mapping[str, Any]]] = {}
    for run in data["runs"].values():
        groups.setdefault((run["condition"], float(run["fraction"])), {})[int(run["seed"])] = run
    return groups


def _label(condition: str, fraction: float) -> str:
    return condition if fraction == 1.0 else f"{condition} ({fraction:g})"


def report(data: Mapping[str, Any], out: Path) -> str:
    """Markdown tables (mean +- std over seeds per condition and test set; paired differences against B, and F
    against B at each data fraction) to ``out/tables.md`` and the AbsRel figure to ``out/absrel.png``."""
    groups = _groups(data)
    order = sorted(groups, key=lambda g: (g[1] != 1.0, -g[1], g[0]))
    lines = ["### Every condition: mean +- std over seeds (metric depth)", ""]
    head = "| condition | seeds | " + " | ".join(f"{SPLIT_NAMES[s]} {lab}" for _, lab, _ in METRICS for s in SPLITS)
    lines += [head + " |", "|" + "---|" * (2 + len(METRICS) * len(SPLITS))]
    for key in order:
        runs = groups[key]
        cells = []
        for metric, _, _ in METRICS:
            for s in SPLITS:
                m, sd = mean_std([r["metrics"][s][metric] for r in runs.values()])
                cells.append(f"{m:.4f} +- {sd:.4f}")
        lines.append(f"| {_label(*key)} | {len(runs)} | " + " | ".join(cells) + " |")

    def paired(a: tuple[str, float], b: tuple[str, float], title: str) -> list[str]:
        rows = []
        seeds = sorted(set(groups.get(a, {})) & set(groups.get(b, {})))
        if not seeds:
            return rows
        cells = []
        for s in SPLITS:
            diffs = [groups[a][k]["metrics"][s]["abs_rel"] - groups[b][k]["metrics"][s]["abs_rel"] for k in seeds]
            m, sd = mean_std(diffs)
            cells.append(f"{m:+.4f} +- {sd:.4f}{sign_rule(diffs, ' **better**', ' **worse**')}")
        rows.append(f"| {title} | {len(seeds)} | " + " | ".join(cells) + " |")
        return rows

    lines += ["", "### Paired AbsRel differences (same seed), mean +- std over seeds; negative = lower error", ""]
    lines += [
        "| comparison | seeds | " + " | ".join(SPLIT_NAMES[s] for s in SPLITS) + " |",
        "|---|---|---|---|---|---|",
    ]
    for c in CONDITIONS:
        if c != "B" and (c, 1.0) in groups:
            lines += paired((c, 1.0), ("B", 1.0), f"{c} - B")
    for a, b in (("D", "C"), ("E", "C"), ("E", "D"), ("F", "E"), ("G", "E"), ("H", "E")):
        lines += paired((a, 1.0), (b, 1.0), f"{a} - {b}")
    for f in sorted({g[1] for g in groups if g[1] != 1.0}, reverse=True):
        lines += paired(("F", f), ("B", f), f"F - B at {f:g} of the images")
    lines += [
        "",
        "**better** / **worse**: the mean paired difference is larger than its std over seeds and every seed agrees "
        "in sign (the protocol's rule).",
    ]
    lines += _diagnostics(data, groups)
    text = "\n".join(lines) + "\n"
    (out / "tables.md").write_text(text)
    _figure(groups, order, out / "absrel.png")
    return text


def _diagnostics(data: Mapping[str, Any], groups: Mapping[tuple[str, float], Mapping[int, Any]]) -> list[str]:
    lines = ["", "### Why: alignment diagnostics (mean over seeds)", ""]
    lines += [
        "| condition | align loss first -> last 10 % of steps | depth loss first -> last | grad norm align/depth "
        "per block (first probe step) | same at the last probe step | CKA student-teacher per block, Night "
        "(after) | CKA Day (after) |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in sorted(groups, key=lambda g: (g[1] != 1.0, -g[1], g[0])):
        runs = list(groups[key].values())
        curve = [r["loss_first_last_tenth"] for r in runs]
        depth = [statistics.fmean(c["depth_loss"][i] for c in curve) for i in (0, 1)]
        align = (
            f"{statistics.fmean(c['distill_loss'][0] for c in curve):.4f} -> "
            f"{statistics.fmean(c['distill_loss'][1] for c in curve):.4f}"
            if "distill_loss" in curve[0]
            else "-"
        )
        ratio = []
        for which in (0, -1):
            if runs[0]["grad_norms"]:
                steps = sorted(runs[0]["grad_norms"], key=int)
                per = [r["grad_norms"][steps[which]] for r in runs]
                nb = len(per[0]["depth"])
                ratio.append(
                    " / ".join(
                        f"{statistics.fmean(p['align'][b] / max(p['depth'][b], 1e-12) for p in per):.2f}"
                        for b in range(nb)
                    )
                )
            else:
                ratio.append("-")
        cka = {
            s: " / ".join(
                f"{statistics.fmean(r['alignment_after'][s]['cka'][b] for r in runs):.3f}"
                for b in range(len(runs[0]["alignment_after"][s]["cka"]))
            )
            for s in ("test_night", "test_day")
        }
        lines.append(
            f"| {_label(*key)} | {align} | {depth[0]:.3f} -> {depth[1]:.3f} | {ratio[0]} | {ratio[1]} | "
            f"{cka['test_night']} | {cka['test_day']} |"
        )
    init = data.get("init", {})
    if init:
        lines += ["", "Before training (mean over seeds), CKA per block, and the RGB confidence of each test set:", ""]
        for kind in ("random", "teacher"):
            for s in ("test_day", "test_night", "test_rainy"):
                vals = [init[k][kind][s]["cka"] for k in init]
                per = " / ".join(f"{statistics.fmean(v[b] for v in vals):.3f}" for b in range(len(vals[0])))
                conf = statistics.fmean(init[k][kind][s]["confidence"] for k in init)
                lines.append(f"- encoder init {kind}, {SPLIT_NAMES[s]}: CKA {per}; RGB confidence {conf:.3f}")
    return lines


def _figure(
    groups: Mapping[tuple[str, float], Mapping[int, Any]], order: Sequence[tuple[str, float]], path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / len(SPLITS)
    for j, s in enumerate(SPLITS):
        means, stds = [], []
        for key in order:
            m, sd = mean_std([r["metrics"][s]["abs_rel"] for r in groups[key].values()])
            means.append(m)
            stds.append(0.0 if math.isnan(sd) else sd)
        xs = [i + (j - (len(SPLITS) - 1) / 2) * width for i in range(len(order))]
        ax.bar(xs, means, width, yerr=stds, capsize=2, label=SPLIT_NAMES[s])
    ax.set_xticks(range(len(order)), [_label(*k) for k in order], rotation=20)
    ax.set_ylabel("test AbsRel (mean +- std over seeds)")
    ax.set_title("Synthetic MS^2 proxy study (mono): AbsRel per condition and test set")
    lows = [
        min(statistics.fmean(r["metrics"][s]["abs_rel"] for r in groups[k].values()) for s in SPLITS) for k in order
    ]
    ax.set_ylim(bottom=max(0.0, min(lows) * 0.8))
    ax.legend(ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ command line
def default_protocol() -> dict[str, Any]:
    return {
        "img_size": [64, 160],
        "batch_size": 8,
        "lr": run_config.SYNTHETIC_CONFIG["lr"],
        "steps": 200,
        "seeds": [0, 1, 2],
        "conditions": list(CONDITIONS),
        "fractions": [0.25, 0.5],
        "frames": dict(prepare.SYNTHETIC_FRAMES),
        "teacher": pretraining.TeacherConfig().to_dict(),
        "teacher_cache": str(prepare.SYNTHETIC_TEACHER_CACHE),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="RGB-HS ablations on the synthetic MS^2 (docs/proxy_study.md)")
    p.add_argument("--out", type=Path, default=Path("runs/proxy_study"), help="results.json, tables.md, absrel.png")
    p.add_argument("--report", action="store_true", help="only write the tables and the figure from results.json")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps per run [200]")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="[0 1 2]")
    p.add_argument("--conditions", default=None, help="comma-separated subset of A..H [all]")
    p.add_argument("--fractions", type=float, nargs="*", default=None, help="data fractions for B and F [0.25 0.5]")
    p.add_argument("--img-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    p.add_argument("--frames", type=json.loads, default=None, help="JSON frames per split of the synthetic trees")
    p.add_argument("--teacher", type=Path, default=None, help="an existing teacher file (else the cached one)")
    p.add_argument(
        "--merge-from",
        type=Path,
        nargs="+",
        default=None,
        help="copy the runs of other --out folders (same protocol but their seeds, e.g. one process a seed) into "
        "this one's results.json, then report",
    )
    a = p.parse_args(argv)
    if a.merge_from:
        merge_results(a.out, a.merge_from)
        a.report = True
    if a.report:
        text = report(json.loads((a.out / "results.json").read_text()), a.out)
        print(text)
        return 0
    protocol = default_protocol()
    for key, value in (("steps", a.steps), ("seeds", a.seeds), ("fractions", a.fractions), ("frames", a.frames)):
        if value is not None:
            protocol[key] = value
    if a.img_size is not None:
        protocol["img_size"] = list(a.img_size)
    if a.conditions is not None:
        protocol["conditions"] = parse_conditions(a.conditions, CONDITIONS)
    if a.teacher is not None:
        protocol["teacher"] = {"file": str(a.teacher)}
    start = time.perf_counter()
    path = run_study(protocol, a.out, teacher=a.teacher)
    data = json.loads(path.read_text())
    print(report(data, a.out))
    print(f"study: {len(data['runs'])} runs in {path}; this invocation took {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
