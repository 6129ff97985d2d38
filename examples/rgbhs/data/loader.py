"""Datasets and DataLoaders of a run (train / val / test splits), and batches on the training device."""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from rgbhs.data.ms2 import MS2Dataset, worker_init
from rgbhs.data.transforms import preprocess_batch
from rgbhs.runtime import Runtime, ShardSampler

WORKERS_CAP = 16  # beyond this, more loader processes mostly add memory (each holds a copy of the dataset)


PREFETCH_FACTOR = 4  # batches each worker keeps ready: covers the spread of per-batch decode times


def default_workers() -> int:
    """DataLoader workers per process: the CPUs this process may run on (affinity, not the machine's count), shared
    by the processes of this node (torchrun's LOCAL_WORLD_SIZE), minus one for the training loop, capped."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    per_process = cpus // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(0, min(WORKERS_CAP, per_process - 1))


def make_dataset(args: argparse.Namespace, root: Path, split: str, *, train: bool, with_rgb: bool) -> MS2Dataset:
    return MS2Dataset(
        root,
        split,
        img_size=args.img_size,
        depth_folder=args.depth_folder,
        stereo=args.mode == "stereo",
        with_rgb=with_rgb,
        augment=train,
        seed=args.seed,
        preprocess=getattr(args, "preprocess", "worker"),  # a Namespace built without the flag: the default
    )


def make_loader(
    dataset: Dataset, args: argparse.Namespace, rt: Runtime, *, train: bool, sampler: Sampler | None = None
) -> DataLoader:
    workers = args.workers
    return DataLoader(
        dataset,
        batch_size=args.batch_size,
        sampler=sampler if sampler is not None else ShardSampler(len(dataset), rt.rank, rt.world),
        num_workers=workers,
        pin_memory=rt.device.type == "cuda",
        drop_last=train,  # BatchNorm in the PPM cannot train on a batch of 1
        # Workers live across epochs (MS2Dataset.set_epoch reaches them through shared memory): no restart cost.
        persistent_workers=workers > 0,
        prefetch_factor=PREFETCH_FACTOR if workers > 0 else None,
        worker_init_fn=worker_init if workers > 0 else None,
    )


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}


def device_batch(batch: Mapping[str, Any], args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """A loader batch on the training device, finished there (``rgbhs.data.transforms.preprocess_batch``) under
    --preprocess device."""
    batch = to_device(batch, device)
    if getattr(args, "preprocess", "worker") == "device":
        batch = preprocess_batch(batch)
    return batch
