"""examples/train_ms2.py end to end on a tiny synthetic MS^2 tree: mono and stereo, with and without distillation,
eval-only reproduction from student.pt and best.pt, exact resume, DDP with two CPU processes, errors and --profile.

Every run is ``train_ms2.main(argv)`` in this process (DDP: two spawned processes), on 32 x 64 images with the
``tiny`` MSCRF preset, 1-2 epochs of 2 steps.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import os
import re
import shutil
import socket
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from rgbhs import build, cli, runtime
from rgbhs import checkpoint as ckpts
from rgbhs import config as run_config
from rgbhs import log as runlog
from rgbhs import run as train_ms2
from rgbhs import train as training
from rgbhs.data import loader, png
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.data.transforms import normalize_rgb
from rgbhs.models.config import MSCRFConfig
from rgbhs.models.mscrf import MSCRF, MSCRFStereo, build_mscrf
from rgbhs.step import train_step
from rgbhs.synthetic import prepare
from thermo_distill.metrics import DEPTH_METRIC_KEYS, DISPARITY_METRIC_KEYS

TINY_FRAMES = {"train": 4, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}  # 32 / 3 / 3 x 3 images
SPLITS = ("test_day", "test_night", "test_rainy")
# A tiny student, and a teacher of another width so that the projectors (the wrapper's state) exist and train.
TEACHER_KWARGS = '{"embed_dim": 32, "depth": 4, "num_heads": 2}'


def common(root: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--data-root",
        str(root),
        "--output-dir",
        str(out),
        "--preset",
        "tiny",
        "--backbone",
        "vit_small_patch16_dinov3",
        "--img-size",
        "32",
        "64",
        "--batch-size",
        "2",
        "--max-steps",
        "2",
        "--epochs",
        "1",
        "--workers",
        "0",
        "--log-every",
        "1",
        "--num-vis",
        "1",
        *extra,
    ]


def run(argv: list[str]) -> str:
    """train_ms2.main(argv) with its stdout captured."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert train_ms2.main(argv) == 0
    return buffer.getvalue()


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def train_losses(path: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in read_log(path) if r["type"] == "train"]


@pytest.fixture(scope="module")
def mono_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """RGB-HS (Mono) through --synthetic (a small tree written under --data-root), 1 epoch of 2 steps."""
    base = tmp_path_factory.mktemp("train_ms2")
    root, out = base / "data", base / "mono"
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)
        stdout = run(["--synthetic", *common(root, out, "--teacher-kwargs", TEACHER_KWARGS)])
        again = run(["--synthetic", *common(root, base / "mono_again", "--teacher-kwargs", TEACHER_KWARGS)])
    return {"root": root, "out": out, "base": base, "stdout": stdout, "again": again}


# --------------------------------------------------------------------------------------------------- mono


def test_synthetic_writes_once_and_says_what_it_picked(mono_run: dict) -> None:
    assert (mono_run["root"] / "train_list.txt").is_file()
    assert "wrote" in mono_run["stdout"] and "reusing" in mono_run["again"]
    assert "--synthetic: a CPU-sized configuration" in mono_run["stdout"]
    assert "img-size [32, 64] (given)" in mono_run["stdout"]
    assert "random weights" in mono_run["stdout"]  # neither --weights nor --teacher-weights nor --pretrained
    # Same data, seed and flags: the same run twice gives the same numbers.
    first = json.loads((mono_run["out"] / "metrics.json").read_text())
    second = json.loads((mono_run["base"] / "mono_again" / "metrics.json").read_text())
    assert first == second


def test_the_alignment_terms_are_shown_against_the_depth_loss(mono_run: dict) -> None:
    """The first logged step prints every term's size and the alignment's share; every train row logs the share."""
    lines = [line for line in mono_run["stdout"].splitlines() if line.startswith("step ") and "alignment" in line]
    assert len(lines) == 1 and re.search(r"depth \S+ \| alignment \S+ \(\S+ % of the loss\): map \S+ x 0.5", lines[0])
    rows = [json.loads(line) for line in (mono_run["out"] / "log.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["type"] == "train"]
    assert train and all(0 < r["align_share"] < 1 for r in train)
    for r in train:
        assert r["align_share"] == pytest.approx(r["distill_loss"] / (r["depth_loss"] + r["distill_loss"]))


def test_random_init_warning_names_exactly_what_is_random() -> None:
    def ns(**kw) -> argparse.Namespace:
        return argparse.Namespace(
            **{"weights": None, "teacher_weights": None, "pretrained": False, "no_distill": False, **kw}
        )

    assert "the thermal encoder and the RGB teacher start" in training.random_init_warning(ns())
    student_only = training.random_init_warning(ns(teacher_weights=Path("t.pt")))  # the case
    assert "the thermal encoder starts" in student_only and "teacher is loaded" in student_only
    assert "random targets" not in student_only and "--teacher-weights" not in student_only
    assert "the RGB teacher starts" in training.random_init_warning(ns(weights=Path("s.pt")))
    assert training.random_init_warning(ns(weights=Path("s.pt"), teacher_weights=Path("t.pt"))) is None
    assert training.random_init_warning(ns(weights=Path("s.pt"), no_distill=True)) is None
    assert training.random_init_warning(ns(pretrained=True)) is None


def test_mono_outputs_and_table(mono_run: dict) -> None:
    out = mono_run["out"]
    for name in ("last.pt", "best.pt", "student.pt", "metrics.json", "log.jsonl", "config.yaml"):
        assert (out / name).is_file(), name
    # The resolved configuration beside the run reads back as the same run (with --synthetic's choices in it).
    again = cli.resolve_args(cli.parse_command_line(["--config", str(out / "config.yaml")]))
    # not its folder: a run made from the file writes where its own --output-dir says (issue 25 S2)
    assert again.synthetic is True and again.img_size == (32, 64) and again.output_dir is None
    assert again.teacher_kwargs == json.loads(TEACHER_KWARGS)
    assert list((out / "vis").glob("val_e001_*.png")) and list((out / "vis").glob("test_night_*.png"))
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics) == sorted([*SPLITS, "avg"])
    for split in metrics:
        assert sorted(metrics[split]) == sorted(DEPTH_METRIC_KEYS)
        assert all(math.isfinite(v) for v in metrics[split].values())
    for key in DEPTH_METRIC_KEYS:  # avg is the unweighted mean of the three sets
        assert metrics["avg"][key] == pytest.approx(sum(metrics[s][key] for s in SPLITS) / 3, rel=1e-12)
    lines = mono_run["stdout"].splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("TestSet"))
    assert "AbsRel" in lines[header] and "d<1.25^3" in lines[header] and "EPE" not in lines[header]
    day = lines[header + 1].split()
    assert day[0] == "Day" and float(day[1]) == pytest.approx(metrics["test_day"]["abs_rel"], abs=5e-4)
    assert [lines[header + k].split()[0] for k in (2, 3, 5)] == ["Night", "Rain", "Avg"]
    assert "Mean-depth baseline" in mono_run["stdout"] and "for the mean-depth predictor" in mono_run["stdout"]


def test_mono_log_holds_every_loss_term(mono_run: dict) -> None:
    records = read_log(mono_run["out"] / "log.jsonl")
    train = [r for r in records if r["type"] == "train"]
    assert [r["step"] for r in train] == [1, 2]
    for r in train:  # total = SILog + alignment; alignment = 0.5 map + 1.0 cos + 0.1 KL (paper defaults)
        assert r["loss"] == pytest.approx(r["depth_loss"] + r["distill_loss"], rel=1e-5)
        assert r["distill_loss"] == pytest.approx(0.5 * r["map_loss"] + r["cos_loss"] + 0.1 * r["kl_loss"], rel=1e-5)
        assert r["distill_loss"] > 0 and r["lr"] == pytest.approx(run_config.SYNTHETIC_CONFIG["lr"])  # --synthetic
    assert any(r["type"] == "val" for r in records)
    assert {r["type"] for r in records} >= {"test_day", "test_night", "test_rainy", "test_avg"}


def test_student_pt_is_the_thermal_model_alone(mono_run: dict) -> None:
    out = mono_run["out"]
    student = torch.load(out / "student.pt", map_location="cpu", weights_only=True)
    best = torch.load(out / "best.pt", map_location="cpu", weights_only=True)
    assert student["kind"] == "student"
    assert not {"wrapper", "optimizer", "scheduler", "teacher", "rng", "args"} & set(student)
    reference = MSCRF(MSCRFConfig.from_dict(student["model_config"]))
    assert sorted(student["model"]) == sorted(reference.state_dict())  # no teacher/projector/DDP keys
    assert not any("teacher" in k or "projector" in k or k.startswith("module.") for k in student["model"])
    reference.load_state_dict(student["model"])  # strict: exactly the thermal model
    for key, value in best["model"].items():
        assert torch.equal(student["model"][key], value), key
    assert best["wrapper"] is not None and any("projectors" in k for k in best["wrapper"])  # widths 64 -> 32
    assert not any("teacher" in k for k in best["wrapper"])
    assert {"optimizer", "scheduler", "epoch", "step", "rng"} <= set(best)


@pytest.mark.parametrize("name", ["student.pt", "best.pt"])
def test_eval_only_reproduces_metrics(mono_run: dict, name: str, tmp_path: Path) -> None:
    stdout = run(
        [
            "--eval-only",
            "--checkpoint",
            str(mono_run["out"] / name),
            "--data-root",
            str(mono_run["root"]),
            "--output-dir",
            str(tmp_path),
            "--num-vis",
            "0",
        ]
    )
    assert "TestSet" in stdout
    # img-size, depth folder, scaling come from the checkpoint; the batch size of the evaluation too (best.pt).
    expected = json.loads((mono_run["out"] / "metrics.json").read_text())
    got = json.loads((tmp_path / f"metrics_{Path(name).stem}.json").read_text())  # named after the checkpoint
    assert sorted(got) == sorted(expected)
    for split in expected:
        for key, value in expected[split].items():
            assert got[split][key] == pytest.approx(value, rel=1e-6, abs=1e-9), (split, key)


@pytest.mark.slow  # two more training runs (end to end)
def test_mono_without_distillation_and_with_weights(mono_run: dict, tmp_path: Path) -> None:
    weights = tmp_path / "encoder.pt"
    encoder = build_mscrf("tiny", img_size=(32, 64)).encoder
    torch.save({"model": encoder.state_dict()}, weights)
    out = tmp_path / "run"
    stdout = run(common(mono_run["root"], out, "--no-distill", "--weights", str(weights)))
    assert "random weights" not in stdout  # the student has weights and there is no teacher
    assert "MSCRF (Mono)" in stdout
    train = [r for r in read_log(out / "log.jsonl") if r["type"] == "train"]
    assert train and all("distill_loss" not in r and r["loss"] == r["depth_loss"] for r in train)
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=True)["wrapper"] is None


# --------------------------------------------------------------------------------------------------- stereo


@pytest.mark.slow  # a stereo training run each (end to end)
@pytest.mark.parametrize("distill", [True, False])
def test_stereo_end_to_end(mono_run: dict, tmp_path: Path, distill: bool) -> None:
    out = tmp_path / "stereo"
    extra = ["--mode", "stereo", "--max-disp", "64"] + ([] if distill else ["--no-distill"])
    stdout = run(common(mono_run["root"], out, *extra))
    metrics = json.loads((out / "metrics.json").read_text())
    for split in metrics:
        assert sorted(metrics[split]) == sorted(DEPTH_METRIC_KEYS + DISPARITY_METRIC_KEYS)
    header = next(line for line in stdout.splitlines() if line.startswith("TestSet"))
    for column in ("AbsRel", "EPE", "D1", ">1px", ">2px", ">3px"):
        assert column in header
    train = [r for r in read_log(out / "log.jsonl") if r["type"] == "train"]
    for r in train:  # MSCRF stereo loss: 0.5 * mono + 1.0 * stereo (smooth-L1 on disparity)
        assert r["depth_loss"] == pytest.approx(0.5 * r["mono_loss"] + r["stereo_loss"], rel=1e-5)
        assert ("distill_loss" in r) == distill
    student = torch.load(out / "student.pt", map_location="cpu", weights_only=True)
    reference = MSCRFStereo(MSCRFConfig.from_dict(student["model_config"]))
    reference.load_state_dict(student["model"])
    if distill:  # student.pt round-trips through --eval-only
        again = tmp_path / "eval"
        run(["--eval-only", "--checkpoint", str(out / "student.pt"), "--data-root", str(mono_run["root"]),
             "--output-dir", str(again)])  # fmt: skip
        got = json.loads((again / "metrics_student.json").read_text())  # named after the checkpoint
        for split in metrics:
            assert got[split] == pytest.approx(metrics[split], rel=1e-6, abs=1e-9)


# --------------------------------------------------------------------------------------------------- resume


@pytest.mark.slow  # training runs, interrupted and resumed (end to end)
def test_resume_continues_exactly(mono_run: dict, tmp_path: Path) -> None:
    extra = ["--teacher-kwargs", TEACHER_KWARGS, "--verification", "scale_student", "--align-layers", "1", "3"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    run(common(mono_run["root"], straight, *extra, "--epochs", "2"))
    run(common(mono_run["root"], split, *extra, "--epochs", "1"))
    first_half = train_losses(split / "log.jsonl")
    stdout = run(["--resume", str(split / "last.pt"), "--data-root", str(mono_run["root"]), "--epochs", "2"])
    assert "resumed" in stdout
    expected, got = train_losses(straight / "log.jsonl"), train_losses(split / "log.jsonl")
    assert [s for s, _ in got] == [1, 2, 3, 4] and got[:2] == first_half
    for (step_a, loss_a), (step_b, loss_b) in zip(expected, got, strict=True):
        assert step_a == step_b and loss_b == pytest.approx(loss_a, rel=1e-6, abs=1e-7), step_a
    a = torch.load(straight / "last.pt", map_location="cpu", weights_only=True)
    b = torch.load(split / "last.pt", map_location="cpu", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"] == 4
    for key in a["model"]:
        torch.testing.assert_close(b["model"][key], a["model"][key], rtol=1e-5, atol=1e-6)
    for key in a["wrapper"]:
        torch.testing.assert_close(b["wrapper"][key], a["wrapper"][key], rtol=1e-5, atol=1e-6)
    assert b["scheduler"]["last_epoch"] == a["scheduler"]["last_epoch"] == 2
    expected_metrics = json.loads((straight / "metrics.json").read_text())
    got_metrics = json.loads((split / "metrics.json").read_text())
    for name, values in expected_metrics.items():
        assert got_metrics[name] == pytest.approx(values, rel=1e-5), name


def test_a_train_checkpoint_keeps_the_keys_of_version_1(mono_run: dict) -> None:
    """The run state (rgbhs.checkpoint.RunState) goes into last.pt under the keys, in the order, that train
    checkpoints have had since version 1 (so that those of before resume, and new ones load in the code of before),
    and reads back from them as it was written."""
    last = torch.load(mono_run["out"] / "last.pt", map_location="cpu", weights_only=True)
    assert list(last) == [
        "format", "version", "kind", "model_config", "model", "wrapper", "optimizer", "scheduler", "scaler",
        "epoch", "step", "best_val", "best_epoch", "val_metrics", "train_depth_sum", "train_depth_count",
        "train_mean_depth", "rng", "args", "settings"]  # fmt: skip
    written = ckpts.RunState.from_checkpoint(last).to_checkpoint()
    assert written == {k: last[k] for k in written} and (last["epoch"], last["step"]) == (1, 2)


# --------------------------------------------------------------------------------------------------- DDP


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, argv: list[str]) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    with contextlib.redirect_stdout(io.StringIO()):
        train_ms2.main(argv)


@pytest.mark.slow  # two spawned DDP processes, each a training run
@pytest.mark.skipif(not dist.is_available() or sys.platform == "win32", reason="needs torch.distributed with gloo")
def test_ddp_two_processes_match_one(mono_run: dict, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    argv = common(mono_run["root"], out, "--teacher-kwargs", TEACHER_KWARGS)
    mp.spawn(_ddp_worker, args=(2, _free_port(), argv), nprocs=2, join=True)
    assert (out / "student.pt").is_file() and not list(out.glob("*.tmp"))
    train = [r for r in read_log(out / "log.jsonl") if r["type"] == "train"]
    assert [r["step"] for r in train] == [1, 2]  # logged once (rank 0), losses averaged over the two ranks
    # All-reduced test metrics of the two ranks == one process evaluating the same weights.
    single = tmp_path / "single"
    run(["--eval-only", "--checkpoint", str(out / "student.pt"), "--data-root", str(mono_run["root"]),
         "--output-dir", str(single)])  # fmt: skip
    expected = json.loads((single / "metrics_student.json").read_text())
    got = json.loads((out / "metrics.json").read_text())
    for split in expected:
        assert got[split] == pytest.approx(expected[split], rel=1e-5, abs=1e-7), split


# --------------------------------------------------------------------------------------------------- flags


def test_synthetic_configuration_and_overrides() -> None:
    parser = cli.build_parser()
    args = cli.resolve_args(parser.parse_args(["--synthetic"]))
    assert (args.preset, args.img_size, args.mode, args.no_distill) == ("tiny", (64, 160), "mono", False)
    assert args.lr == run_config.SYNTHETIC_CONFIG["lr"] and args.teacher_backbone == args.backbone
    args = cli.resolve_args(parser.parse_args(["--synthetic", "--batch-size", "3", "--lr", "2e-4"]))
    assert (args.batch_size, args.lr, args.preset) == (3, 2e-4, "tiny")
    args = cli.resolve_args(parser.parse_args(["--synthetic", "--backbone", "vit_large_patch16_dinov3"]))
    assert (args.preset, args.encoder_kwargs) == ("vit_l", None)  # an explicit backbone replaces the tiny one
    args = cli.resolve_args(parser.parse_args(["--synthetic", "--mode", "stereo"]))
    assert (args.max_disp, args.matching_features) == (32, None)  # None: the config's default ("stem")
    config = build.model_config(
        cli.resolve_args(parser.parse_args(["--synthetic", "--mode", "stereo", "--matching-features", "encoder"]))
    )
    assert (config.stereo, config.max_disp, config.matching_features) == (True, 32, "encoder")
    real = cli.resolve_args(parser.parse_args(["--data-root", ".", "--mode", "stereo"]))
    assert (real.img_size, real.epochs, real.batch_size, real.lr, real.max_steps) == ((256, 640), 40, 4, 1e-4, 5000)
    assert real.backbone == real.teacher_backbone == "vit_base_patch16_dinov3" and real.preset == "vit_b"


def test_clear_errors(mono_run: dict, tmp_path: Path) -> None:
    root = str(mono_run["root"])
    with pytest.raises(ValueError, match="--data-root PATH"):
        train_ms2.main(["--epochs", "1"])
    with pytest.raises(FileNotFoundError, match="--data-root"):
        train_ms2.main(["--data-root", str(tmp_path / "missing")])
    with pytest.raises(ValueError, match="--eval-only needs --checkpoint"):
        train_ms2.main(["--data-root", root, "--eval-only"])
    with pytest.raises(ValueError, match="no alignment term"):
        train_ms2.main(["--data-root", root, "--no-map", "--no-latent"])
    with pytest.raises(ValueError, match="multiples of 16"):
        train_ms2.main(["--data-root", root, "--img-size", "30", "64"])
    with pytest.raises(FileNotFoundError, match="--weights"):
        train_ms2.main(["--data-root", root, "--weights", str(tmp_path / "none.pt")])
    with pytest.raises(ValueError, match="holds a mono model"):
        train_ms2.main(["--eval-only", "--checkpoint", str(mono_run["out"] / "student.pt"), "--mode", "stereo",
                        "--data-root", root])  # fmt: skip
    junk = tmp_path / "junk.pt"
    torch.save({"weights": torch.zeros(1)}, junk)
    with pytest.raises(ValueError, match="not a checkpoint of examples/train_ms2.py"):
        train_ms2.main(["--eval-only", "--checkpoint", str(junk), "--data-root", root])
    cut = tmp_path / "cut.pt"  # a student.pt cut short by a failed copy: damaged, not "untrusted"
    cut.write_bytes((mono_run["out"] / "student.pt").read_bytes()[:5000])
    with pytest.raises(ValueError, match=r"cannot read checkpoint: .*cut\.pt is damaged") as info:
        train_ms2.main(["--eval-only", "--checkpoint", str(cut), "--data-root", root])
    assert "weights_only=False" not in str(info.value)
    with pytest.raises(ValueError, match="--resume needs last.pt or best.pt"):
        train_ms2.main(["--resume", str(mono_run["out"] / "student.pt"), "--data-root", root,
                        "--output-dir", str(tmp_path / "r")])  # fmt: skip
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "train_list.txt").write_text("seq\n")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        train_ms2.main(["--synthetic", "--data-root", str(tmp_path / "real"), "--output-dir", str(tmp_path / "o")])
    with pytest.raises(SystemExit):
        train_ms2.main(["--verification", "sometimes"])  # argparse: not one of the choices


def test_profile_counts_params_flops_and_time(tmp_path: Path) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    flags = ["--profile", "--preset", "tiny", "--backbone", "vit_small_patch16_dinov3", "--output-dir", str(tmp_path)]
    flags.append("--no-onnx")  # the ONNX export and its timing: tests/test_export.py
    stdout = run([*flags, "--img-size", "32", "64"])
    assert "M parameters" in stdout and "FLOPs" in stdout and "ms per image" in stdout
    got = json.loads((tmp_path / "profile.json").read_text())
    model = build_mscrf("tiny", img_size=(32, 64)).eval()
    assert got["params_m"] == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6, rel=1e-12)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:  # one image through the whole thermal model
        model(torch.randn(1, 3, 32, 64))
    assert got["flops_g"] == pytest.approx(counter.get_total_flops() / 1e9, rel=1e-9)
    assert got["macs_g"] == pytest.approx(got["flops_g"] / 2) and got["ms_per_image"] > 0
    # The encoder alone, counted by hand (2 FLOPs a multiply-add): 4 blocks of qkv + proj + MLP 4x and attention
    # over 8 patch + 5 prefix tokens; the decoder comes on top.
    n, d = 8 + 5, 64
    encoder = 4 * (2 * n * (4 * d * d + 8 * d * d) + 2 * 2 * n * n * d)
    assert got["flops_g"] * 1e9 > encoder
    run([*flags, "--img-size", "32", "64", "--mode", "stereo"])
    stereo = json.loads((tmp_path / "profile.json").read_text())
    assert stereo["params_m"] > got["params_m"] and stereo["flops_g"] > got["flops_g"]  # two views, cost volumes


# --------------------------------------------------------------------------------------------------- data loading


@pytest.mark.slow  # a training run with a loader worker process
def test_preprocess_device_with_a_worker_gives_the_same_run(mono_run: dict, tmp_path: Path) -> None:
    """--preprocess device (normalization and confidence batched on the device, here the CPU) in one persistent
    loader worker: the same run as the worker-side preprocessing in the main process, up to float32 rounding."""
    argv = common(mono_run["root"], tmp_path / "device", "--teacher-kwargs", TEACHER_KWARGS, "--preprocess", "device")
    argv[argv.index("--workers") + 1] = "1"
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)
        stdout = run(["--synthetic", *argv])
    decoder = png.resolve_png_decoder()  # the start line names the PNG decoder in use
    assert f"1 loader worker(s) a process (preprocessing on the device, PNGs decoded by {decoder})" in stdout
    worker_side = f"0 loader worker(s) a process (preprocessing on the workers, PNGs decoded by {decoder})"
    assert worker_side in mono_run["stdout"]
    expected = json.loads((mono_run["out"] / "metrics.json").read_text())
    got = json.loads((tmp_path / "device" / "metrics.json").read_text())
    for split in expected:
        for key, value in expected[split].items():
            assert got[split][key] == pytest.approx(value, rel=1e-4, abs=1e-6), (split, key)


def test_default_workers_follow_the_affinity_and_the_processes_per_node(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    for cpus, expected in ((1, 0), (2, 1), (9, 8), (64, loader.WORKERS_CAP)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda _pid, n=cpus: set(range(n)))
        assert loader.default_workers() == expected
    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: set(range(32)))
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert loader.default_workers() == 7
    args = cli.resolve_args(cli.build_parser().parse_args(["--synthetic"]))
    assert args.preprocess == "worker"
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["--preprocess", "gpu"])


# --------------------------------------------------------------------------------------------------- issue 11


def _strict_json(text: str) -> object:
    def refuse(constant: str) -> None:
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def two_epochs(mono_run: dict) -> dict:
    """An uninterrupted 2-epoch run (epoch 2 improves: val AbsRel 1.10 -> 0.40), the reference of the kill tests."""
    out = mono_run["base"] / "two_epochs"
    run(common(mono_run["root"], out, "--teacher-kwargs", TEACHER_KWARGS, "--epochs", "2"))
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=True)["best_epoch"] == 2
    return {"root": mono_run["root"], "out": out}


class _Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so nothing in the script handles it."""


def _killed_run(root: Path, out: Path, monkeypatch: pytest.MonkeyPatch, name: str, epoch: int) -> None:
    """Train 2 epochs, 'killed' when the script is about to replace ``name`` with the state of ``epoch``."""
    save = ckpts.atomic_save

    def killing_save(obj, path):
        if path.name == name and isinstance(obj, dict) and obj.get("epoch") == epoch:
            raise _Killed
        save(obj, path)

    with monkeypatch.context() as patch:
        patch.setattr(training, "atomic_save", killing_save)  # the training loop's saves
        with pytest.raises(_Killed), contextlib.redirect_stdout(io.StringIO()):
            train_ms2.main(common(root, out, "--teacher-kwargs", TEACHER_KWARGS, "--epochs", "2"))


@pytest.mark.slow  # the 2-epoch run (two_epochs) and a killed one
def test_kill_while_best_is_written_keeps_the_best_epoch(two_epochs: dict, tmp_path: Path, monkeypatch) -> None:
    """Item 5. last.pt (epoch 2, "best epoch 2") is written, the kill comes before best.pt is replaced: before,
    --resume exited 0 with student.pt = epoch 1. Now the resume repairs best.pt from last.pt."""
    out = tmp_path / "killed"
    _killed_run(two_epochs["root"], out, monkeypatch, "best.pt", 2)
    assert torch.load(out / "best.pt", map_location="cpu", weights_only=True)["epoch"] == 1  # the files disagree
    stdout = run(["--resume", str(out / "last.pt"), "--data-root", str(two_epochs["root"])])
    assert "repaired" in stdout and "best.pt" in stdout
    for name in ("best.pt", "student.pt"):
        assert torch.load(out / name, map_location="cpu", weights_only=True)["epoch"] == 2, name
    expected = json.loads((two_epochs["out"] / "metrics.json").read_text())
    got = json.loads((out / "metrics.json").read_text())
    for split, values in expected.items():
        assert got[split] == pytest.approx(values, rel=1e-6), split


@pytest.mark.slow  # the 2-epoch run (two_epochs) and a killed one
def test_kill_mid_epoch_resume_leaves_no_duplicated_log_rows(two_epochs: dict, tmp_path: Path, monkeypatch) -> None:
    """Errors list. Killed after epoch 2 was logged but before its last.pt: the resume redoes epoch 2 and, before,
    appended its rows a second time."""
    out = tmp_path / "killed"
    _killed_run(two_epochs["root"], out, monkeypatch, "last.pt", 2)
    assert [r["step"] for r in read_log(out / "log.jsonl") if r["type"] == "train"] == [1, 2, 3, 4]
    run(["--resume", str(out / "last.pt"), "--data-root", str(two_epochs["root"])])
    rows = read_log(out / "log.jsonl")
    keys = [(r["type"], r["step"]) for r in rows]
    assert len(keys) == len(set(keys)), keys
    got, expected = train_losses(out / "log.jsonl"), train_losses(two_epochs["out"] / "log.jsonl")
    assert [s for s, _ in got] == [s for s, _ in expected] == [1, 2, 3, 4]
    assert [v for _, v in got] == pytest.approx([v for _, v in expected], rel=1e-6)
    assert [r["step"] for r in rows if r["type"] == "val"] == [2, 4]


@pytest.mark.slow  # resumes of the 2-epoch run
def test_resume_applies_lr_weight_decay_epochs_and_refuses_architecture(two_epochs: dict, tmp_path: Path) -> None:
    """Item 6. Before, --lr and --weight-decay given with --resume were recorded as applied and ignored (the loaded
    optimizer kept its values) and --backbone was ignored."""
    last, root = two_epochs["out"] / "last.pt", str(two_epochs["root"])
    out = tmp_path / "more"
    argv = ["--resume", str(last), "--data-root", root, "--output-dir", str(out), "--num-vis", "0"]
    stdout = run([*argv, "--epochs", "3", "--lr", "1e-3", "--weight-decay", "0.05"])
    assert "--lr 0.001 applied (was 0.0001)" in stdout and "--weight-decay 0.05 applied (was 0.01)" in stdout
    assert "--epochs 3 applied (was 2)" in stdout
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["epoch"] == 3 and ckpt["args"]["lr"] == 1e-3 and ckpt["args"]["weight_decay"] == 0.05
    assert all(g["weight_decay"] == 0.05 for g in ckpt["optimizer"]["param_groups"])
    # the cosine schedule (T_0 = 10, eta_min = 1e-6) keeps its position (epoch 3) and restarts from the new base
    lr = [r["lr"] for r in read_log(out / "log.jsonl") if r["type"] == "train"]
    assert lr == pytest.approx([1e-6 + (1e-3 - 1e-6) * (1 + math.cos(math.pi * 2 / 10)) / 2] * 2)
    assert (out / "best.pt").is_file()  # the best of the first folder, copied
    for flags, message in (
        (["--backbone", "vit_base_patch16_dinov3"], "architecture of a resumed run cannot change"),
        (["--img-size", "64", "128"], "architecture of a resumed run cannot change"),
        (["--no-distill"], "architecture of a resumed run cannot change"),
        (["--weights", str(last)], "the student's weights come from"),
    ):
        with pytest.raises(ValueError, match=message):
            train_ms2.main([*argv, *flags])


@pytest.mark.slow  # reads the 2-epoch run (two_epochs)
def test_eval_only_never_overwrites_the_training_metrics(two_epochs: dict) -> None:
    """Item 7. Before, --eval-only --checkpoint run/last.pt wrote run/metrics.json (student.pt's result)."""
    out = two_epochs["out"]
    before = (out / "metrics.json").read_bytes()
    stdout = run(["--eval-only", "--checkpoint", str(out / "last.pt"), "--data-root", str(two_epochs["root"])])
    assert (out / "metrics.json").read_bytes() == before
    assert f"wrote {out / 'metrics_last.json'}" in stdout
    _strict_json((out / "metrics_last.json").read_text())


def test_outputs_are_strict_json(mono_run: dict) -> None:
    """Item 8: NaN used to be written as a bare NaN (not JSON); the writers now refuse or write null."""
    _strict_json((mono_run["out"] / "metrics.json").read_text())
    for line in (mono_run["out"] / "log.jsonl").read_text().splitlines():
        _strict_json(line)
    buffer = io.StringIO()
    logger = runlog.Logger.__new__(runlog.Logger)
    logger.active, logger.file, logger.writer = True, buffer, None
    logger.log("train", 1, {"loss": math.nan})
    assert _strict_json(buffer.getvalue())["loss"] is None


def test_non_finite_weights_end_the_run(mono_run: dict, tmp_path: Path) -> None:
    """Item 8. Before, --weight-decay inf was accepted and the run exited 0 with 211 of 226 tensors non-finite."""
    net = torch.nn.Linear(2, 2)
    with torch.no_grad():
        net.weight[0, 0] = math.nan
    with pytest.raises(FloatingPointError, match=r"1 of 2 weight tensors are non-finite after step 7 \(epoch 3\)"):
        training._check_finite_weights(net, 7, 2)
    with pytest.raises(FloatingPointError, match="step"):  # an lr that blows the weights up: stops, naming the step
        train_ms2.main(common(mono_run["root"], tmp_path / "nan", "--no-distill", "--lr", "1e30"))
    assert not (tmp_path / "nan" / "student.pt").exists()


def test_full_disk_says_so_and_leaves_no_tmp(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "last.pt"
    target.write_bytes(b"previous")

    def full(obj, file):
        file.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckpts.torch, "save", full)
    with pytest.raises(OSError, match=f"no space left on device while writing {target}"):
        ckpts.atomic_save({"x": 1}, target)
    assert target.read_bytes() == b"previous" and not list(tmp_path.glob("*.tmp"))


def test_more_clear_errors(mono_run: dict, tmp_path: Path) -> None:
    """The errors list: each used to be accepted (and fail later, or give NaN) or to fail deep inside a library."""
    root = str(mono_run["root"])
    base = common(mono_run["root"], tmp_path / "o")
    for flags, message in (
        (["--weight-decay", "inf"], "--weight-decay must be a finite number"),
        (["--temperature", "1e-45"], "--temperature must be a finite number >= 0.0001"),
        (["--lambda-map", "0", "--lambda-cos", "0", "--lambda-kl", "0"], "leave no alignment term"),
        (["--backbone", "resnet50"], "--backbone resnet50: not a timm ViT"),
        (["--backbone", "vit_no_such_model"], "--backbone vit_no_such_model: not a timm model"),
        (["--encoder-kwargs", '{"embed_dimm": 8}'], "embed_dimm"),
    ):
        with pytest.raises(ValueError, match=message):
            train_ms2.main([*base, *flags])
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()) as err:
        train_ms2.main([*base, "--encoder-kwargs", "{embed_dim: 8}"])
    assert "--encoder-kwargs: not valid JSON" in err.getvalue()
    # --output-dir a file, or not writable
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        train_ms2.main([*base, "--output-dir", str(a_file)])
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ValueError, match="is not writable"):
            train_ms2.main([*base, "--output-dir", str(locked)])
    # a checkpoint of the right format without some keys
    ckpt = torch.load(mono_run["out"] / "last.pt", map_location="cpu", weights_only=True)
    del ckpt["optimizer"], ckpt["rng"]
    damaged = tmp_path / "damaged.pt"
    torch.save(ckpt, damaged)
    with pytest.raises(ValueError, match=r"without \['optimizer', 'rng'\]"):
        train_ms2.main(["--resume", str(damaged), "--data-root", root])
    # a val split without any valid ground-truth pixel fails at start, naming the split
    blank = tmp_path / "blank"
    shutil.copytree(mono_run["root"], blank)
    val_sequences = (blank / "val_list.txt").read_text().split()
    for sequence in val_sequences:
        for path in (blank / "proj_depth" / sequence).rglob("*.png"):
            cv2.imwrite(str(path), np.zeros(cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape, np.uint16))
    with pytest.raises(ValueError, match="the val split .* has no valid ground-truth pixel"):
        train_ms2.main(common(blank, tmp_path / "o2"))


def test_synthetic_tree_is_cached_by_its_spec_and_writer(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--synthetic without --data-root: the tree is written once into --data-cache/<key> and reused; a leftover
    partial folder or a folder without the marker is not taken for a tree; another spec is another key."""
    frames = {"train": 1, "val": 1, "test_day": 1, "test_night": 1, "test_rainy": 1}
    args = argparse.Namespace(seed=0, img_size=(16, 40), data_root=None, data_cache=tmp_path / "cache")
    rt = runtime.Runtime()
    root = prepare.prepare_synthetic(args, rt, frames=frames)
    assert root.parent == tmp_path / "cache" and (root / prepare.SYNTHETIC_MARKER).is_file()
    assert "wrote" in capsys.readouterr().out
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [root.name]  # no partial folder left
    first = {p: p.stat().st_mtime_ns for p in root.rglob("*.png")}
    assert prepare.prepare_synthetic(args, rt, frames=frames) == root
    assert "reusing" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*.png")} == first  # not rewritten
    items = MS2Dataset(root, "train", img_size=(16, 40))
    assert len(items) == 8 and items[0]["thermal"].shape == (3, 16, 40)

    (root / prepare.SYNTHETIC_MARKER).unlink()  # as if a run died while writing it in place
    assert prepare.prepare_synthetic(args, rt, frames=frames) == root
    assert "wrote" in capsys.readouterr().out and (root / prepare.SYNTHETIC_MARKER).is_file()

    args.seed = 1
    other = prepare.prepare_synthetic(args, rt, frames=frames)
    assert other != root and other.parent == root.parent


# --------------------------------------------------------------------------------------------------- precision


def _no_bf16_gpu(monkeypatch: pytest.MonkeyPatch, bf16: bool) -> None:
    """Make resolve_args see a CUDA device, with or without bfloat16 (nothing runs on it)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: bf16)


def test_amp_and_teacher_dtype_resolve_per_device(monkeypatch: pytest.MonkeyPatch) -> None:
    """--amp {bf16,fp16,off,auto}; --amp alone is auto; the default is bf16 only on a CUDA device with bfloat16."""
    parser = cli.build_parser()

    def resolved(*argv: str) -> tuple[str, str]:
        args = cli.resolve_args(parser.parse_args(["--synthetic", *argv]))
        return args.amp, args.teacher_dtype

    # the CPU (this machine): off by default, so that --synthetic prints the numbers it printed before
    assert resolved() == ("off", "float32")
    assert resolved("--amp") == ("bf16", "float32")  # as the old switch on the CPU
    assert resolved("--amp", "auto") == resolved("--amp") and resolved("--amp", "off")[0] == "off"
    assert resolved("--amp", "fp16", "--teacher-dtype", "bfloat16") == ("fp16", "bfloat16")
    assert parser.parse_args(["--amp", "--epochs", "3"]).amp == "auto"  # the bare flag does not eat the next one
    with pytest.raises(SystemExit):
        parser.parse_args(["--amp", "fp32"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--teacher-dtype", "bf16"])
    with pytest.raises(ValueError, match="no teacher to run"):
        resolved("--no-distill", "--teacher-dtype", "bfloat16")
    assert resolved("--no-distill")[1] == "float32"  # the default is no contradiction

    with monkeypatch.context() as m:
        _no_bf16_gpu(m, bf16=True)  # Ampere or newer
        assert resolved() == ("bf16", "float32") and resolved("--amp") == ("bf16", "float32")
        assert resolved("--amp", "fp16")[0] == "fp16" and resolved("--amp", "off")[0] == "off"
    with monkeypatch.context() as m:
        _no_bf16_gpu(m, bf16=False)  # e.g. a V100 or T4
        assert resolved() == ("off", "float32")
        assert resolved("--amp") == ("fp16", "float32")  # auto falls back to fp16 (with the GradScaler)
        with pytest.raises(ValueError, match="--amp bf16: .*no bfloat16 support.*--amp fp16"):
            resolved("--amp", "bf16")
        with pytest.raises(ValueError, match="--teacher-dtype bfloat16: .*no bfloat16 support"):
            resolved("--teacher-dtype", "bfloat16")


def test_amp_of_config_files_and_of_old_checkpoints(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A config.yaml of a run before --amp took a value says amp: true/false; checkpoints say True/False in their
    saved args. Both still resolve: true in a file means --amp (auto); a saved True means what it meant when saved
    (fp16 + GradScaler on CUDA, bf16 on the CPU), so that a resumed run continues in the same precision."""
    for text, expected in (("amp: true", "bf16"), ("amp: false", "off"), ("amp: fp16", "fp16"), ("amp: off", "off")):
        (tmp_path / "run.yaml").write_text(text + "\nsynthetic: true\n")
        args = cli.resolve_args(cli.parse_command_line(["--config", str(tmp_path / "run.yaml")]))
        assert args.amp == expected, text
    (tmp_path / "run.yaml").write_text("amp: fp8\n")
    with pytest.raises(ValueError, match="amp: expected one of auto, bf16, fp16, off, got 'fp8'"):
        cli.parse_command_line(["--config", str(tmp_path / "run.yaml")])
    # The resolved config a run writes reads back as the same precision.
    args = cli.resolve_args(cli.build_parser().parse_args(["--synthetic", "--amp", "--teacher-dtype", "float16"]))
    run_config.write_resolved_config(args, cli.build_parser(), tmp_path / "config.yaml")
    again = cli.resolve_args(cli.parse_command_line(["--config", str(tmp_path / "config.yaml")]))
    assert (again.amp, again.teacher_dtype) == ("bf16", "float16")

    parser = cli.build_parser()

    def restored(saved_amp: object, *argv: str) -> str:
        return cli.resolve_args(parser.parse_args(["--synthetic", *argv]), {"amp": saved_amp}).amp

    assert (restored(True), restored(False), restored("fp16"), restored(None)) == ("bf16", "off", "fp16", "off")
    assert restored(True, "--amp", "off") == "off"  # a flag given again wins over the checkpoint
    old = {"amp": False, "mode": "mono"}  # no teacher_dtype key: the default
    assert cli.resolve_args(parser.parse_args(["--synthetic"]), old).teacher_dtype == "float32"
    with monkeypatch.context() as m:
        _no_bf16_gpu(m, bf16=True)
        assert (restored(True), restored(False), restored("bf16")) == ("fp16", "off", "bf16")


def _tiny_step_args(*argv: str) -> argparse.Namespace:
    return cli.resolve_args(
        cli.build_parser().parse_args(
            ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--teacher-kwargs", TEACHER_KWARGS, *argv]
        )
    )


def _tiny_batch(batch: int = 2, size: tuple[int, int] = (32, 64)) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "thermal": torch.randn(batch, 3, *size, generator=g),
        "rgb": normalize_rgb(255.0 * torch.rand(batch, 3, *size, generator=g)),  # as the reader's
        "confidence": torch.rand(batch, generator=g),
        "depth": 1.0 + 30.0 * torch.rand(batch, 1, *size, generator=g),
    }


@pytest.mark.slow  # dynamo traces the whole step: ~15 s of CPU
def test_the_whole_training_step_traces_as_one_graph() -> None:
    """Dynamo traces the RGB-HS step's forward (student with the hooks, teacher, alignment, SILog on depth with
    lidar-like holes) as one graph without a break (SILog broke it three times on its valid pixels). Mono only, as
    tracing costs ~15 s here: the stereo loss's own trace, and both losses' equality with eager, are in test_mscrf
    (and benchmarks/bench_step.py checks the compiled steps' losses, stereo included)."""
    torch.manual_seed(0)
    args = _tiny_step_args()
    student = build.build_student(args)
    teacher = build.build_teacher(args, student.config)
    hs = build.build_supervision(args, teacher, student)
    batch = _tiny_batch()
    batch["depth"][:, :, :8] = 0.0  # the valid pixels are data-dependent
    torch._dynamo.reset()
    explained = torch._dynamo.explain(build.TrainNet(student, hs, stereo=False).train())(batch)
    hs.remove()
    assert (explained.graph_count, explained.graph_break_count) == (1, 0), explained.break_reasons


def test_a_bf16_training_step_gives_finite_float32_losses() -> None:
    """--amp bf16 on the CPU: the encoder's matmuls run in bfloat16, every loss is float32 and finite, the
    gradients reach the student and the projectors, and the losses stay near the float32 step's."""
    torch.manual_seed(0)
    args = _tiny_step_args("--amp", "bf16")
    device = torch.device("cpu")
    student = build.build_student(args)
    teacher = build.build_teacher(args, student.config)
    hs = build.build_supervision(args, teacher, student)
    net = build.TrainNet(student, hs, stereo=False).train()
    batch = _tiny_batch()
    encoder_dtypes: list[torch.dtype] = []
    linear = student.encoder.blocks[0].mlp.fc1  # a block's output is float32 (the residual stream), its matmuls not
    handle = linear.register_forward_hook(lambda m, i, o: encoder_dtypes.append(o.dtype))
    try:
        with build.autocast(args, device):
            losses = net(batch)
        with torch.no_grad():  # the same weights and batch in float32 (the student's forwards are captured: clear)
            with build.autocast(_tiny_step_args("--amp", "off"), device):
                reference = build.TrainNet(student, None, stereo=False)(batch)
    finally:
        handle.remove()
    assert encoder_dtypes == [torch.bfloat16, torch.float32]  # the bf16 step, then the float32 reference
    assert build.amp_mode(args, device) == "bf16"
    for name in ("loss", "depth_loss", "distill_loss", "map_loss", "cos_loss", "kl_loss"):
        assert losses[name].dtype == torch.float32, name
        assert torch.isfinite(losses[name]), name
    assert float(losses["distill_loss"].detach()) > 0
    assert float(losses["depth_loss"].detach()) == pytest.approx(float(reference["depth_loss"]), rel=0.05)
    losses["loss"].backward()
    for name, module in (("student", student.encoder), ("projectors", hs)):
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert grads and all(g is not None and torch.isfinite(g).all() for g in grads), name
        assert any(float(g.abs().sum()) > 0 for g in grads), name
    assert all(p.grad is None for p in teacher.parameters())  # frozen
    hs.remove()


def test_the_training_step_frees_the_gradients_and_trains_as_the_loop_did() -> None:
    """rgbhs.step.train_step (the loop's, bench_step's and proxy_study's step) leaves no gradient behind it, does
    not add gradients left by a backward before it to its own, and two steps of it give bit for bit the losses and
    weights of the loop's order before it (forward, zero_grad, backward, AdamW step), from the same initialization."""

    def built() -> tuple[torch.nn.Module, torch.optim.Optimizer, object]:
        torch.manual_seed(0)
        student = build.build_student(args)
        hs = build.build_supervision(args, build.build_teacher(args, student.config), student)
        net = build.TrainNet(student, hs, stereo=False).train()
        return net, torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-3), hs

    args, cpu, batch = _tiny_step_args(), torch.device("cpu"), _tiny_batch()
    (net, optimizer, hs), (ref, ref_optimizer, ref_hs) = built(), built()
    for index in range(2):
        if index == 1:  # a stray backward between steps: its gradients must not reach the next step's update
            (sum(p.sum() for p in net.parameters() if p.requires_grad) * 1e3).backward()
        losses = train_step(net, batch, optimizer, args, cpu)
        assert all(p.grad is None for p in net.parameters())
        with build.autocast(args, cpu):
            expected = ref(batch)
        ref_optimizer.zero_grad(set_to_none=True)
        expected["loss"].backward()
        ref_optimizer.step()
        assert {k: float(v.detach()) for k, v in losses.items()} == {k: float(v.detach()) for k, v in expected.items()}
    hs.remove()
    ref_hs.remove()
    for (name, got), want in zip(net.state_dict().items(), ref.state_dict().values(), strict=True):
        assert torch.equal(got, want), name


@pytest.mark.slow  # two training runs end to end (the refusal itself is tested in test_cli_inputs.py)
def test_a_run_is_replaced_only_by_itself_or_with_overwrite(mono_run: dict, tmp_path: Path) -> None:
    """`--config <run>/config.yaml --lr 0.002` into that run's folder stops before anything is trained or written
    (at fc1e028 it trained into the folder and replaced student.pt, best.pt, last.pt, metrics.json, exit 0); the same
    command twice into one folder reruns the run (the README's main job, run again)."""
    out = mono_run["out"]
    before = {name: (out / name).read_bytes() for name in ("student.pt", "metrics.json", "config.yaml")}
    # a tree of its own for the reruns: --synthetic --data-root writes the tree for its flags (the fixture's is shared)
    # --teacher-kwargs: no synthetic teacher is pretrained to initialize the student (into the working folder)
    argv = [
        "--synthetic",
        *common(tmp_path / "data", tmp_path / "again", "--no-distill", "--teacher-kwargs", TEACHER_KWARGS),
    ]
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)  # the fixture's frames: its tree is reused as it is
        with pytest.MonkeyPatch.context() as before_any_work:  # refused before the tree or a teacher is prepared

            def prepared(*_: object) -> None:
                raise AssertionError("the refused run prepared its synthetic data first")

            before_any_work.setattr(train_ms2, "prepare_synthetic", prepared)
            with pytest.raises(
                ValueError, match=r"holds another run \(student.pt, metrics.json, best.pt, last.pt; lr "
            ):
                run(["--config", str(out / "config.yaml"), "--lr", "0.002", "--output-dir", str(out)])
        assert {name: (out / name).read_bytes() for name in before} == before
        run(argv)
        assert "holds a run of this same configuration: running it again replaces its files" in run(argv)


@pytest.mark.slow  # a training run end to end (the step itself: test_the_training_step_frees_the_gradients_...)
def test_the_loop_frees_the_previous_steps_gradients_before_the_next_forward(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At every forward of a training run (2 steps of 1 epoch) no parameter holds a gradient: the previous step's
    are freed before it, not after it (at fc1e028 the loop called zero_grad after the forward, and the second
    forward ran with the first step's gradients held)."""
    held: list[int] = []
    forward = build.TrainNet.forward

    def recording(self, batch):  # type: ignore[no-untyped-def]
        if self.training:
            held.append(sum(p.grad is not None for p in self.parameters()))
        return forward(self, batch)

    monkeypatch.setattr(build.TrainNet, "forward", recording)
    monkeypatch.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)
    # --teacher-kwargs: no synthetic teacher is pretrained to initialize the student (35 s, into the working folder)
    run(
        [
            "--synthetic",
            *common(tmp_path / "data", tmp_path / "out", "--no-distill", "--teacher-kwargs", TEACHER_KWARGS),
        ]
    )
    assert held == [0, 0]


@pytest.mark.slow  # an fp16 training run
def test_fp16_run_keeps_its_grad_scaler_and_old_checkpoints_still_load(mono_run: dict, tmp_path: Path) -> None:
    """End to end on the CPU: --amp fp16 trains with a GradScaler (its state in last.pt) and saves amp "fp16"; a
    checkpoint that says amp: False and has no teacher_dtype (written before these flags) evaluates exactly as
    before. (bf16 runs without a scaler: the same line, ``amp_mode(...) == "fp16"``, checked below.)"""
    out = tmp_path / "fp16"
    run(common(mono_run["root"], out, "--amp", "fp16", "--teacher-kwargs", TEACHER_KWARGS))
    rows = [r for r in read_log(out / "log.jsonl") if r["type"] == "train"]
    assert rows and all(math.isfinite(r["loss"]) and math.isfinite(r["distill_loss"]) for r in rows)
    last = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert last["args"]["amp"] == "fp16" and last["args"]["teacher_dtype"] == "float32"
    assert last["scaler"] is not None and last["scaler"]["scale"] > 0
    cpu = torch.device("cpu")
    assert [build.amp_mode(argparse.Namespace(amp=a), cpu) for a in ("bf16", "off", True, None)] == [
        "bf16", "off", "bf16", "off"]  # fmt: skip

    old = torch.load(mono_run["out"] / "best.pt", map_location="cpu", weights_only=True)
    assert old["args"]["amp"] == "off" and old["scaler"] is None
    old["args"]["amp"] = False
    del old["args"]["teacher_dtype"]
    torch.save(old, tmp_path / "old.pt")
    run(["--eval-only", "--checkpoint", str(tmp_path / "old.pt"), "--data-root", str(mono_run["root"]),
         "--output-dir", str(tmp_path / "eval"), "--num-vis", "0"])  # fmt: skip
    expected = json.loads((mono_run["out"] / "metrics.json").read_text())
    got = json.loads((tmp_path / "eval" / "metrics_old.json").read_text())
    for split in expected:
        assert got[split] == pytest.approx(expected[split], rel=1e-6, abs=1e-9), split


def test_eval_only_does_not_need_the_teacher_file_the_checkpoint_names(mono_run: dict, tmp_path: Path) -> None:
    """A --synthetic checkpoint names its teacher by a path relative to where it was trained
    (runs/synthetic_teacher/<key>/teacher.pt); --eval-only from another folder reads no teacher, so a teacher file
    that is not there must not stop it (it did: "--teacher-weights: no such file or folder")."""
    ckpt = torch.load(mono_run["out"] / "best.pt", map_location="cpu", weights_only=True)
    ckpt["args"]["teacher_weights"] = "runs/synthetic_teacher/not_here/teacher.pt"
    torch.save(ckpt, tmp_path / "moved.pt")
    run(["--eval-only", "--checkpoint", str(tmp_path / "moved.pt"), "--data-root", str(mono_run["root"]),
         "--output-dir", str(tmp_path / "eval"), "--num-vis", "0"])  # fmt: skip
    assert (tmp_path / "eval" / "metrics_moved.json").is_file()
    with pytest.raises(FileNotFoundError, match="--teacher-weights: no such file or folder"):  # training reads it
        run(common(mono_run["root"], tmp_path / "train", "--teacher-weights", "not_here/teacher.pt"))


def test_teacher_in_bf16_while_the_losses_stay_float32() -> None:
    """--teacher-dtype bfloat16 (HierarchicalSupervision(teacher_dtype=torch.bfloat16)): the teacher's blocks
    compute in bfloat16 (no autocast), the alignment losses are float32, finite and near those of the same teacher
    weights in float32 (the default, teacher_dtype None), and the student's gradient is finite."""
    torch.manual_seed(0)
    args = _tiny_step_args("--teacher-dtype", "bfloat16")
    student = build.build_student(args)
    teacher = build.build_teacher(args, student.config)
    teacher32 = copy.deepcopy(teacher)  # the same weights, kept float32 (the wrapper casts its teacher in place)
    hs = build.build_supervision(args, teacher, student)
    assert hs.teacher_dtype is torch.bfloat16
    assert {p.dtype for p in teacher.parameters()} == {torch.bfloat16}  # cast once: half the teacher's memory
    assert {p.dtype for p in student.parameters()} == {torch.float32}
    seen: list[torch.dtype] = []
    handle = teacher.blocks[0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    try:
        losses = build.TrainNet(student, hs, stereo=False).train()(_tiny_batch())
    finally:
        handle.remove()
    assert seen == [torch.bfloat16]
    for name in ("distill_loss", "map_loss", "cos_loss", "kl_loss", "loss"):
        assert losses[name].dtype == torch.float32 and torch.isfinite(losses[name]), name
    losses["loss"].backward()
    grads = [p.grad for p in student.encoder.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert all(p.grad is None for p in teacher.parameters())
    hs.remove()
    # float32 (the default) passes None: the teacher as built, the path of every run before the flag
    default = build.build_supervision(_tiny_step_args(), teacher32, student)
    assert default.teacher_dtype is None and {p.dtype for p in teacher32.parameters()} == {torch.float32}
    reference = build.TrainNet(student, default, stereo=False).train()(_tiny_batch())  # (no_grad captures nothing)
    default.remove()
    for name in ("map_loss", "cos_loss", "kl_loss"):  # bf16 keeps ~3 significant digits of the teacher's maps
        assert float(losses[name].detach()) == pytest.approx(float(reference[name].detach()), rel=0.05), name
