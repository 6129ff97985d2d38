"""Pair-rich, label-scarce training on the synthetic MS^2: every RGB-thermal pair of the training split feeds the
alignment, the depth loss sees only a labelled subset. Protocol and results in docs/alignment_study.md (issue 19).

Conditions (the main job's network and schedule, ``train_ms2.py --synthetic``, run as a subprocess each):

- ``A``: student encoder from random weights, no teacher;
- ``B``: student encoder from the teacher's weights, no alignment (paper Table 3, MSCRF + DINOv3);
- ``A+HS``: random encoder + the alignment (map + cos + KL, verification ``weight``) toward the teacher;
- ``F``: the teacher's weights + the alignment: RGB-HS, what ``train_ms2.py --synthetic`` trains.

Labelled fractions 1/16, 1/4 and 1: the labelled frames are every k-th frame of the training split in the reader's
order (k = 16, 4, 1; 20, 80 and 320 of the 320 frames, the day/night/rain mix kept). The runs read a *labelled
tree*: the seed's synthetic tree with the ground-truth PNG of every other training frame replaced by an all-zero
PNG (0 = no measurement, what a frame without a LiDAR return holds), every thermal and RGB file, the validation and
the test sets untouched (symlinks). So the alignment sees every pair, the depth loss only the labelled frames
(SILog over the batch's valid pixels; a batch without one gives a zero depth loss), and the evaluation is the
main job's. Fraction 1 is the main job exactly (its tree, its teacher, its flags): its F - B is the difference
``train_ms2.py --synthetic`` prints.

A seed fixes the tree, the initialization of everything that is not the teacher (the random encoder of A and
A+HS is the seed's own initial encoder, written to a file and read with ``--weights``), the batches and the
augmentation; within a seed, every condition at every fraction starts from the same state.

    python benchmarks/label_scarce_study.py --out runs/label_scarce            # resumable: finished runs are kept
    python benchmarks/label_scarce_study.py --out runs/label_scarce --report   # tables.md from results.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

import _examples  # noqa: F401  (examples/ on sys.path: the rgbhs package)
from _study import load_results, mean_std, parse_conditions, save_json, sign_rule
from rgbhs import build, cli, runtime
from rgbhs import config as run_config
from rgbhs.checkpoint import load_checkpoint
from rgbhs.data import loader as data_loader
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.models.config import MSCRFConfig, build_encoder
from rgbhs.models.mscrf import build_mscrf
from rgbhs.synthetic import prepare
from rgbhs.synthetic import teacher as pretraining
from thermo_distill.weights import load_encoder_weights

_ROOT = Path(__file__).resolve().parent.parent
_TRAIN = _ROOT / "examples" / "train_ms2.py"

__all__ = ["CONDITIONS", "FRACTIONS", "labelled_tree", "main", "report", "run_study"]

# name -> (encoder init, alignment on?)
CONDITIONS: dict[str, tuple[str, bool]] = {
    "A": ("random", False),
    "B": ("teacher", False),
    "A+HS": ("random", True),
    "F": ("teacher", True),
}
FRACTIONS = (1 / 16, 1 / 4, 1.0)
SPLITS = ("test_day", "test_night", "test_rainy", "avg")
SPLIT_NAMES = {"test_day": "Day", "test_night": "Night", "test_rainy": "Rain", "avg": "Avg"}


def run_key(condition: str, fraction: float, seed: int) -> str:
    return f"{condition}@1/{round(1 / fraction)}/seed{seed}"


# ------------------------------------------------------------------------------------------------ the data
def labelled_tree(root: Path, target: Path, every: int) -> dict[str, Any]:
    """A copy of the synthetic tree ``root`` in ``target`` (symlinks) in which only every ``every``-th training frame
    (in ``MS2Dataset`` order: sorted sequences of the split file, sorted frames) keeps its ground truth; the other
    training frames' depth PNGs are all zero. Validation and test sets, thermal and RGB files are links to ``root``.

    Returns ``{"labelled": [[seq, frame], ...], "unlabelled": n}``; written once (a marker file), then reused.
    """
    marker = target / "labelled_frames.json"
    if marker.is_file():
        return json.loads(marker.read_text())
    samples = MS2Dataset(root, "train", img_size=(16, 16), with_rgb=False).samples
    labelled = set(samples[::every])
    target.mkdir(parents=True, exist_ok=True)
    for entry in root.iterdir():
        if entry.name != "proj_depth" and not (target / entry.name).exists():
            if entry.is_dir():
                (target / entry.name).symlink_to(entry.resolve(), target_is_directory=True)
            else:
                (target / entry.name).write_bytes(entry.read_bytes())  # split files and the marker: plain copies
    train_seqs = {seq for seq, _ in samples}
    for seq_dir in sorted((root / "proj_depth").iterdir()):
        out = target / "proj_depth" / seq_dir.name
        if seq_dir.name not in train_seqs:
            out.parent.mkdir(parents=True, exist_ok=True)
            if not out.exists():
                out.symlink_to(seq_dir.resolve(), target_is_directory=True)
            continue
        for png in sorted(seq_dir.rglob("*.png")):
            dest = out / png.relative_to(seq_dir)
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists() or dest.is_symlink():
                dest.unlink()
            if (seq_dir.name, png.stem) in labelled:
                dest.symlink_to(png.resolve())
            else:
                shape = Image.open(png).size[::-1]
                Image.fromarray(np.zeros(shape, dtype=np.uint16)).save(dest, compress_level=1)
    info = {"labelled": sorted([list(s) for s in labelled]), "unlabelled": len(samples) - len(labelled)}
    marker.write_text(json.dumps(info, indent=1))
    return info


def random_encoder_file(seed: int, path: Path) -> Path:
    """The seed's initial student encoder (``seed_everything(seed)``, then ``build_mscrf`` as ``train_ms2`` does)."""
    if not path.is_file():
        args = cli.resolve_args(cli.build_parser().parse_args(["--synthetic", "--seed", str(seed)]))
        runtime.seed_everything(seed)
        model = build_mscrf(build.model_config(args))
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({k: v.clone() for k, v in model.encoder.state_dict().items()}, path)
    return path


# ------------------------------------------------------------------------------------------------ one run
def run_argv(
    condition: str, root: Path, seed: int, output: Path, teacher: Path, random_encoder: Path, extra: Sequence[str] = ()
) -> list[str]:
    init, align = CONDITIONS[condition]
    argv = [
        "--synthetic",
        "--data-root",
        str(root),
        "--seed",
        str(seed),
        "--output-dir",
        str(output),
        "--no-comparison",
        "--num-vis",
        "0",
    ]
    argv += ["--weights", str(random_encoder if init == "random" else teacher)]
    argv += ["--teacher-weights", str(teacher)] if align else ["--no-distill"]
    return argv + list(extra)


@torch.no_grad()
def student_alignment(output: Path, root: Path, teacher: Path, seed: int) -> dict[str, Any]:
    """Linear CKA and cosine per block between the trained student (``student.pt``, on thermal) and the teacher (on
    RGB) on each test set: how close the run's encoder came to the teacher (``proxy_study.alignment``)."""
    from proxy_study import alignment

    ckpt = load_checkpoint(output / "student.pt")
    model = build_mscrf(MSCRFConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    config = pretraining.TeacherConfig()
    teacher_encoder = build_encoder(config.backbone, img_size=model.config.img_size, **dict(config.encoder_kwargs))
    load_encoder_weights(teacher_encoder, teacher)
    args = cli.resolve_args(cli.build_parser().parse_args(["--synthetic", "--seed", str(seed)]))
    tests = {}
    for split, _ in run_config.TEST_SPLITS:
        ds = data_loader.make_dataset(args, root, split, train=False, with_rgb=True)
        items = [ds[i] for i in range(len(ds))]
        tests[split] = {k: torch.stack([it[k] for it in items]) for k in ("thermal", "rgb", "confidence")}
    return alignment(model.encoder, teacher_encoder, tests)


def _read_run(output: Path) -> dict[str, Any]:
    metrics = json.loads((output / "metrics.json").read_text())
    val, train_loss = [], {}
    for line in (output / "log.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["type"] == "val":
            val.append(record["abs_rel"])
        elif record["type"] == "train":
            for k in ("depth_loss", "distill_loss"):
                if record.get(k) is not None:
                    train_loss.setdefault(k, []).append(record[k])

    def ends(values: list[float]) -> list[float]:
        """Mean over the first and the last 10 % of the logged steps; a depth loss of exactly 0 is a batch without
        a labelled frame (no measurement), left out."""
        tenth = max(1, len(values) // 10)
        parts = [[v for v in values[:tenth] if v != 0.0], [v for v in values[-tenth:] if v != 0.0]]
        return [statistics.fmean(p) if p else float("nan") for p in parts]

    return {
        "metrics": metrics,
        "val_abs_rel": val,
        "best_epoch": 1 + min(range(len(val)), key=val.__getitem__),
        "train_loss_first_last": {k: ends(v) for k, v in train_loss.items()},
    }


# ------------------------------------------------------------------------------------------------ the study
def default_protocol() -> dict[str, Any]:
    return {
        "conditions": list(CONDITIONS),
        "fractions": list(FRACTIONS),
        "seeds": [0, 1, 2],
        "extra_flags": [],  # train_ms2.py flags added to every run (none: the main job's configuration)
        "teacher": pretraining.TeacherConfig().to_dict(),
        "frames": dict(prepare.SYNTHETIC_FRAMES),
    }


def run_study(
    protocol: Mapping[str, Any],
    out: Path,
    *,
    teacher: Path,
    parallel: int = 1,
    threads: int | None = None,
    order: str = "preconditions",
    log: Callable[..., None] = print,
) -> Path:
    """Every (seed, fraction, condition) not yet in ``out/results.json``, ``parallel`` subprocesses at a time.

    ``order``: ``"preconditions"`` runs the cells of the preconditions first (A and B at the smallest fraction and
    at 1, every seed), then F at 1 (the main job's comparison), then the rest fraction by fraction, A+HS at 1
    last; ``"fraction"`` fraction by fraction (smallest first); ``"seed"`` seed by seed.
    """
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    data = load_results(path, protocol, runs={}, trees={})
    rt = runtime.Runtime()
    roots: dict[int, Path] = {}
    for seed in protocol["seeds"]:
        args = cli.resolve_args(cli.build_parser().parse_args(["--synthetic", "--seed", str(seed)]))
        roots[seed] = prepare.prepare_synthetic(args, rt, frames=protocol["frames"])
    jobs = []
    for fraction in sorted(protocol["fractions"]):
        for seed in protocol["seeds"]:
            for condition in protocol["conditions"]:
                jobs.append((fraction, seed, condition))
    if order == "seed":
        jobs.sort(key=lambda j: (j[1], j[0]))
    elif order == "preconditions":
        low, high = min(protocol["fractions"]), max(protocol["fractions"])

        def priority(job: tuple[float, int, str]) -> int:
            fraction, _, condition = job
            if condition in ("A", "B") and fraction in (low, high):
                return 0
            if condition == "F" and fraction == high:
                return 1
            return 3 if fraction == high else 2

        jobs.sort(key=priority)  # stable: within a priority, fraction by fraction, seed by seed
    todo = [j for j in jobs if run_key(j[2], j[0], j[1]) not in data["runs"]]
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    start = time.perf_counter()

    def one(job: tuple[float, int, str]) -> None:
        fraction, seed, condition = job
        every = round(1 / fraction)
        root = roots[seed] if every == 1 else out / "trees" / f"seed{seed}_every{every}"
        random_encoder = out / "init" / f"seed{seed}_random_encoder.pt"
        key = run_key(condition, fraction, seed)
        output = out / "runs" / key.replace("/", "_")
        argv = run_argv(condition, root, seed, output, teacher, random_encoder, protocol["extra_flags"])
        output.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with open(output / "stdout.txt", "w") as stdout:
            code = subprocess.call(
                [sys.executable, str(_TRAIN), *argv], stdout=stdout, stderr=subprocess.STDOUT, env=env, cwd=_ROOT
            )
        if code != 0:
            raise RuntimeError(f"{key}: train_ms2.py exited with {code}; see {output / 'stdout.txt'}")
        wall = time.perf_counter() - t0
        row = {
            "condition": condition,
            "fraction": fraction,
            "seed": seed,
            "argv": argv,
            "wall_seconds": wall,
            **_read_run(output),
            "alignment_after": student_alignment(output, roots[seed], teacher, seed),
        }
        with lock:
            data["runs"][key] = row
            save_json(path, data)
        m = row["metrics"]
        log(
            f"{key:<18} AbsRel day {m['test_day']['abs_rel']:.4f} night {m['test_night']['abs_rel']:.4f} rain "
            f"{m['test_rainy']['abs_rel']:.4f} avg {m['avg']['abs_rel']:.4f} (best epoch {row['best_epoch']}; "
            f"{row['wall_seconds']:.0f} s; study {time.perf_counter() - start:.0f} s)",
            flush=True,
        )

    # Trees and initial encoders are written before the pool starts (two runs must not write the same file).
    lock = threading.Lock()
    for seed in protocol["seeds"]:
        random_encoder_file(seed, out / "init" / f"seed{seed}_random_encoder.pt")
        for fraction in protocol["fractions"]:
            every = round(1 / fraction)
            if every > 1:
                info = labelled_tree(roots[seed], out / "trees" / f"seed{seed}_every{every}", every)
                data["trees"][f"seed{seed}_every{every}"] = {
                    "labelled": len(info["labelled"]),
                    "unlabelled": info["unlabelled"],
                }
    with ThreadPoolExecutor(max_workers=parallel) as pool:
        for future in [pool.submit(one, job) for job in todo]:
            future.result()
    save_json(path, data)
    return path


# ------------------------------------------------------------------------------------------------ the report
def _verdict(diffs: Sequence[float]) -> str:
    """The first study's rule (``_study.sign_rule``; negative = lower error)."""
    return sign_rule(diffs, " **better**", " **worse**")


def _label(fraction: float) -> str:
    return "1" if fraction == 1.0 else f"1/{round(1 / fraction)}"


def paired(
    groups: Mapping[tuple[str, float], Mapping[int, Any]],
    a: tuple[str, float],
    b: tuple[str, float],
    metric: str = "abs_rel",
) -> dict[str, list[float]]:
    """Per split, the per-seed differences ``a - b`` of ``metric`` over the seeds both have."""
    seeds = sorted(set(groups.get(a, {})) & set(groups.get(b, {})))
    return {s: [groups[a][k]["metrics"][s][metric] - groups[b][k]["metrics"][s][metric] for k in seeds] for s in SPLITS}


def report(data: Mapping[str, Any], out: Path | None = None) -> str:
    groups: dict[tuple[str, float], dict[int, Any]] = {}
    for run in data["runs"].values():
        groups.setdefault((run["condition"], float(run["fraction"])), {})[int(run["seed"])] = run
    fractions = sorted({f for _, f in groups})
    lines = ["### Every run: test AbsRel, mean +- std over seeds (metric depth; best validation epoch)", ""]
    lines += [
        "| condition | labelled | seeds | "
        + " | ".join(SPLIT_NAMES[s] for s in SPLITS)
        + " | Avg RMSE | Avg d1 | best epoch per seed | wall s per run |",
        "|---|---|---|" + "---|" * 8,
    ]
    for f in fractions:
        for c in CONDITIONS:
            runs = groups.get((c, f))
            if not runs:
                continue
            cells = [
                "{:.4f} +- {:.4f}".format(*mean_std([r["metrics"][s]["abs_rel"] for r in runs.values()]))
                for s in SPLITS
            ]
            for metric in ("rmse", "delta1"):
                cells.append("{:.4f} +- {:.4f}".format(*mean_std([r["metrics"]["avg"][metric] for r in runs.values()])))
            best = ", ".join(str(runs[k]["best_epoch"]) for k in sorted(runs))
            wall = statistics.fmean(r["wall_seconds"] for r in runs.values())
            lines.append(f"| {c} | {_label(f)} | {len(runs)} | " + " | ".join(cells) + f" | {best} | {wall:.0f} |")
    lines += ["", "### Paired AbsRel differences (same seed), mean +- std over seeds; negative = lower error", ""]
    lines += [
        "| comparison | labelled | seeds | " + " | ".join(SPLIT_NAMES[s] for s in SPLITS) + " | per seed (Avg) |",
        "|---|---|---|" + "---|" * 5,
    ]
    comparisons = [
        ("A", "B", "the teacher's weights (A - B > 0: they help)"),
        ("F", "B", "alignment on the teacher's weights (RGB-HS - B)"),
        ("A+HS", "A", "alignment from random weights"),
        ("F", "A", "RGB-HS - A"),
    ]
    for f in fractions:
        for a, b, _ in comparisons:
            d = paired(groups, (a, f), (b, f))
            if not d["avg"]:
                continue
            cells = [f"{mean_std(d[s])[0]:+.4f} +- {mean_std(d[s])[1]:.4f}{_verdict(d[s])}" for s in SPLITS]
            per = ", ".join(f"{x:+.4f}" for x in d["avg"])
            lines.append(f"| {a} - {b} | {_label(f)} | {len(d['avg'])} | " + " | ".join(cells) + f" | {per} |")
    lines += [
        "",
        "### Data-limitedness: the same condition with fewer labels minus all labels (positive = the labels matter)",
        "",
        "| comparison | seeds | " + " | ".join(SPLIT_NAMES[s] for s in SPLITS) + " | per seed (Avg) |",
        "|---|---|" + "---|" * 5,
    ]
    for c in CONDITIONS:
        for f in fractions:
            if f == 1.0:
                continue
            d = paired(groups, (c, f), (c, 1.0))
            if not d["avg"]:
                continue
            cells = [f"{mean_std(d[s])[0]:+.4f} +- {mean_std(d[s])[1]:.4f}{_verdict(d[s])}" for s in SPLITS]
            per = ", ".join(f"{x:+.4f}" for x in d["avg"])
            lines.append(f"| {c}@{_label(f)} - {c}@1 | {len(d['avg'])} | " + " | ".join(cells) + f" | {per} |")
    lines += ["", "**better** / **worse**: |mean| larger than the std over seeds and every seed of the same sign."]
    lines += ["", "### Diagnostics (mean over seeds)", ""]
    lines += [
        "| condition | labelled | val AbsRel best / last epoch | depth loss first -> last 10 % of the logged steps | "
        "alignment loss first -> last 10 % | CKA to the teacher per block, Day | Night |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in fractions:
        for c in CONDITIONS:
            runs = list(groups.get((c, f), {}).values())
            if not runs:
                continue
            best = statistics.fmean(min(r["val_abs_rel"]) for r in runs)
            last = statistics.fmean(r["val_abs_rel"][-1] for r in runs)
            losses = []
            for k in ("depth_loss", "distill_loss"):
                if k in runs[0]["train_loss_first_last"]:
                    first = statistics.fmean(r["train_loss_first_last"][k][0] for r in runs)
                    end = statistics.fmean(r["train_loss_first_last"][k][1] for r in runs)
                    losses.append(f"{first:.3f} -> {end:.3f}")
                else:
                    losses.append("-")
            cka = []
            for split in ("test_day", "test_night"):
                nb = len(runs[0]["alignment_after"][split]["cka"])
                cka.append(
                    " / ".join(
                        f"{statistics.fmean(r['alignment_after'][split]['cka'][b] for r in runs):.3f}"
                        for b in range(nb)
                    )
                )
            lines.append(
                f"| {c} | {_label(f)} | {best:.4f} / {last:.4f} | {losses[0]} | {losses[1]} | {cka[0]} | {cka[1]} |"
            )
    text = "\n".join(lines) + "\n"
    if out is not None:
        (out / "tables.md").write_text(text)
    return text


# ------------------------------------------------------------------------------------------------ command line
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Pair-rich, label-scarce training study (docs/alignment_study.md)")
    p.add_argument("--out", type=Path, default=Path("runs/label_scarce"))
    p.add_argument("--report", action="store_true", help="only write the tables from results.json")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="[0 1 2]")
    p.add_argument("--fractions", type=float, nargs="+", default=None, help="labelled fractions [1/16 1/4 1]")
    p.add_argument("--conditions", default=None, help=f"comma-separated subset of {list(CONDITIONS)} [all]")
    p.add_argument("--extra-flags", default=None, help="train_ms2.py flags added to every run, one string")
    p.add_argument("--parallel", type=int, default=1, help="runs at a time (subprocesses) [1]")
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of each run [torch's default]")
    p.add_argument("--order", choices=("preconditions", "fraction", "seed"), default="preconditions")
    p.add_argument("--teacher", type=Path, default=None, help="the teacher file [the cached synthetic teacher]")
    a = p.parse_args(argv)
    if a.report:
        print(report(json.loads((a.out / "results.json").read_text()), a.out))
        return 0
    protocol = default_protocol()
    if a.seeds is not None:
        protocol["seeds"] = a.seeds
    if a.fractions is not None:
        protocol["fractions"] = a.fractions
    if a.conditions is not None:
        protocol["conditions"] = parse_conditions(a.conditions, CONDITIONS)
    if a.extra_flags:
        protocol["extra_flags"] = a.extra_flags.split()
    if a.teacher is not None:
        teacher = a.teacher
        protocol["teacher"] = {"file": str(a.teacher)}
    else:
        config = pretraining.TeacherConfig.from_dict(protocol["teacher"])
        teacher, _ = pretraining.cached_teacher(config, prepare.SYNTHETIC_TEACHER_CACHE)
    start = time.perf_counter()
    path = run_study(
        protocol, a.out, teacher=Path(teacher).resolve(), parallel=a.parallel, threads=a.threads, order=a.order
    )
    print(report(json.loads(path.read_text()), a.out))
    print(f"study: {path}; this invocation took {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
