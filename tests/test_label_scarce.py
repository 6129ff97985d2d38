"""Pair-rich, label-scarce training (``--labelled-fraction`` / ``--labelled-frames``, ``rgbhs.data.labels``) and
the labelled trees of benchmarks/label_scarce_study.py, on a tiny synthetic MS^2 tree (32 x 64, 32 train frames)."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pickle
from pathlib import Path

import pytest
import torch

import label_scarce_study
from rgbhs import cli
from rgbhs import run as train_ms2
from rgbhs.checkpoint import load_checkpoint
from rgbhs.data.labels import LabelledSubset, labelled_indices
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.synthetic.writer import write_synthetic_ms2

TINY_FRAMES = {"train": 4, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("label_scarce") / "tree"
    write_synthetic_ms2(root, seed=3, thermal_size=(32, 64), rgb_size=(32, 76), frames_per_seq=TINY_FRAMES)
    return root


def _args(**kw) -> argparse.Namespace:
    return argparse.Namespace(**{"labelled_fraction": 1.0, "labelled_frames": None, **kw})


def test_fraction_keeps_evenly_spaced_frames() -> None:
    samples = [(f"s{i // 40}", f"{i % 40:06d}") for i in range(320)]
    assert labelled_indices(_args(), samples) is None
    assert labelled_indices(_args(labelled_fraction=1 / 16), samples) == list(range(0, 320, 16))
    assert labelled_indices(_args(labelled_fraction=0.25), samples) == list(range(0, 320, 4))
    assert labelled_indices(_args(labelled_fraction=1e-6), samples) == [0]  # never none at all
    five = labelled_indices(_args(labelled_fraction=0.5), samples[:5])
    assert five == [0, 2]  # round(2.5) = 2 frames of 5: 0 and 5 // 2
    parse = cli.build_parser().parse_args
    assert parse(["--labelled-fraction", "1/16"]).labelled_fraction == pytest.approx(0.0625)
    assert parse(["--labelled-fraction", "0.25"]).labelled_fraction == 0.25
    for bad in ("0", "1.5", "-1/4", "a/b", "1/0"):
        with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
            parse(["--labelled-fraction", bad])


def test_labelled_frames_file(tmp_path: Path) -> None:
    samples = [("_seqA", "000000"), ("_seqA", "000001"), ("_seqB", "000000")]
    listed = tmp_path / "labelled.txt"
    listed.write_text("# frames with LiDAR\n_seqB 000000\n\n_seqA/000001.png  # a path-like line works too\n")
    assert labelled_indices(_args(labelled_frames=listed), samples) == [1, 2]
    listed.write_text("_seqA 000001\n_seqC 000004\n")
    with pytest.raises(ValueError, match=r"_seqC 000004 \(line 2\) not in the train split \(3 frames"):
        labelled_indices(_args(labelled_frames=listed), samples)
    listed.write_text("_seqA 000001 extra\n")
    with pytest.raises(ValueError, match="line 1: expected 'SEQUENCE FRAME'"):
        labelled_indices(_args(labelled_frames=listed), samples)
    listed.write_text("# nothing\n")
    with pytest.raises(ValueError, match="names no frame"):
        labelled_indices(_args(labelled_frames=listed), samples)


def test_a_labelled_frames_file_with_a_byte_order_mark_reads_as_without(tmp_path: Path) -> None:
    """A file saved as UTF-8 with a BOM (Windows editors) names the same frames: at fc1e028 the mark stayed on the
    first sequence name, and the run stopped with "not in the train split" beside an identical-looking name."""
    samples = [("_seqA", "000000"), ("_seqA", "000001"), ("_seqB", "000000")]
    listed = tmp_path / "labelled.txt"
    listed.write_bytes("_seqA 000001\n_seqB 000000\n".encode("utf-8-sig"))
    assert listed.read_bytes().startswith(b"\xef\xbb\xbf")
    assert labelled_indices(_args(labelled_frames=listed), samples) == [1, 2]


def test_flags_are_checked(tmp_path: Path) -> None:
    listed = tmp_path / "l.txt"
    listed.write_text("_s 000000\n")

    def resolve(*argv: str) -> argparse.Namespace:
        return cli.resolve_args(cli.build_parser().parse_args(["--synthetic", *argv]))

    assert resolve().labelled_fraction == 1.0 and resolve().labelled_frames is None
    with pytest.raises(ValueError, match="exclude each other"):
        resolve("--labelled-frames", str(listed), "--labelled-fraction", "1/4")
    with pytest.raises(FileNotFoundError, match="--labelled-frames: no such file"):
        resolve("--labelled-frames", str(tmp_path / "missing.txt"))
    # A --config file takes both flags as the command line does (a ratio string, a number, a path) and is checked.
    config = tmp_path / "run.yaml"
    config.write_text('synthetic: true\nlabelled-fraction: "1/16"\n')
    assert cli.resolve_args(cli.parse_command_line(["--config", str(config)])).labelled_fraction == 0.0625
    config.write_text("synthetic: true\nlabelled-fraction: 2.0\n")
    with pytest.raises(ValueError, match=r"--config: labelled_fraction: expected a fraction in \(0, 1\]"):
        cli.resolve_args(cli.parse_command_line(["--config", str(config)]))  # the flag's own check, as typed
    config.write_text(f"synthetic: true\nlabelled-frames: {listed}\n")
    assert cli.resolve_args(cli.parse_command_line(["--config", str(config)])).labelled_frames == listed


def test_subset_blanks_only_the_depth_of_unlabelled_frames(tree: Path) -> None:
    data = MS2Dataset(tree, "train", img_size=(32, 64), with_rgb=True, augment=True, seed=0)
    subset = LabelledSubset(data, [0, 5])
    assert len(subset) == len(data) == 32 and subset.samples == data.samples and subset.png_decoder
    subset.set_epoch(2)  # reaches the wrapped dataset: the augmentation draws follow the epoch
    assert data.epoch == 2
    for i in (0, 1, 5, 31, -1):
        a, b = subset[i], data[i]
        assert sorted(a) == sorted(b)
        for key in ("thermal", "rgb", "confidence", "fx"):
            assert torch.equal(a[key], b[key]), key
        if i in (0, 5):
            assert torch.equal(a["depth"], b["depth"]) and bool((a["depth"] > 0).any())
        else:
            assert not bool(a["depth"].any()) and bool((b["depth"] > 0).any())
    again = pickle.loads(pickle.dumps(subset))  # what a spawned loader worker receives
    assert torch.equal(again[1]["depth"], subset[1]["depth"]) and again.labelled == subset.labelled
    with pytest.raises(ValueError, match="outside the dataset's 32 items"):
        LabelledSubset(data, [32])


def test_study_tree_equals_the_flag(tree: Path, tmp_path: Path) -> None:
    """The study's labelled tree (zero depth PNGs) gives the items --labelled-fraction gives, augmented too."""
    info = label_scarce_study.labelled_tree(tree, tmp_path / "every4", 4)
    assert len(info["labelled"]) == 8 and info["unlabelled"] == 24
    flag_set = MS2Dataset(tree, "train", img_size=(32, 64), with_rgb=True, augment=True, seed=1)
    indices = labelled_indices(_args(labelled_fraction=0.25), flag_set.samples)
    assert sorted(map(tuple, info["labelled"])) == [flag_set.samples[i] for i in indices]
    flag = LabelledSubset(flag_set, indices)
    study = MS2Dataset(tmp_path / "every4", "train", img_size=(32, 64), with_rgb=True, augment=True, seed=1)
    assert study.samples == flag.samples
    for i in range(len(study)):
        a, b = study[i], flag[i]
        for key in ("thermal", "rgb", "depth", "confidence"):
            assert torch.equal(a[key], b[key]), (i, key)
    for split in ("val", "test_night"):  # evaluation unchanged
        ours = MS2Dataset(tmp_path / "every4", split, img_size=(32, 64))
        theirs = MS2Dataset(tree, split, img_size=(32, 64))
        assert all(torch.equal(ours[i]["depth"], theirs[i]["depth"]) for i in range(len(ours)))


def test_training_aligns_every_pair_and_fits_depth_on_the_labelled_ones(
    tree: Path, tmp_path: Path, one_thread: None
) -> None:
    out = tmp_path / "run"
    argv = ["--data-root", str(tree), "--output-dir", str(out), "--preset", "tiny", "--backbone",
            "vit_small_patch16_dinov3", "--img-size", "32", "64", "--batch-size", "8", "--max-steps", "4",
            "--epochs", "1", "--workers", "0", "--log-every", "1", "--num-vis", "0",
            "--labelled-fraction", "1/16"]  # fmt: skip
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert train_ms2.main(argv) == 0
    assert "32 train (2 of them with depth, the alignment on all)" in buffer.getvalue()
    train = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    train = [r for r in train if r["type"] == "train"]
    assert len(train) == 4 and all(r["distill_loss"] > 0 for r in train)  # every batch aligns
    # 2 labelled frames in 4 batches of 8: one or two batches have a depth loss, the others none.
    with_depth = [r for r in train if r["depth_loss"] > 0]
    assert 1 <= len(with_depth) <= 2
    assert all(
        r["depth_loss"] == 0.0 and r["loss"] == pytest.approx(r["distill_loss"]) for r in train if r not in with_depth
    )
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["args"]["labelled_fraction"] == pytest.approx(0.0625)  # restored by --resume and --eval-only
