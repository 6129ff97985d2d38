"""The positive control of benchmarks/alignment_control.py at tiny sizes: the alignment alone must carry knowledge
that only the teacher holds into a student that never sees a label.

No teacher is pretrained and nothing is rendered (seconds on 2 cores): in a toy world every 16 x 16 patch has a
hidden value z in [0, 1]. The teacher (a random ViT) sees z directly, as the patch's brightness, so its features
are linear in z; the student sees a grating of random phase and orientation whose *frequency* is z, so that z is not
a linear function of the student's pixels: a linear probe on a random student learns nothing (chance level), nor on
one trained toward the same teacher with the pairs mixed up (each thermal image with another image's teacher
view: training without the correspondence); only an encoder that learned z from its teacher probes well.
``train_by_alignment`` (the benchmark's training, the main job's loss) and ``fit_ridge_probe`` (its probe) are the
functions under test. A change that stops the transfer (a cut gradient, teacher maps paired with the wrong images
or positions, a zero loss) leaves the student at chance and fails the test.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.utils.data import DataLoader

import alignment_control
from rgbhs.models.config import build_encoder

H, W, P = 48, 64, 16  # 3 x 4 patches
KW = {"embed_dim": 32, "depth": 2, "num_heads": 2}


def toy_world(n: int, seed: int) -> dict[str, torch.Tensor]:
    """``n`` image pairs: ``rgb`` (the teacher's view: z as brightness in [0, 1]), ``thermal`` (a grating of frequency
    z with a random phase and orientation per patch), and ``z`` (n, 3, 4)."""
    g = torch.Generator().manual_seed(seed)

    def per_patch(values: torch.Tensor) -> torch.Tensor:
        return values.repeat_interleave(P, 1).repeat_interleave(P, 2)

    z = torch.rand(n, H // P, W // P, generator=g)
    phase = per_patch(torch.rand(z.shape, generator=g) * 2 * math.pi)
    angle = per_patch(torch.rand(z.shape, generator=g) * math.pi)
    yy, xx = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    grating = torch.sin((0.15 + 0.6 * per_patch(z)) * (xx * torch.cos(angle) + yy * torch.sin(angle)) + phase)
    return {
        "thermal": grating[:, None].expand(-1, 3, -1, -1).contiguous(),
        "rgb": per_patch(z)[:, None].expand(-1, 3, -1, -1).contiguous(),
        "z": z,
    }


def _encoder(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_encoder("vit_small_patch16_dinov3", img_size=(H, W), **KW)


def probe_error(student: torch.nn.Module, labelled: dict, test: dict) -> float:
    """RMSE of the ridge probe from the student's patch features (every block) to z, fitted on ``labelled``."""
    features = alignment_control.encoder_features(student, labelled["thermal"])
    predict = alignment_control.fit_ridge_probe(features, labelled["z"].double(), torch.ones_like(labelled["z"]) > 0)
    pred = predict(alignment_control.encoder_features(student, test["thermal"]))
    return float((pred - test["z"].double()).square().mean().sqrt())


def aligned_student(train: dict, teacher_sees: str, seed: int = 0, steps: int = 250) -> torch.nn.Module:
    student, teacher = _encoder(seed), _encoder(1000 + seed).requires_grad_(False).eval()
    rgb = train["rgb"]
    if teacher_sees == "other_z":  # the same teacher images, each paired with another image's thermal view
        rgb = rgb[torch.randperm(len(rgb), generator=torch.Generator().manual_seed(7))]
    items = [
        {"thermal": t, "rgb": r, "confidence": torch.tensor(1.0)} for t, r in zip(train["thermal"], rgb, strict=True)
    ]
    loader = DataLoader(
        items, batch_size=8, shuffle=True, drop_last=True, generator=torch.Generator().manual_seed(seed)
    )
    # The teacher sees rgb as it is (no normalization), a raw image in [0, 1]; the confidence comes with the batch.
    contract = {"rgb_input": "raw", "max_value": 1.0, "teacher_normalization": None}
    alignment_control.train_by_alignment(student, teacher, loader, steps=steps, lr=3e-3, loss_options=contract)
    return student


def test_patch_targets_and_the_ridge_probe_recover_a_linear_map() -> None:
    depth = torch.rand(4, 1, 32, 48, generator=torch.Generator().manual_seed(0)) * 30 + 1
    depth[0, :, :16, :16] = 0.0  # a patch without ground truth
    target, mask = alignment_control.patch_log_depth(depth)
    assert target.shape == mask.shape == (4, 2, 3) and not bool(mask[0, 0, 0]) and int(mask.sum()) == 23
    reference = depth[1, 0, 16:, 16:32].double().log().mean()  # float64; the function takes the log in float32
    assert float(target[1, 1, 1]) == pytest.approx(float(reference), rel=1e-6)
    # Features that are a linear function of the target (plus nuisance dimensions) are probed almost exactly.
    g = torch.Generator().manual_seed(1)
    y = torch.randn(30, 2, 3, generator=g, dtype=torch.float64)
    features = torch.cat([y[..., None] * 2.0 - 1.0, torch.randn(30, 2, 3, 5, generator=g, dtype=torch.float64)], -1)
    predict = alignment_control.fit_ridge_probe(features, y, torch.ones_like(y, dtype=torch.bool))
    assert float((predict(features) - y).abs().max()) < 1e-2 and predict.ridge <= 1.0
    with pytest.raises(ValueError, match="at least 2 labelled images"):
        alignment_control.fit_ridge_probe(features[:1], y[:1], torch.ones_like(y[:1], dtype=torch.bool))
    with pytest.raises(ValueError, match="multiples of 16"):
        alignment_control.patch_log_depth(torch.ones(1, 1, 20, 32))


@pytest.mark.slow  # the positive control's study: 3 trainings of 250 steps
def test_alignment_alone_transfers_what_only_the_teacher_knows(one_thread: None) -> None:
    train, test = toy_world(96, 0), toy_world(48, 1)
    labelled = {k: v[:16] for k, v in train.items()}  # the probe's 16 labelled images
    chance = float(test["z"].double().std())  # predicting the mean: 0.286
    random_init = probe_error(_encoder(0), labelled, test)
    mixed_up = probe_error(aligned_student(train, "other_z"), labelled, test)
    toward_z = probe_error(aligned_student(train, "z"), labelled, test)
    # Measured (seed 0, one thread): chance 0.286, random 0.287, pairs mixed up 0.287, toward the z-seeing teacher
    # 0.160 (students of seeds 1 and 2: 0.121 and 0.093; mixed up: 0.362 and 0.287). Cutting the student's gradient
    # (its maps detached, with or without a graph-connected zero) or pairing each thermal image with the next one's
    # teacher maps inside the wrapper left the student at chance: the test failed each time (docs/alignment_study.md).
    assert random_init > 0.95 * chance and mixed_up > 0.95 * chance, (chance, random_init, mixed_up)
    assert toward_z < 0.7 * chance, (chance, random_init, mixed_up, toward_z)
