"""Pair-rich, label-scarce training (``--labelled-fraction`` / ``--labelled-frames``): which training frames keep
their depth, and a dataset view in which the others have none.

Most RGB-thermal rigs record far more image pairs than frames with a LiDAR return. With these flags every pair of
the training split still feeds the alignment (the teacher sees its RGB image, the student its thermal one), and the
depth loss sees only the labelled frames: an unlabelled frame's ``depth`` is all zero, the reader's "no
measurement", so the SILog over the batch's valid pixels skips it and a batch without a labelled frame has a zero
depth loss. Validation and the test sets are unchanged.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset


def labelled_indices(args: argparse.Namespace, samples: Sequence[tuple[str, str]]) -> list[int] | None:
    """The training samples that keep their depth under --labelled-fraction / --labelled-frames (None: all).

    ``samples`` are the train split's ``(sequence, frame)`` pairs in the reader's order. A fraction ``f`` keeps
    ``round(f * n)`` (at least 1) evenly spaced samples, ``(j * n) // count``: every 16th for 1/16 of 320, so that
    the labelled frames spread over every sequence (and condition). A file names them, one ``SEQUENCE FRAME`` (or
    ``SEQUENCE/FRAME.png``) a line, ``#`` starting a comment.

    Example:
        >>> ns = argparse.Namespace(labelled_fraction=0.25, labelled_frames=None)
        >>> labelled_indices(ns, [("s", f"{i:06d}") for i in range(16)])
        [0, 4, 8, 12]

    Raises:
        ValueError: a line that is not ``SEQUENCE FRAME``, a listed frame that is not in the train split, or a
            file that names no frame.
    """
    path = getattr(args, "labelled_frames", None)
    fraction = float(getattr(args, "labelled_fraction", 1.0) or 1.0)
    n = len(samples)
    if path is None:
        if fraction >= 1.0:
            return None
        count = max(1, round(fraction * n))
        return [(j * n) // count for j in range(count)]
    index = {sample: i for i, sample in enumerate(samples)}
    chosen, unknown = set(), []
    # utf-8-sig: a file saved by an editor that writes a byte-order mark reads as the same names (with "utf-8" the
    # mark would stay glued to the first sequence name, which then matches no frame)
    for number, line in enumerate(Path(path).read_text(encoding="utf-8-sig").splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.replace("/", " ").split()
        if len(parts) != 2:
            raise ValueError(f"--labelled-frames {path}, line {number}: expected 'SEQUENCE FRAME', got {line!r}")
        seq, frame = parts[0], parts[1].removesuffix(".png")
        if (seq, frame) in index:
            chosen.add(index[(seq, frame)])
        else:
            unknown.append(f"{seq} {frame} (line {number})")
    if unknown:
        more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
        example = f", e.g. {samples[0][0]} {samples[0][1]}" if samples else ""
        raise ValueError(
            f"--labelled-frames {path}: {', '.join(unknown[:3])}{more} not in the train split ({n} frames{example})"
        )
    if not chosen:
        raise ValueError(f"--labelled-frames {path} names no frame: at least one training frame must keep its depth")
    return sorted(chosen)


class LabelledSubset(Dataset):
    """A training dataset of which only the ``labelled`` indices keep their ground truth: the items of the others
    have an all-zero ``depth`` (0 = no measurement, as a frame without a LiDAR return), everything else unchanged.
    Attributes other than the items (``samples``, ``set_epoch``, ``png_decoder``...) are the wrapped dataset's.

    Example:
        >>> data = [{"depth": torch.ones(1, 2, 2), "thermal": torch.ones(3, 2, 2)} for _ in range(3)]
        >>> subset = LabelledSubset(data, [1])
        >>> [float(subset[i]["depth"].sum()) for i in range(3)], float(subset[0]["thermal"].sum())
        ([0.0, 4.0, 0.0], 12.0)
    """

    def __init__(self, dataset: Any, labelled: Iterable[int]) -> None:
        self.dataset = dataset
        self.labelled = frozenset(int(i) for i in labelled)
        bad = sorted(i for i in self.labelled if not 0 <= i < len(dataset))
        if bad:
            raise ValueError(f"labelled indices {bad[:5]} outside the dataset's {len(dataset)} items")

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.dataset[index]
        if index % len(self.dataset) not in self.labelled:
            item = dict(item)
            item["depth"] = torch.zeros_like(item["depth"])
        return item

    def __getattr__(self, name: str) -> Any:
        if name in ("dataset", "labelled"):  # not set yet (unpickling in a loader worker): no recursion
            raise AttributeError(name)
        return getattr(self.dataset, name)
