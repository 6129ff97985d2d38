"""RGB-HS in PyTorch Lightning: a LightningModule holding a small depth model and ``HierarchicalSupervision``.

How to hold the wrapper in a LightningModule (and why):

- Build ``HierarchicalSupervision`` in ``__init__`` (not in ``setup()``): its projectors are then part of the module
  when ``load_from_checkpoint`` restores the state_dict (built later, their keys would be "unexpected").
- Assign it as an attribute (``self.hs``): Lightning moves it with the module (``.to()`` reaches the teacher), the
  projectors are saved in checkpoints, and the teacher is not (it is not a submodule): a checkpoint holds only
  ``model.*`` and ``hs.projectors.*`` tensors.
- Give the optimizer ``self.parameters()``: the student's and the projectors' parameters, never the teacher's.
- Every parameter of the model must be used in the loss under DDP: the toy model reads its blocks with
  ``forward_intermediates(intermediates_only=True)``, which skips the encoder's final norm, so it is frozen here.
- ``strategy="ddp_spawn"`` pickles the module: the wrapper re-attaches its hooks in each process.

Run (random data, CPU, a few seconds)::

    python examples/lightning_rgbhs.py --max-steps 4
    python examples/lightning_rgbhs.py --max-steps 4 --devices 2 --strategy ddp_spawn

Example:
    >>> module = RGBHSDepthModule(embed_dim=32, teacher_dim=48, depth=2)
    >>> sorted({k.split(".")[0] for k in module.state_dict()})  # no teacher
    ['hs', 'model']
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, TensorDataset

try:
    import lightning as L
except ImportError as err:  # pragma: no cover - lightning is in the test extra
    raise ImportError("examples/lightning_rgbhs.py needs lightning: pip install 'thermo-distill[test]'") from err

from thermo_distill import HierarchicalSupervision

__all__ = ["RGBHSDepthModule", "TinyDepthNet", "random_pairs"]


def _vit(embed_dim: int, depth: int, img_size: Sequence[int]) -> nn.Module:
    import timm

    return timm.create_model(
        "vit_small_patch16_dinov3",
        pretrained=False,
        num_classes=0,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=2,
        img_size=tuple(img_size),
        dynamic_img_size=True,
    )


class TinyDepthNet(nn.Module):
    """A ViT encoder and a 1x1 head on its last block: (B, 3, H, W) -> depth (B, 1, H, W) in (0, max_depth)."""

    def __init__(self, embed_dim: int, depth: int, img_size: Sequence[int], max_depth: float = 80.0) -> None:
        super().__init__()
        self.encoder = _vit(embed_dim, depth, img_size)
        self.encoder.norm.requires_grad_(False)  # unused by intermediates_only: DDP needs every trained one used
        self.head = nn.Conv2d(embed_dim, 1, kernel_size=1)
        self.max_depth = max_depth

    def forward(self, thermal: Tensor) -> Tensor:
        last = self.encoder.forward_intermediates(thermal, indices=1, intermediates_only=True)[-1]
        depth = torch.sigmoid(self.head(last)) * self.max_depth
        return F.interpolate(depth, size=thermal.shape[-2:], mode="bilinear", align_corners=False)


class RGBHSDepthModule(L.LightningModule):
    """Depth (L1) + the RGB-HS alignment loss of the student encoder against a frozen RGB teacher.

    Args:
        embed_dim, depth: the student encoder; teacher_dim: the teacher's width (projectors when different).
        img_size: the training image size; lr: AdamW learning rate.
        teacher_weights: a teacher weights file or folder (``thermo_distill.weights.load_encoder_weights``); None
            keeps a random teacher (tests).
    """

    def __init__(
        self,
        embed_dim: int = 32,
        teacher_dim: int = 48,
        depth: int = 2,
        img_size: Sequence[int] = (32, 64),
        lr: float = 1e-3,
        teacher_weights: str | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.model = TinyDepthNet(embed_dim, depth, img_size)
        teacher = _vit(teacher_dim, depth, img_size)
        if teacher_weights is not None:
            from thermo_distill.weights import load_encoder_weights

            print(load_encoder_weights(teacher, teacher_weights))
        self.hs = HierarchicalSupervision(teacher, self.model.encoder)  # in __init__: see the module docstring

    def forward(self, thermal: Tensor) -> Tensor:
        return self.model(thermal)

    def training_step(self, batch: Sequence[Tensor], batch_idx: int) -> Tensor:
        thermal, rgb, gt = batch
        pred = self.model(thermal)  # the student forward: hooks capture its blocks
        out = self.hs(rgb)  # teacher under no_grad + alignment loss
        loss = F.l1_loss(pred, gt) + out.loss
        self.log_dict({"train/loss": loss.detach(), "train/distill": out.loss.detach()}, prog_bar=False)
        return loss

    def validation_step(self, batch: Sequence[Tensor], batch_idx: int) -> None:
        thermal, _, gt = batch
        self.log("val/l1", F.l1_loss(self.model(thermal), gt))  # no_grad: nothing is captured

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self.parameters(), lr=self.hparams.lr)  # student + projectors, never the teacher


def random_pairs(count: int, img_size: Sequence[int], seed: int = 0) -> TensorDataset:
    """Random (thermal, rgb 0..255, depth) triples of one size: a stand-in for a paired dataset."""
    generator = torch.Generator().manual_seed(seed)
    h, w = img_size
    thermal = torch.rand(count, 3, h, w, generator=generator)
    rgb = torch.rand(count, 3, h, w, generator=generator) * 255
    depth = torch.rand(count, 1, h, w, generator=generator) * 80
    return TensorDataset(thermal, rgb, depth)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--max-steps", type=int, default=4)
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--strategy", default="auto")
    parser.add_argument("--teacher-weights", default=None)
    parser.add_argument("--output", type=Path, default=None, help="save a checkpoint here after fit")
    args = parser.parse_args(argv)
    module = RGBHSDepthModule(teacher_weights=args.teacher_weights)
    loader = DataLoader(random_pairs(16, (32, 64)), batch_size=2, shuffle=True)
    trainer = L.Trainer(
        max_steps=args.max_steps,
        accelerator="cpu",
        devices=args.devices,
        strategy=args.strategy,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, loader)
    if args.output is not None:
        trainer.save_checkpoint(args.output)
    print(f"trained {trainer.global_step} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
