"""Pretrain the RGB "foundation" teacher of the synthetic MS^2 runs: a timm ViT that knows scene geometry from RGB.

In the paper both encoders start from DINOv3, a ViT trained on web photographs, and the frozen RGB copy supervises
the thermal one. Nothing of the kind exists for the synthetic world of :mod:`rgbhs.synthetic`, so this script
makes one: it renders an RGB corpus that plays DINOv3's web images (``num_images`` frames, 10x the 320 thermal
training images of ``--synthetic``, from scene seeds the thermal splits never use, lit mostly by day), and trains the
encoder to predict dense depth from RGB through a light head that is then thrown away. Dense depth was chosen over a
self-supervised objective because it is the property the paper relies on (DINOv3 features decode to depth with a
linear probe) and because it trains in a few minutes on 2 CPU cores; the head is deliberately small (one 3x3 conv
over the concatenated block maps and a pixel shuffle) so that the geometry has to be in the encoder's features.

The output is the encoder alone, ``encoder.state_dict()`` with every key (a plain timm-format state_dict), which
``--weights`` and ``--teacher-weights`` of ``examples/train_ms2.py`` read through ``load_encoder_weights`` like a
DINOv3 checkpoint; a JSON sidecar holds the configuration and the teacher's own quality: the head's RGB depth
AbsRel / RMSE / d1 on held-out day, night and rain RGB frames (good by day, worse at night, as DINOv3 is).

Example (the command ``train_ms2.py --synthetic`` runs for you, cached; about 2-3 minutes on 2 cores)::

    python examples/pretrain_teacher.py --output runs/teacher/teacher.pt

    >>> cfg = TeacherConfig(num_images=8, epochs=1, batch_size=4, eval_images=2, img_size=(32, 64))
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "t.pt")
    >>> result = pretrain_teacher(cfg, path, log=lambda *a: None)
    >>> sorted(result["quality"])
    ['day', 'night', 'rain']
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from rgbhs.data.transforms import normalize_rgb, resize_bilinear, resize_nearest
from rgbhs.models.config import build_encoder
from rgbhs.models.losses import silog_loss
from rgbhs.synthetic.render import render_rgb
from rgbhs.synthetic.scene import CONDITIONS, cast_rays, make_rig, sample_scene
from thermo_distill.metrics import depth_metrics

TEACHER_FORMAT = 1  # part of the cache key, with the configuration and the source of TEACHER_SOURCES
# The modules whose code decides the teacher file: the world it is rendered from (scene, render), the corpus, the
# objective and the loop (this module), the RGB resize and normalization (transforms), the encoder and the loss.
# Their source is hashed into the cache key (teacher_code_digest), so that a changed renderer or training gives a
# new teacher instead of reusing a stale one. Whole files: an unrelated edit in one of them costs one pretraining
# (about 2 minutes), never a stale teacher.
TEACHER_SOURCES = (
    "rgbhs.synthetic.scene",
    "rgbhs.synthetic.render",
    "rgbhs.synthetic.teacher",
    "rgbhs.data.transforms",
    "rgbhs.models.config",
    "rgbhs.models.losses",
)


# A tag in the scene seeds that no thermal split can produce (write_synthetic_ms2 seeds frames with
# [seed, split_index 0..4, seq_index, frame_index]): the teacher never sees a thermal scene.
_CORPUS_TAG, _EVAL_TAG = 104729, 130363


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    """Everything the teacher file depends on (its hash is the cache key of ``train_ms2.py --synthetic``).

    ``img_size`` is the size the encoder sees (the thermal size of the run it will supervise); the RGB frames are
    rendered at ``(H, round(1.2 W))`` and resized to it exactly as the MS^2 reader (:mod:`rgbhs.data.ms2`) resizes
    MS^2 RGB.
    ``condition_mix`` is the day / night / rain share of the corpus (photographs are mostly taken by day).
    """

    backbone: str = "vit_small_patch16_dinov3"
    encoder_kwargs: Mapping[str, Any] = dataclasses.field(
        default_factory=lambda: {"embed_dim": 64, "depth": 4, "num_heads": 2}
    )
    img_size: tuple[int, int] = (64, 160)
    num_images: int = 3200
    condition_mix: tuple[float, float, float] = (0.7, 0.15, 0.15)
    epochs: int = 6
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.05
    eval_images: int = 48  # per condition, held out (other seeds again)
    seed: int = 1000

    def __post_init__(self) -> None:
        h, w = self.img_size
        if h <= 0 or w <= 0 or h % 16 or w % 16:
            raise ValueError(f"img_size must be positive multiples of 16, got {self.img_size}")
        for name in ("num_images", "epochs", "batch_size", "eval_images"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.condition_mix) != 3 or min(self.condition_mix) < 0 or not math.isclose(sum(self.condition_mix), 1):
            raise ValueError(
                f"condition_mix must be 3 shares (day, night, rain) summing to 1, got {self.condition_mix}"
            )
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["encoder_kwargs"] = dict(self.encoder_kwargs)
        d["img_size"] = list(self.img_size)
        d["condition_mix"] = list(self.condition_mix)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TeacherConfig:
        d = dict(data)
        d["img_size"] = tuple(d["img_size"])
        d["condition_mix"] = tuple(d["condition_mix"])
        return cls(**d)

    def key(self) -> str:
        """A short hash of the configuration, ``TEACHER_FORMAT`` and the code that renders and trains the teacher
        (:func:`teacher_code_digest`): same key, same teacher file."""
        text = json.dumps({"format": TEACHER_FORMAT, "code": teacher_code_digest(), **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @property
    def rgb_size(self) -> tuple[int, int]:
        h, w = self.img_size
        return h, int(round(w * 1.2))  # as train_ms2.prepare_synthetic renders the RGB of the thermal tree


def teacher_code_digest(modules: Sequence[str] = TEACHER_SOURCES) -> str:
    """SHA-256 of the source files of ``modules`` (imported by name), in order, each with its name.

    Example:
        >>> len(teacher_code_digest()), teacher_code_digest() == teacher_code_digest(("rgbhs.synthetic.scene",))
        (64, False)
    """
    digest = hashlib.sha256()
    for name in modules:
        source = getattr(importlib.import_module(name), "__file__", None)
        if source is None:
            raise ValueError(f"teacher_code_digest: module {name!r} has no source file to hash")
        digest.update(name.encode() + b"\0" + Path(source).read_bytes() + b"\0")
    return digest.hexdigest()


def render_corpus(
    config: TeacherConfig, count: int, tag: int, conditions: Sequence[str] | None = None
) -> tuple[Tensor, Tensor, list[str]]:
    """Render ``count`` RGB frames and their RGB-camera depth at ``config.img_size``.

    Returns ``(rgb, depth, conditions)``: ``rgb`` (N, 3, H, W) float32 normalized as
    ``rgbhs.data.transforms.normalize_rgb``,
    ``depth`` (N, 1, H, W) float32 metres (0 = sky / beyond 80 m), one condition name per frame. ``conditions``
    fixes them (else drawn from ``config.condition_mix``).
    """
    rig = make_rig(config.img_size, config.rgb_size)
    camera = rig.rgb_left
    picker = np.random.default_rng([config.seed, tag])
    if conditions is None:
        conditions = list(picker.choice(CONDITIONS, size=count, p=list(config.condition_mix)))
    images, depths = [], []
    for i, condition in enumerate(conditions):
        rng = np.random.default_rng([config.seed, tag, i])
        scene = sample_scene(rng, str(condition), rig.thr_left)
        hits = cast_rays(scene, camera)
        image = torch.from_numpy(render_rgb(scene, camera, hits, rng)).permute(2, 0, 1).to(torch.float64)
        images.append(normalize_rgb(resize_bilinear(image, config.img_size, antialias=True).clamp(0.0, 255.0)))
        depth = np.where(np.isfinite(hits.depth) & (hits.depth < 80.0), hits.depth, 0.0)
        depths.append(resize_nearest(torch.from_numpy(depth)[None], config.img_size).to(torch.float32))
    return torch.stack(images), torch.stack(depths), [str(c) for c in conditions]


class DepthProbe(nn.Module):
    """The light depth head of the pretraining (thrown away): the block maps of the encoder, concatenated, one 3x3
    conv, a 1x1 to 16 sub-pixel depths, PixelShuffle(4), bilinear x4, sigmoid x 80 m.

    Shape: (B, 3, H, W) -> (B, 1, H, W) metres.
    """

    def __init__(self, encoder: nn.Module, *, hidden: int = 64, max_depth: float = 80.0) -> None:
        super().__init__()
        self.encoder = encoder
        self.indices = list(range(len(encoder.blocks)))
        dim = int(encoder.embed_dim) * len(self.indices)
        self.head = nn.Sequential(
            nn.Conv2d(dim, hidden, 3, padding=1), nn.GELU(), nn.Conv2d(hidden, 16, 1), nn.PixelShuffle(4)
        )
        self.max_depth = max_depth

    def forward(self, x: Tensor) -> Tensor:
        maps = self.encoder.forward_intermediates(x, indices=self.indices, output_fmt="NCHW", intermediates_only=True)
        out = self.head(torch.cat(maps, dim=1))
        out = nn.functional.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return torch.sigmoid(out) * self.max_depth


@torch.no_grad()
def _quality(probe: DepthProbe, rgb: Tensor, depth: Tensor, batch: int = 64) -> dict[str, float]:
    probe.eval()
    pred = torch.cat([probe(rgb[i : i + batch]) for i in range(0, len(rgb), batch)])
    metrics = depth_metrics(pred.clamp(1e-3, 80.0), depth)
    return {"abs_rel": float(metrics["abs_rel"]), "rmse": float(metrics["rmse"]), "delta1": float(metrics["delta1"])}


def pretrain_teacher(
    config: TeacherConfig, output: str | os.PathLike[str], *, log: Callable[..., None] = print
) -> dict[str, Any]:
    """Render the corpus, train encoder + probe with the SILog loss (AdamW, cosine), evaluate the probe per condition
    on held-out frames, and write ``encoder.state_dict()`` to ``output`` and the config + quality to
    ``output.with_suffix('.json')``. Seeded: the same config gives the same file (on the same machine and threads).

    Returns the sidecar's content: ``{"config", "key", "quality": {day|night|rain: {abs_rel, rmse, delta1}},
    "train_loss": [first, last], "seconds": {...}}``. The caller's global torch RNG is left as it was (the teacher
    seeds its own), so a run that pretrains its teacher first initializes its student as a run that reuses it.
    """
    with torch.random.fork_rng(devices=[]):
        return _pretrain(config, Path(output), log)


def _pretrain(config: TeacherConfig, output: Path, log: Callable[..., None]) -> dict[str, Any]:
    start = time.perf_counter()
    rgb, depth, conditions = render_corpus(config, config.num_images, _CORPUS_TAG)
    held_out = {
        c: render_corpus(config, config.eval_images, _EVAL_TAG + k, [c] * config.eval_images)[:2]
        for k, c in enumerate(CONDITIONS)
    }
    render_s = time.perf_counter() - start
    shares = {c: conditions.count(c) for c in CONDITIONS}
    log(
        f"teacher corpus: {len(conditions)} RGB frames {config.img_size[0]}x{config.img_size[1]} "
        f"(day {shares['day']}, night {shares['night']}, rain {shares['rain']}), seed {config.seed}, "
        f"rendered in {render_s:.1f} s"
    )

    torch.manual_seed(config.seed)
    encoder = build_encoder(config.backbone, img_size=config.img_size, **dict(config.encoder_kwargs))
    probe = DepthProbe(encoder)
    steps_per_epoch = len(rgb) // config.batch_size
    total = steps_per_epoch * config.epochs
    optimizer = torch.optim.AdamW(probe.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    warmup = max(1, total // 20)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lambda s: (
            (s + 1) / warmup if s < warmup else 0.5 * (1 + math.cos(math.pi * (s - warmup) / max(1, total - warmup)))
        ),
    )
    generator = torch.Generator().manual_seed(config.seed)
    losses: list[float] = []
    train_start = time.perf_counter()
    for epoch in range(config.epochs):
        probe.train()
        order = torch.randperm(len(rgb), generator=generator)
        epoch_losses = []
        for s in range(steps_per_epoch):
            idx = order[s * config.batch_size : (s + 1) * config.batch_size]
            x, y = rgb[idx], depth[idx]
            flip = torch.rand(len(idx), generator=generator) < 0.5  # horizontal flip, image and depth together
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            y = torch.where(flip[:, None, None, None], y.flip(-1), y)
            loss = silog_loss(probe(x), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            epoch_losses.append(float(loss.detach()))
        losses.append(sum(epoch_losses) / len(epoch_losses))
        log(f"teacher epoch {epoch + 1}/{config.epochs}: SILog {losses[-1]:.3f} ({time.perf_counter() - start:.0f} s)")
    train_s = time.perf_counter() - train_start
    quality = {c: _quality(probe, *held_out[c]) for c in CONDITIONS}
    log(
        "teacher RGB depth quality (its probe, held-out frames): "
        + ", ".join(
            f"{c} AbsRel {q['abs_rel']:.3f} RMSE {q['rmse']:.2f} d1 {q['delta1']:.3f}" for c, q in quality.items()
        )
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in encoder.state_dict().items()}  # every key: strict loaders accept it
    tmp = output.with_name(output.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, output)
    result = {
        "config": config.to_dict(),
        "key": config.key(),
        "code": teacher_code_digest(),
        "quality": quality,
        "train_loss": [losses[0], losses[-1]],
        "seconds": {"render": render_s, "train": train_s, "total": time.perf_counter() - start},
    }
    output.with_suffix(".json").write_text(json.dumps(result, indent=1))
    log(f"wrote the teacher encoder ({len(state)} tensors) to {output} in {result['seconds']['total']:.0f} s")
    return result


def cached_teacher(
    config: TeacherConfig,
    cache_dir: str | os.PathLike[str],
    *,
    rebuild: bool = False,
    log: Callable[..., None] = print,
) -> tuple[Path, dict[str, Any]]:
    """The teacher file of ``config`` under ``cache_dir/<config.key()>/teacher.pt``: reused when it and its sidecar
    exist (and the sidecar's configuration is ``config``), else (or with ``rebuild``) pretrained and written.

    Returns ``(path, sidecar)``.
    """
    path = Path(cache_dir) / config.key() / "teacher.pt"
    sidecar = path.with_suffix(".json")
    if not rebuild and path.is_file() and sidecar.is_file():
        info = json.loads(sidecar.read_text())
        if info.get("config") == config.to_dict():
            q = info["quality"]
            log(
                f"synthetic RGB teacher: reusing {path} (RGB depth AbsRel day {q['day']['abs_rel']:.3f}, night "
                f"{q['night']['abs_rel']:.3f}, rain {q['rain']['abs_rel']:.3f}; --rebuild-teacher trains it again)"
            )
            return path, info
    log(
        f"synthetic RGB teacher: pretraining it (cached as {path}; key = hash of its configuration and of the code "
        "that renders and trains it)"
    )
    return path, pretrain_teacher(config, path, log=log)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: pretrain the teacher with the defaults of ``TeacherConfig`` (flags override them)."""
    d = TeacherConfig()
    p = argparse.ArgumentParser(description="Pretrain the synthetic RGB teacher encoder (dense depth from RGB).")
    p.add_argument("--output", type=Path, required=True, help="encoder state_dict file to write (+ a .json sidecar)")
    p.add_argument("--backbone", default=d.backbone)
    p.add_argument("--encoder-kwargs", type=json.loads, default=dict(d.encoder_kwargs))
    p.add_argument("--img-size", type=int, nargs=2, default=d.img_size, metavar=("H", "W"))
    p.add_argument("--num-images", type=int, default=d.num_images)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    a = p.parse_args(argv)
    config = TeacherConfig(
        backbone=a.backbone,
        encoder_kwargs=a.encoder_kwargs,
        img_size=tuple(a.img_size),
        num_images=a.num_images,
        epochs=a.epochs,
        batch_size=a.batch_size,
        lr=a.lr,
        seed=a.seed,
    )
    pretrain_teacher(config, a.output)
    return 0
