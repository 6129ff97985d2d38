"""The three alignment losses and the verifier dropped into a plain PyTorch loop (random tensors, CPU, seconds).

A frozen "teacher" maps RGB images to feature maps; a small trainable "student" maps thermal images to feature maps
of the same shape. The student is trained with the correlation, pooled-cosine and KL losses of RGB-HS, each
sample weighted by the luminance confidence of its RGB image, and the printed alignment loss goes down.

    python examples/quickstart.py
"""

from __future__ import annotations

import argparse

import torch
from torch import nn

from thermo_distill import CorrelationLoss, LuminanceConfidence, PooledCosineLoss, TemperatureKLLoss


def encoder(in_channels: int, width: int) -> nn.Module:
    """A stand-in for a ViT: 16x downsampling to a (B, width, H/16, W/16) map."""
    return nn.Sequential(
        nn.Conv2d(in_channels, width, kernel_size=4, stride=4),
        nn.GELU(),
        nn.Conv2d(width, width, kernel_size=4, stride=4),
    )


def main(argv: list[str] | None = None) -> list[float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)

    teacher = encoder(3, 32).eval().requires_grad_(False)  # frozen RGB teacher
    student = encoder(1, 32)  # trainable thermal student
    correlation, cosine, kl = CorrelationLoss(), PooledCosineLoss(), TemperatureKLLoss(temperature=2.0)
    verifier = LuminanceConfidence()
    optimizer = torch.optim.AdamW(student.parameters(), lr=3e-3)

    # A fixed toy "dataset": RGB images at different exposures and thermal images that see the same scene.
    rgb = torch.rand(8, 3, 64, 160) * torch.linspace(10, 255, 8).view(8, 1, 1, 1)
    thermal = rgb.mean(dim=1, keepdim=True) / 255 + 0.05 * torch.randn(8, 1, 64, 160)
    confidence = verifier(rgb)  # (B,) in [0, 1]: dark images supervise less
    print("confidence per image:", " ".join(f"{c:.2f}" for c in confidence.tolist()))

    history = []
    for step in range(args.steps):
        optimizer.zero_grad(set_to_none=True)  # first: the last step's gradients freed before this forward
        with torch.no_grad():
            target = teacher(rgb / 255)
        features = student(thermal)
        loss = (
            0.5 * correlation(features, target, weight=confidence)
            + 1.0 * cosine(features, target, weight=confidence)
            + 0.1 * kl(features, target, weight=confidence)
        )
        loss.backward()
        optimizer.step()
        history.append(loss.item())
        if step % 10 == 0 or step == args.steps - 1:
            print(f"step {step:3d}  alignment loss {loss.item():.4f}")
    print(f"alignment loss went from {history[0]:.4f} to {history[-1]:.4f}")
    return history


if __name__ == "__main__":
    main()
