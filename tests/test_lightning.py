"""examples/lightning_rgbhs.py: fit, save_checkpoint, load_from_checkpoint, resume and ddp_spawn on CPU."""

from __future__ import annotations

import pytest
import torch

from thermo_distill.weights import load_encoder_weights

L = pytest.importorskip("lightning")
pytest.importorskip("timm")

from torch.utils.data import DataLoader  # noqa: E402

from lightning_rgbhs import RGBHSDepthModule, random_pairs  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def _trainer(max_steps: int, **kw) -> L.Trainer:
    options = dict(
        max_steps=max_steps,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    options.update(kw)
    return L.Trainer(**options)


def _loader() -> DataLoader:
    return DataLoader(random_pairs(8, (32, 64)), batch_size=2, shuffle=False)


def test_fit_save_load_resume(tmp_path):
    torch.manual_seed(0)
    module = RGBHSDepthModule()
    before = {k: v.clone() for k, v in module.state_dict().items()}
    teacher_before = {k: v.clone() for k, v in module.hs.teacher.state_dict().items()}
    trainer = _trainer(3)
    trainer.fit(module, _loader(), _loader())
    assert trainer.global_step == 3
    after = module.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith("model.encoder.blocks"))
    assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith("hs.projectors"))
    for k, v in module.hs.teacher.state_dict().items():  # frozen
        assert torch.equal(v, teacher_before[k]), k

    path = tmp_path / "step3.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    keys = set(ckpt["state_dict"])
    assert keys == set(after) and all(k.startswith(("model.", "hs.projectors.")) for k in keys)
    teacher_shapes = {tuple(v.shape) for v in module.hs.teacher.state_dict().values()} - {
        tuple(v.shape) for v in after.values()
    }
    assert not any(tuple(v.shape) in teacher_shapes for v in ckpt["state_dict"].values())  # no teacher tensor

    restored = RGBHSDepthModule.load_from_checkpoint(path, map_location="cpu")
    for k, v in restored.state_dict().items():
        assert torch.equal(v, after[k]), k
    assert restored.hs.student is restored.model.encoder

    resumed = _trainer(5)
    resumed.fit(restored, _loader(), ckpt_path=path)
    assert resumed.global_step == 5
    restored.hs.remove()
    module.hs.remove()


def test_checkpoint_encoder_loads_with_the_strict_loader(tmp_path):
    """The Lightning checkpoint (keys model.encoder.*) is a --weights file for train_ms2.py / load_encoder_weights."""

    module = RGBHSDepthModule()
    trainer = _trainer(1)
    trainer.fit(module, _loader())
    trainer.save_checkpoint(tmp_path / "run.ckpt")
    fresh = RGBHSDepthModule()
    fresh.hs.remove()
    report = load_encoder_weights(fresh.model.encoder, tmp_path / "run.ckpt")
    assert report.prefix == "model.encoder." and report.loaded == report.expected
    for k, v in fresh.model.encoder.state_dict().items():
        assert torch.equal(v, module.model.encoder.state_dict()[k]), k
    module.hs.remove()


@pytest.mark.slow
def test_ddp_spawn_two_cpu_processes():
    torch.manual_seed(0)
    module = RGBHSDepthModule()
    before = {k: v.clone() for k, v in module.state_dict().items()}
    trainer = _trainer(2, devices=2, strategy="ddp_spawn")
    trainer.fit(module, _loader())  # pickles the module (and its wrapper) into two gloo processes
    after = module.state_dict()  # ddp_spawn copies rank 0's trained weights back into this process
    assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith("model.encoder.blocks"))
    assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith("hs.projectors"))
    module.hs.remove()
