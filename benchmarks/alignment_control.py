"""Positive control of the RGB-HS mechanism: does the alignment *alone* carry the teacher's knowledge into a thermal
encoder? Protocol and results in docs/alignment_study.md (issue 19, item 1).

A thermal encoder (the student's tiny ViT) starts from random weights and is trained by the hierarchical
supervision loss alone, no depth label anywhere, on the RGB-thermal pairs of the synthetic training split; then it
is frozen and a light depth probe (ridge regression from its patch features to the per-patch log depth, the ridge
strength chosen by cross-validation on the probe's own images) is fitted on a few labelled thermal images and tested
on the three test sets. The same probe runs on:

- ``random``: the encoder at its random initialization (no training);
- ``align_random_teacher``: the same training toward a *random* frozen teacher (so that training by itself, or the
  structure any ViT imposes, is not mistaken for transfer);
- ``teacher_weights``: the teacher's own weights applied to thermal images (what initializing from it gives);
- ``align`` (map + cosine + KL, verification ``weight``: the RGB-HS loss of ``train_ms2.py``), ``map_only``,
  ``cos_only``, ``kl_only`` (one term), ``verif_none``, ``verif_scale_student``, ``verif_scale_teacher`` (the other
  verification modes), all toward the teacher;
- ``teacher_rgb`` (a reference, not a thermal encoder): the teacher on the paired RGB images.

Per seed (a seed fixes the synthetic tree, the student's initialization, the random teacher, the batch order and
the augmentation) every trained condition starts from the same initial weights and sees the same batches. The
results hold per test set the probe's RMSE of log depth, its AbsRel, and the linear CKA per block between the
encoder on thermal and the teacher on RGB; the report gives means +- std over seeds and paired differences.

    python benchmarks/alignment_control.py --out runs/alignment_control            # resumable
    python benchmarks/alignment_control.py --out runs/alignment_control --report   # tables from results.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

if __name__ == "__main__":
    os.environ.setdefault("GOMP_SPINCOUNT", "1000")  # see examples/train_ms2.py

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

import _examples  # noqa: F401  (examples/ on sys.path: the rgbhs package)
from _study import load_results, mean_std, parse_conditions, save_json, sign_rule
from proxy_study import alignment
from rgbhs import cli, runtime
from rgbhs import config as run_config
from rgbhs.data import loader as data_loader
from rgbhs.models.config import build_encoder
from rgbhs.step import train_step
from rgbhs.synthetic import prepare
from rgbhs.synthetic import teacher as pretraining
from thermo_distill.supervision import HierarchicalSupervision
from thermo_distill.weights import load_encoder_weights

__all__ = [
    "CONDITIONS",
    "encoder_features",
    "fit_ridge_probe",
    "main",
    "patch_log_depth",
    "probe_encoder",
    "report",
    "run_control",
    "train_by_alignment",
]

# name -> (what, teacher used for the alignment or None for no training, loss options of HierarchicalSupervision)
_ALL = {"lambda_map": 0.5, "lambda_cos": 1.0, "lambda_kl": 0.1}
CONDITIONS: dict[str, tuple[str, str | None, dict[str, Any]]] = {
    "random": ("random initialization, not trained", None, {}),
    "teacher_weights": ("the teacher's weights on thermal, not trained", None, {}),
    "align": ("aligned to the teacher: map + cos + KL, verification weight", "teacher", _ALL),
    "align_random_teacher": ("aligned to a random teacher: map + cos + KL, verification weight", "random", _ALL),
    "map_only": ("aligned to the teacher: map term only", "teacher", {**_ALL, "lambda_cos": 0.0, "lambda_kl": 0.0}),
    "cos_only": ("aligned to the teacher: cosine term only", "teacher", {**_ALL, "lambda_map": 0.0, "lambda_kl": 0.0}),
    "kl_only": ("aligned to the teacher: KL term only", "teacher", {**_ALL, "lambda_map": 0.0, "lambda_cos": 0.0}),
    "verif_none": ("aligned to the teacher, no verification", "teacher", {**_ALL, "verification": None}),
    "verif_scale_student": (
        "aligned, verification scale_student",
        "teacher",
        {**_ALL, "verification": "scale_student"},
    ),
    "verif_scale_teacher": (
        "aligned, verification scale_teacher",
        "teacher",
        {**_ALL, "verification": "scale_teacher"},
    ),
}
# The reader's RGB is ImageNet-normalized and its confidence comes with the batch: the wrapper's input contract of
# the main job (rgbhs.build.build_supervision).
READER_RGB = {"rgb_input": "normalized", "teacher_normalization": "imagenet"}
REFERENCE = "teacher_rgb"  # the teacher on RGB: what the teacher knows, probed the same way
SPLITS = ("test_day", "test_night", "test_rainy", "avg")
SPLIT_NAMES = {"test_day": "Day", "test_night": "Night", "test_rainy": "Rain", "avg": "Avg"}
RIDGE_GRID = tuple(10.0**k for k in range(-3, 5))  # ridge strengths tried by the probe's cross-validation
MIN_VALID_PIXELS = 16  # a patch enters the probe only with at least this many ground-truth pixels


# ------------------------------------------------------------------------------------------------ the probe
def patch_log_depth(depth: Tensor, patch: int = 16, min_valid: int = MIN_VALID_PIXELS) -> tuple[Tensor, Tensor]:
    """Per-patch mean log depth over the valid pixels (``depth > 1e-3``) and the mask of patches with enough of them.

    Shape: depth (B, 1, H, W) metres -> (B, H/patch, W/patch) log depth and bool mask.

    Example:
        >>> d = torch.full((1, 1, 16, 32), 10.0); d[..., :, 16:] = 0.0
        >>> y, ok = patch_log_depth(d)
        >>> round(float(y[0, 0, 0].exp()), 4), ok.tolist()
        (10.0, [[[True, False]]])
    """
    if depth.ndim != 4 or depth.shape[1] != 1 or depth.shape[-1] % patch or depth.shape[-2] % patch:
        raise ValueError(f"expected depth (B, 1, H, W) with H, W multiples of {patch}, got {tuple(depth.shape)}")
    valid = depth > 1e-3
    logd = torch.where(valid, depth.clamp_min(1e-3).log(), torch.zeros_like(depth)).double()
    pool = nn.functional.avg_pool2d
    count = pool(valid.double(), patch) * patch * patch
    total = pool(logd, patch) * patch * patch
    mean = torch.where(count > 0, total / count.clamp_min(1.0), torch.zeros_like(total))
    return mean[:, 0], (count >= min_valid)[:, 0]


@torch.no_grad()
def encoder_features(encoder: nn.Module, images: Tensor, blocks: str = "all", batch: int = 64) -> Tensor:
    """Patch features of a frozen encoder: every block's map concatenated (``"all"``) or the last block's (``"last"``).

    Shape: images (B, 3, H, W) -> (B, h, w, C) with C = width x blocks (all) or width (last).
    """
    encoder.eval()
    indices = list(range(len(encoder.blocks)))
    out = []
    for i in range(0, len(images), batch):
        maps = encoder.forward_intermediates(
            images[i : i + batch], indices=indices, output_fmt="NCHW", intermediates_only=True
        )
        chosen = maps if blocks == "all" else maps[-1:]
        out.append(torch.cat(chosen, dim=1).permute(0, 2, 3, 1).double())
    return torch.cat(out)


def _ridge_solve(x: Tensor, y: Tensor, lam: float) -> Tensor:
    d = x.shape[1]
    return torch.linalg.solve(x.T @ x + lam * torch.eye(d, dtype=x.dtype), x.T @ y)


def fit_ridge_probe(
    features: Tensor, targets: Tensor, mask: Tensor, *, folds: int = 5, grid: Sequence[float] = RIDGE_GRID
) -> Callable[[Tensor], Tensor]:
    """Ridge regression from patch features to per-patch log depth, fitted on the valid patches of a few images.

    Features are standardized with the training patches' mean and std; the ridge strength is the one of ``grid``
    with the lowest mean squared error in a ``folds``-fold cross-validation *by image* on these images only; the
    probe is then refitted on all of them. Returns ``predict(features (B, h, w, C)) -> (B, h, w)`` log depth.
    """
    n = features.shape[0]
    if n < 2:
        raise ValueError(f"the probe needs at least 2 labelled images, got {n}")
    folds = min(folds, n)
    x_all, y_all = features[mask], targets[mask].double()
    mean, std = x_all.mean(0), x_all.std(0).clamp_min(1e-8)
    image_of = torch.arange(n)[:, None, None].expand_as(mask)[mask]

    def fit(x: Tensor, y: Tensor, lam: float) -> tuple[Tensor, Tensor]:
        z = (x - mean) / std
        offset = y.mean()
        return _ridge_solve(z, y - offset, lam), offset

    errors = []
    for lam in grid:
        sse, count = 0.0, 0
        for k in range(folds):
            held = image_of % folds == k
            if held.all() or not held.any():
                continue
            w, b = fit(x_all[~held], y_all[~held], lam)
            pred = ((x_all[held] - mean) / std) @ w + b
            sse += float((pred - y_all[held]).square().sum())
            count += int(held.sum())
        errors.append(sse / max(count, 1))
    lam = grid[min(range(len(grid)), key=errors.__getitem__)]
    w, b = fit(x_all, y_all, lam)

    def predict(f: Tensor) -> Tensor:
        return ((f.double() - mean) / std) @ w + b

    predict.ridge = lam  # type: ignore[attr-defined]
    return predict


def _probe_metrics(pred: Tensor, target: Tensor, mask: Tensor) -> dict[str, float]:
    p, t = pred[mask], target[mask]
    return {
        "rmse_log": float((p - t).square().mean().sqrt()),
        "abs_rel": float(((p.exp() - t.exp()).abs() / t.exp()).mean()),
        "patches": int(mask.sum()),
    }


def probe_encoder(
    encoder: nn.Module,
    labelled: Mapping[str, Tensor],
    tests: Mapping[str, Mapping[str, Tensor]],
    *,
    image_key: str = "thermal",
    blocks: str = "all",
) -> dict[str, Any]:
    """Fit the ridge probe on ``labelled`` (``image_key`` images and ``depth``) and test it on every test set.

    Returns ``{split: {rmse_log, abs_rel, patches}, "avg": {...}, "ridge": lambda}``.
    """
    target, mask = patch_log_depth(labelled["depth"])
    predict = fit_ridge_probe(encoder_features(encoder, labelled[image_key], blocks), target, mask)
    out: dict[str, Any] = {}
    for split, data in tests.items():
        t, m = patch_log_depth(data["depth"])
        out[split] = _probe_metrics(predict(encoder_features(encoder, data[image_key], blocks)), t, m)
    out["avg"] = {k: statistics.fmean(out[s][k] for s in tests) for k in ("rmse_log", "abs_rel")}
    out["ridge"] = predict.ridge  # type: ignore[attr-defined]
    return out


# ------------------------------------------------------------------------------------------------ the training
# The study's step runs in float32 (no autocast).
FLOAT32 = argparse.Namespace(amp="off")


def train_by_alignment(
    student: nn.Module,
    teacher: nn.Module,
    loader: DataLoader,
    *,
    steps: int,
    lr: float,
    weight_decay: float = 0.01,
    loss_options: Mapping[str, Any] | None = None,
    set_epoch: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Train ``student`` by the hierarchical supervision loss alone toward the frozen ``teacher`` (no depth loss).

    Every step (``rgbhs.step.train_step``, the training loop's): the student's blocks are captured on the batch's
    ``thermal`` images, ``hs(rgb, confidence=...)`` gives the loss; AdamW, cosine decay to 0 over ``steps``.
    ``loader`` yields the train items (``thermal``, ``rgb``, ``confidence``). Returns the loss at the first and the
    last 10 % of the steps and the seconds.
    """
    options = {"verification": "weight", **dict(loss_options or {})}
    hs = HierarchicalSupervision(teacher, student, **options)
    params = [p for p in [*student.parameters(), *hs.parameters()] if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * s / steps)))
    indices = list(range(len(student.blocks)))
    losses: list[float] = []

    def aligned(batch: Mapping[str, Tensor]) -> dict[str, Tensor]:  # the step's forward: the alignment loss alone
        student.forward_intermediates(batch["thermal"], indices=indices, intermediates_only=True)
        return {"loss": hs(batch["rgb"], confidence=batch["confidence"]).loss}

    step, epoch, start = 0, 0, time.perf_counter()
    try:
        while step < steps:
            if set_epoch is not None:
                set_epoch(epoch)
            student.train()
            for batch in loader:
                if step >= steps:
                    break
                loss = train_step(aligned, batch, optimizer, FLOAT32, batch["thermal"].device)["loss"]
                schedule.step()
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise FloatingPointError(f"the alignment loss is {value} at step {step}")
                losses.append(value)
                step += 1
            epoch += 1
    finally:
        hs.remove()
    tenth = max(1, steps // 10)
    return {
        "loss_first_last_tenth": [statistics.fmean(losses[:tenth]), statistics.fmean(losses[-tenth:])],
        "seconds": time.perf_counter() - start,
        "epochs": epoch,
    }


# ------------------------------------------------------------------------------------------------ one seed
def _stack(dataset: Any, indices: Sequence[int], keys: Sequence[str]) -> dict[str, Tensor]:
    items = [dataset[i] for i in indices]
    return {k: torch.stack([it[k] for it in items]) for k in keys}


def _encoder(protocol: Mapping[str, Any]) -> nn.Module:
    return build_encoder(protocol["backbone"], img_size=tuple(protocol["img_size"]), **protocol["encoder_kwargs"])


def run_seed(
    seed: int,
    protocol: Mapping[str, Any],
    teacher_path: Path,
    root: Path,
    conditions: Sequence[str],
    done: Mapping[str, Any],
    *,
    save: Callable[[str, dict[str, Any]], None],
    log: Callable[..., None] = print,
) -> None:
    """Every condition (and the ``teacher_rgb`` reference) not in ``done`` on one seed's tree; ``save(key, row)``."""
    args = cli.resolve_args(
        cli.build_parser().parse_args(
            [
                "--synthetic",
                "--data-root",
                str(root),
                "--seed",
                str(seed),
                "--img-size",
                *map(str, protocol["img_size"]),
            ]
        )
    )
    train_set = data_loader.make_dataset(args, root, "train", train=True, with_rgb=True)
    plain = data_loader.make_dataset(args, root, "train", train=False, with_rgb=True)
    labelled = _stack(plain, range(0, len(plain), int(protocol["label_every"])), ("thermal", "rgb", "depth"))
    tests = {}
    for split, _ in run_config.TEST_SPLITS:
        ds = data_loader.make_dataset(args, root, split, train=False, with_rgb=True)
        tests[split] = _stack(ds, range(len(ds)), ("thermal", "rgb", "depth", "confidence"))
    teacher = _encoder(protocol)
    load_encoder_weights(teacher, teacher_path)
    teacher.requires_grad_(False).eval()
    torch.manual_seed(10_000 + seed)
    random_teacher = _encoder(protocol).requires_grad_(False).eval()
    torch.manual_seed(seed)
    init = {k: v.clone() for k, v in _encoder(protocol).state_dict().items()}

    def finish(key: str, encoder: nn.Module, extra: Mapping[str, Any], image_key: str = "thermal") -> None:
        start = time.perf_counter()
        row = {"condition": key, "seed": seed, **extra}
        row["probe"] = probe_encoder(encoder, labelled, tests, image_key=image_key, blocks="all")
        row["probe_last"] = probe_encoder(encoder, labelled, tests, image_key=image_key, blocks="last")
        row["alignment"] = alignment(encoder, teacher, tests) if image_key == "thermal" else {}
        row["probe_seconds"] = time.perf_counter() - start
        save(f"{key}/seed{seed}", row)
        p = row["probe"]
        log(
            f"{key:<22} seed {seed}: probe RMSE(log) day {p['test_day']['rmse_log']:.4f} night "
            f"{p['test_night']['rmse_log']:.4f} rain {p['test_rainy']['rmse_log']:.4f} avg {p['avg']['rmse_log']:.4f}"
            f" (ridge {p['ridge']:g}; {extra.get('train', {}).get('seconds', 0.0):.0f} s training)"
        )

    for key in [*conditions, REFERENCE]:
        if f"{key}/seed{seed}" in done:
            continue
        if key == REFERENCE:
            finish(key, teacher, {"labelled_images": len(labelled["depth"])}, image_key="rgb")
            continue
        _, target, options = CONDITIONS[key]
        student = _encoder(protocol)
        student.load_state_dict(init)
        extra: dict[str, Any] = {"labelled_images": len(labelled["depth"])}
        if key == "teacher_weights":
            student = teacher
        elif target is not None:
            generator = torch.Generator().manual_seed(seed)
            loader = DataLoader(
                train_set,
                batch_size=int(protocol["batch_size"]),
                shuffle=True,
                drop_last=True,
                generator=generator,
                num_workers=0,
            )
            torch.manual_seed(seed)  # the same RNG state for every condition (the projectors, none here, and ops)
            extra["train"] = train_by_alignment(
                student,
                teacher if target == "teacher" else random_teacher,
                loader,
                steps=int(protocol["steps"]),
                lr=float(protocol["lr"]),
                loss_options={**options, **READER_RGB},
                set_epoch=train_set.set_epoch,
            )
            if target == "random":  # how close it came to its own (random) target
                extra["cka_to_its_target"] = alignment(student, random_teacher, tests)
        finish(key, student, extra)


# ------------------------------------------------------------------------------------------------ the study
def default_protocol() -> dict[str, Any]:
    teacher = pretraining.TeacherConfig()
    return {
        "backbone": teacher.backbone,
        "encoder_kwargs": dict(teacher.encoder_kwargs),
        "img_size": list(teacher.img_size),
        "batch_size": 8,
        "lr": run_config.SYNTHETIC_CONFIG["lr"],
        "steps": 800,
        "label_every": 16,
        "seeds": [0, 1, 2],
        "conditions": list(CONDITIONS),
        "teacher": teacher.to_dict(),
    }


def run_control(
    protocol: Mapping[str, Any],
    out: Path,
    *,
    teacher: Path,
    tree: Callable[[int], Path],
    log: Callable[..., None] = print,
) -> Path:
    """Run every (condition, seed) not yet in ``out/results.json``; ``tree(seed)`` gives the seed's synthetic root."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    data = load_results(path, protocol, runs={})
    data["teacher_file"] = str(teacher)

    def save(key: str, row: dict[str, Any]) -> None:
        data["runs"][key] = row
        save_json(path, data)

    for seed in protocol["seeds"]:
        run_seed(seed, protocol, teacher, tree(seed), protocol["conditions"], data["runs"], save=save, log=log)
    save_json(path, data)
    return path


# ------------------------------------------------------------------------------------------------ the report
def _tag(diffs: Sequence[float]) -> str:
    """The first study's rule (``_study.sign_rule``; negative = lower error)."""
    return sign_rule(diffs, " **lower**", " **higher**")


def report(data: Mapping[str, Any], out: Path | None = None) -> str:
    """Markdown tables: probe RMSE(log depth) per condition (mean +- std over seeds), paired differences against
    ``align_random_teacher`` and ``random``, the last-block probe, and the CKA to the teacher per block."""
    groups: dict[str, dict[int, Mapping[str, Any]]] = {}
    for row in data["runs"].values():
        groups.setdefault(row["condition"], {})[int(row["seed"])] = row
    order = [c for c in [*CONDITIONS, REFERENCE] if c in groups]
    lines = []
    for probe, title in (("probe", "every block's map"), ("probe_last", "the last block's map")):
        lines += [f"### Probe RMSE of log depth per patch, features: {title} (mean +- std over seeds)", ""]
        lines += ["| condition | seeds | " + " | ".join(SPLIT_NAMES[s] for s in SPLITS) + " | Avg AbsRel |"]
        lines += ["|---|---|" + "---|" * (len(SPLITS) + 1)]
        for c in order:
            runs = groups[c].values()
            cells = ["{:.4f} +- {:.4f}".format(*mean_std([r[probe][s]["rmse_log"] for r in runs])) for s in SPLITS]
            cells.append("{:.4f} +- {:.4f}".format(*mean_std([r[probe]["avg"]["abs_rel"] for r in runs])))
            lines.append(f"| {c} | {len(groups[c])} | " + " | ".join(cells) + " |")
        lines.append("")
        for base in ("align_random_teacher", "random"):
            if base not in groups:
                continue
            lines += [f"Paired differences of RMSE(log) against `{base}` (same seed; negative = lower error):", ""]
            lines += ["| condition - " + base + " | seeds | " + " | ".join(SPLIT_NAMES[s] for s in SPLITS) + " |"]
            lines += ["|---|---|" + "---|" * len(SPLITS)]
            for c in order:
                if c == base:
                    continue
                seeds = sorted(set(groups[c]) & set(groups[base]))
                cells = []
                for s in SPLITS:
                    diffs = [groups[c][k][probe][s]["rmse_log"] - groups[base][k][probe][s]["rmse_log"] for k in seeds]
                    m, sd = mean_std(diffs)
                    cells.append(f"{m:+.4f} +- {sd:.4f}{_tag(diffs)}")
                lines.append(f"| {c} | {len(seeds)} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["### Linear CKA per block (0 / 1 / 2 / 3) between the encoder on thermal and the teacher on RGB", ""]
    lines += [
        "| condition | Day | Night | Rain | alignment loss first -> last 10 % | training s |",
        "|---|---|---|---|---|---|",
    ]
    for c in order:
        runs = list(groups[c].values())
        if not runs[0]["alignment"]:
            continue
        cka = []
        for s in ("test_day", "test_night", "test_rainy"):
            nb = len(runs[0]["alignment"][s]["cka"])
            cka.append(
                " / ".join(f"{statistics.fmean(r['alignment'][s]['cka'][b] for r in runs):.3f}" for b in range(nb))
            )
        if "train" in runs[0]:
            first = statistics.fmean(r["train"]["loss_first_last_tenth"][0] for r in runs)
            last = statistics.fmean(r["train"]["loss_first_last_tenth"][1] for r in runs)
            loss, secs = f"{first:.4f} -> {last:.4f}", f"{statistics.fmean(r['train']['seconds'] for r in runs):.0f}"
        else:
            loss, secs = "-", "-"
        lines.append(f"| {c} | " + " | ".join(cka) + f" | {loss} | {secs} |")
    if "align_random_teacher" in groups:
        runs = list(groups["align_random_teacher"].values())
        per = " / ".join(
            f"{statistics.fmean(r['cka_to_its_target']['test_day']['cka'][b] for r in runs):.3f}"
            for b in range(len(runs[0]["cka_to_its_target"]["test_day"]["cka"]))
        )
        lines += ["", f"`align_random_teacher`: CKA to its own random teacher (Day), per block: {per}."]
    text = "\n".join(lines) + "\n"
    if out is not None:
        (out / "tables.md").write_text(text)
    return text


# ------------------------------------------------------------------------------------------------ command line
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Positive control: the alignment alone, probed (docs/alignment_study.md)")
    p.add_argument("--out", type=Path, default=Path("runs/alignment_control"))
    p.add_argument("--report", action="store_true", help="only write the tables from results.json")
    p.add_argument("--steps", type=int, default=None, help="alignment steps per trained condition [800]")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="[0 1 2]")
    p.add_argument("--conditions", default=None, help=f"comma-separated subset of {list(CONDITIONS)} [all]")
    p.add_argument("--img-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    p.add_argument("--frames", type=json.loads, default=None, help="JSON frames per split of the synthetic trees")
    p.add_argument("--teacher", type=Path, default=None, help="an existing teacher file (else the cached one)")
    p.add_argument("--data-cache", type=Path, default=None, help="folder of the synthetic trees [runs/synthetic_ms2]")
    a = p.parse_args(argv)
    if a.report:
        print(report(json.loads((a.out / "results.json").read_text()), a.out))
        return 0
    protocol = default_protocol()
    for key, value in (("steps", a.steps), ("seeds", a.seeds)):
        if value is not None:
            protocol[key] = value
    if a.img_size is not None:
        protocol["img_size"] = list(a.img_size)
    if a.frames is not None:
        protocol["frames"] = a.frames
    if a.conditions is not None:
        protocol["conditions"] = parse_conditions(a.conditions, CONDITIONS)
    if a.teacher is not None:
        protocol["teacher"] = {"file": str(a.teacher)}
        teacher = a.teacher
    else:
        config = pretraining.TeacherConfig.from_dict(protocol["teacher"])
        teacher, _ = pretraining.cached_teacher(config, prepare.SYNTHETIC_TEACHER_CACHE)
    rt = runtime.Runtime()

    def tree(seed: int) -> Path:
        argv = ["--synthetic", "--seed", str(seed), "--img-size", *map(str, protocol["img_size"])]
        if a.data_cache is not None:
            argv += ["--data-cache", str(a.data_cache)]
        args = cli.resolve_args(cli.build_parser().parse_args(argv))
        return prepare.prepare_synthetic(args, rt, frames=protocol.get("frames"))

    start = time.perf_counter()
    path = run_control(protocol, a.out, teacher=Path(teacher), tree=tree)
    print(report(json.loads(path.read_text()), a.out))
    print(f"control: {path}; this invocation took {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
