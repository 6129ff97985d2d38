"""The strict encoder-weight loader: every real format gives the source model's features exactly, or an error.

Parity: a randomly initialised source model (Hugging Face via ``save_pretrained``, or a state_dict in Meta's DINOv3
key layout) and the timm encoder loaded from its file give the same patch tokens at every block (``FeatureTap`` on
both, raw block outputs), at two image sizes. The maximum absolute difference is printed (``pytest -s``).
"""

from __future__ import annotations

import argparse
import os

import pytest
import torch

timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
pytest.importorskip("safetensors")

from safetensors.torch import load_file, save_file  # noqa: E402

from rgbhs import build, cli  # noqa: E402
from rgbhs.models.mscrf import build_mscrf  # noqa: E402
from thermo_distill import FeatureTap  # noqa: E402
from thermo_distill.weights import WeightsError, load_encoder_weights  # noqa: E402

TOL = 2e-5  # float32 rounding of two implementations (different op order); measured maxima are printed


def _randomize(model: torch.nn.Module, seed: int) -> None:
    """Every parameter random (non-zero biases and layer scales), so that a dropped or misplaced tensor shows."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight") or ".norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=generator))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=generator))


def _timm(name: str, img: tuple[int, int], **kw) -> torch.nn.Module:
    options = dict(pretrained=False, num_classes=0, dynamic_img_size=True, img_size=img, depth=2, num_heads=2)
    options.update(kw)
    return timm.create_model(name, **options).eval()


def _max_diff(source: torch.nn.Module, target: torch.nn.Module, size: tuple[int, int]) -> float:
    x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(1))
    with FeatureTap(source) as ts, FeatureTap(target) as tt, torch.no_grad():
        source(x)
        target(x)
        a, b = ts.pop(), tt.pop()
    assert len(a) == len(b) == 2 and a[0].shape == b[0].shape
    return max(float((p - q).abs().max()) for p, q in zip(a, b, strict=True))


def _hf_dinov3(registers: int = 4, seed: int = 0):
    config = transformers.DINOv3ViTConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, image_size=32,
        patch_size=16, num_register_tokens=registers,
    )  # fmt: skip
    model = transformers.DINOv3ViTModel(config).eval()
    _randomize(model, seed)
    return model


def _hf_dinov2(registers: bool, seed: int = 0):
    kw = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2, image_size=56, patch_size=14)
    if registers:
        model = transformers.Dinov2WithRegistersModel(
            transformers.Dinov2WithRegistersConfig(num_register_tokens=4, **kw)
        )
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    model.eval()
    _randomize(model, seed)
    return model


@pytest.fixture(scope="module")
def hf_dirs(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("hf")
    models = {"dinov3": _hf_dinov3(), "dinov2": _hf_dinov2(False), "dinov2_reg": _hf_dinov2(True)}
    for name, model in models.items():
        model.save_pretrained(root / name)
    return root, models


PARITY = [
    ("dinov3", "vit_small_patch16_dinov3_qkvb", dict(embed_dim=32, mlp_ratio=2), (32, 32), [(32, 32), (48, 80)]),
    ("dinov2", "vit_small_patch14_dinov2", dict(embed_dim=32, mlp_ratio=2), (56, 56), [(56, 56), (84, 112)]),
    ("dinov2_reg", "vit_small_patch14_reg4_dinov2", dict(embed_dim=32, mlp_ratio=2), (56, 56), [(56, 56), (84, 112)]),
]


@pytest.mark.parametrize(("name", "arch", "kw", "img", "sizes"), PARITY, ids=[p[0] for p in PARITY])
@pytest.mark.parametrize("container", ["directory", "safetensors", "pytorch_model.bin", "state_dict"])
def test_hf_parity(hf_dirs, name, arch, kw, img, sizes, container, tmp_path, capsys):
    root, models = hf_dirs
    path = root / name
    if container == "safetensors":
        path = path / "model.safetensors"
    elif container == "pytorch_model.bin":
        folder = tmp_path / name
        folder.mkdir()
        torch.save(load_file(str(root / name / "model.safetensors")), folder / "pytorch_model.bin")
        path = folder
    elif container == "state_dict":  # torch.save(model.state_dict()): the in-memory names of this transformers
        path = tmp_path / "hf_state.pt"
        torch.save(models[name].state_dict(), path)
    encoder = _timm(arch, img, **kw)
    report = load_encoder_weights(encoder, path, verbose=True)
    line = capsys.readouterr().out
    assert report.format == ("hf-dinov3" if name == "dinov3" else "hf-dinov2")
    assert report.loaded == report.expected and not report.partial
    assert report.format in line and f"{report.loaded}/{report.expected} tensors" in line
    if container == "directory":
        assert report.path.endswith("model.safetensors") and report.name and report.name in line
    # DINOv2's position table is resized once at load time to the grid the encoder is built for (as build_encoder
    # does with the training size), the way transformers resizes it; at other sizes timm's own antialiased resize
    # runs instead (see test_dinov2_other_grid_difference). DINOv3 (RoPE) has no table: one encoder for all sizes.
    diffs = []
    for size in sizes:
        if name != "dinov3" and size != img:
            encoder = _timm(arch, size, **kw)
            load_encoder_weights(encoder, path)
        diffs.append(_max_diff(models[name], encoder, size))
    with capsys.disabled():
        print(f"\n{name} ({container}) -> {arch}: max |diff| per size {dict(zip(sizes, diffs, strict=True))}")
    assert max(diffs) < TOL, diffs


def test_hf_dinov3_nonzero_qv_bias_into_encoder_without_bias_fails(hf_dirs):
    root, _ = hf_dirs
    encoder = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match=r"q_proj\.bias.*--allow-partial-weights"):
        load_encoder_weights(encoder, root / "dinov3")
    report = load_encoder_weights(encoder, root / "dinov3", strict=False)
    assert report.partial and any("q_proj.bias" in k for k in report.unexpected_keys)


def test_hf_dinov3_zero_qv_bias_loads_into_encoder_without_bias(tmp_path, one_thread):
    source = _hf_dinov3(seed=3)
    with torch.no_grad():
        for name, p in source.named_parameters():
            if name.endswith(("q_proj.bias", "v_proj.bias")):
                p.zero_()
    source.save_pretrained(tmp_path)
    encoder = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=32, mlp_ratio=2)
    report = load_encoder_weights(encoder, tmp_path)
    assert report.loaded == report.expected and any(r == "zero" for r in report.skipped.values())
    assert _max_diff(source, encoder, (32, 48)) < TOL


@pytest.mark.parametrize("source", ["dinov2", "dinov2_reg"])
def test_dinov2_file_into_dinov3_encoder_fails(hf_dirs, source):
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match="do not fit the encoder|has shape"):
        load_encoder_weights(encoder, hf_dirs[0] / source)


def test_hf_dinov3_without_registers_into_reg_encoder_fails(tmp_path, one_thread):
    _hf_dinov3(registers=0).save_pretrained(tmp_path)
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match="reg_token"):
        load_encoder_weights(encoder, tmp_path)


# ======================================================================================================================
# Meta's DINOv3 layout (facebookresearch/dinov3 DinoVisionTransformer.state_dict())
# ======================================================================================================================
def _meta_state(source: torch.nn.Module, *, k_bias: float = 0.3, with_mask: bool = True) -> dict:
    """A timm Eva dinov3 (qkvb) state_dict renamed to Meta's layout: storage_tokens, fused qkv.bias with a k part
    (masked by bias_mask in Meta's LinearKMaskedBias), ls1/ls2.gamma, rope_embed.periods, mask_token."""
    out = {"mask_token": torch.randn(1, source.embed_dim), "rope_embed.periods": source.rope.periods.clone()}
    for key, value in source.state_dict().items():
        if key.endswith("attn.q_bias"):
            base = key[: -len("q_bias")]
            v_bias = source.state_dict()[base + "v_bias"]
            out[base + "qkv.bias"] = torch.cat([value, torch.full_like(value, k_bias), v_bias])
            if with_mask:
                mask = torch.ones(3 * value.numel())
                mask[value.numel() : 2 * value.numel()] = 0
                out[base + "qkv.bias_mask"] = mask
            continue
        if key.endswith("attn.v_bias"):
            continue
        key = key.replace("reg_token", "storage_tokens").replace("gamma_1", "ls1.gamma").replace("gamma_2", "ls2.gamma")
        out[key] = value
    return out


@pytest.fixture(scope="module")
def meta_source(one_thread):
    source = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    _randomize(source, 5)
    return source


def test_meta_dinov3_parity(meta_source, tmp_path, capsys):
    path = tmp_path / "dinov3_vits16_pretrain.pth"
    torch.save(_meta_state(meta_source), path)
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    report = load_encoder_weights(encoder, path)
    assert report.format == "meta-dinov3" and report.loaded == report.expected
    assert report.skipped["mask_token"] == "pretraining-only"
    assert report.skipped["rope_embed.periods"].startswith("RoPE periods")
    assert any(k.endswith("qkv.bias[k]") for k in report.skipped)
    diffs = [_max_diff(meta_source, encoder, size) for size in [(32, 32), (48, 80)]]
    with capsys.disabled():
        print(f"\nmeta-dinov3 (.pth, non-zero q/v biases) -> vit_small_patch16_dinov3_qkvb: max |diff| {diffs}")
    assert max(diffs) == 0.0  # the same tensors in the same model: bit-identical


def test_meta_dinov3_qv_bias_into_encoder_without_bias_fails(meta_source, tmp_path):
    """timm's checkpoint_filter_fn drops these biases and reports nothing; here it is an error naming them."""
    path = tmp_path / "meta.pth"
    torch.save(_meta_state(meta_source), path)
    encoder = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match=r"blocks\.0\.attn\.qkv\.bias"):
        load_encoder_weights(encoder, path)


def test_meta_dinov3_unmasked_nonzero_k_bias_fails(meta_source, tmp_path):
    path = tmp_path / "meta.pth"
    torch.save(_meta_state(meta_source, with_mask=False), path)
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match="not zero"):
        load_encoder_weights(encoder, path)


def test_meta_dinov3_other_rope_periods_fail(meta_source, tmp_path):
    state = _meta_state(meta_source)
    state["rope_embed.periods"] = state["rope_embed.periods"] * 2
    torch.save(state, tmp_path / "meta.pth")
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match="RoPE periods"):
        load_encoder_weights(encoder, tmp_path / "meta.pth")


# ======================================================================================================================
# timm files, directories, prefixes, training checkpoints, bad files
# ======================================================================================================================
def test_timm_safetensors_directory_and_prefixes(meta_source, tmp_path):
    state = meta_source.state_dict()
    hub = tmp_path / "timm_hub"
    hub.mkdir()
    save_file({k: v.contiguous() for k, v in state.items()}, hub / "model.safetensors")
    (hub / "config.json").write_text(
        '{"architecture": "vit_small_patch16_dinov3_qkvb", "pretrained_cfg": {"tag": "x"}}'
    )
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    report = load_encoder_weights(encoder, hub)
    assert (report.format, report.name, report.loaded) == ("timm", "vit_small_patch16_dinov3_qkvb.x", len(state))
    assert _max_diff(meta_source, encoder, (32, 32)) == 0.0
    for prefix in ("model.encoder.", "encoder.", "pretrained.", "module.", "module.encoder."):
        torch.save({"state_dict": {prefix + k: v for k, v in state.items()}, "epoch": 3}, tmp_path / "x.ckpt")
        fresh = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
        assert load_encoder_weights(fresh, tmp_path / "x.ckpt").prefix == prefix
        assert _max_diff(meta_source, fresh, (32, 32)) == 0.0
    decoy = {"model.encoder." + k: v for k, v in state.items()} | {"model.head.weight": torch.ones(3)}
    torch.save(decoy, tmp_path / "y.pt")
    assert load_encoder_weights(fresh, tmp_path / "y.pt", prefix="model.encoder.").loaded == len(state)
    with pytest.raises(WeightsError, match="prefix='nope.'"):
        load_encoder_weights(fresh, tmp_path / "y.pt", prefix="nope.")


def test_lightning_ckpt_with_namespace_names_file_and_fix(meta_source, tmp_path):
    state = {"model.encoder." + k: v for k, v in meta_source.state_dict().items()}
    path = tmp_path / "epoch=1.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": argparse.Namespace(lr=1.0)}, path)
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match=r"cannot be read safely.*Namespace.*weights_only=False") as info:
        load_encoder_weights(encoder, path)
    assert str(path) in str(info.value)


def test_bad_files(tmp_path):
    encoder = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=32, mlp_ratio=2)
    (tmp_path / "model.safetensors").write_text("not really\n")
    with pytest.raises(WeightsError, match="not a readable safetensors file"):
        load_encoder_weights(encoder, tmp_path / "model.safetensors")
    (tmp_path / "model.safetensors").unlink()
    (tmp_path / "notes.txt").write_text("these are not weights\n")
    with pytest.raises(WeightsError, match="is text"):
        load_encoder_weights(encoder, tmp_path / "notes.txt")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_encoder_weights(encoder, tmp_path / "none.pth")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        load_encoder_weights(encoder, empty)
    torch.save({"other.weight": torch.ones(2)}, tmp_path / "unrelated.pt")
    with pytest.raises(WeightsError, match="no known encoder layout"):
        load_encoder_weights(encoder, tmp_path / "unrelated.pt")
    torch.save({k: v for k, v in list(encoder.state_dict().items())[:-2]}, tmp_path / "partial.pt")
    with pytest.raises(WeightsError, match=r"norm\.weight"):
        load_encoder_weights(encoder, tmp_path / "partial.pt")
    report = load_encoder_weights(encoder, tmp_path / "partial.pt", strict=False)
    assert report.partial and report.missing_keys == ["norm.bias", "norm.weight"]
    assert "PARTIAL" in str(report)


def test_compiled_model_keys_load_under_any_prefix(meta_source, tmp_path):
    """torch.compile's state_dict (``_orig_mod.``), alone, under DDP's ``module.`` and inside a model's ``encoder``."""
    state = meta_source.state_dict()
    compiled = torch.compile(meta_source)  # its state_dict has the _orig_mod. prefix; nothing is compiled yet
    layouts = {
        "compiled": compiled.state_dict(),
        "ddp of compiled": {"module." + k: v for k, v in compiled.state_dict().items()},
        "compiled model, encoder inside": {"_orig_mod.encoder." + k: v for k, v in state.items()},
        "model with a compiled encoder": {"encoder._orig_mod." + k: v for k, v in state.items()},
    }
    for name, layout in layouts.items():
        assert any("_orig_mod." in k for k in layout), name
        torch.save({"model": layout}, tmp_path / "c.pt")
        fresh = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
        report = load_encoder_weights(fresh, tmp_path / "c.pt")
        assert report.compiled and report.loaded == report.expected == len(state), name
        assert "torch.compile keys" in str(report)
        assert _max_diff(meta_source, fresh, (32, 32)) == 0.0, name
    fresh = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    torch.save({"net._orig_mod.backbone." + k: v for k, v in state.items()}, tmp_path / "d.pt")
    with pytest.raises(WeightsError, match="no known encoder layout"):
        load_encoder_weights(fresh, tmp_path / "d.pt")  # 'net.backbone.' is not detected: it must be named
    assert load_encoder_weights(fresh, tmp_path / "d.pt", prefix="net._orig_mod.backbone.").loaded == len(state)


def test_non_finite_weights_are_refused_naming_the_tensor(meta_source, tmp_path):
    state = {k: v.clone() for k, v in meta_source.state_dict().items()}
    state["blocks.1.mlp.fc1.weight"][3, 5] = float("nan")
    state["norm.bias"][0] = float("inf")
    torch.save(state, tmp_path / "nan.pt")
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    for strict in (True, False):
        with pytest.raises(WeightsError, match=r"2 of \d+ tensors hold NaN or Inf.*blocks\.1\.mlp\.fc1\.weight \(1 of"):
            load_encoder_weights(encoder, tmp_path / "nan.pt", strict=strict)
    assert all(torch.equal(v, encoder.state_dict()[k]) for k, v in before.items())  # nothing was loaded


def test_a_damaged_file_is_called_damaged_not_untrusted(meta_source, tmp_path):
    torch.save(meta_source.state_dict(), tmp_path / "ok.pt")
    data = (tmp_path / "ok.pt").read_bytes()
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    cases = {
        "truncated.pt": data[: len(data) // 2],
        "garbage.pt": bytes([0x80, 0x02]) + b"\x00not a pickle" * 8,
        "zeros.pt": bytes(4096),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(WeightsError, match="is damaged or not a weights file") as info:
            load_encoder_weights(encoder, tmp_path / name)
        assert "weights_only=False" not in str(info.value) and name in str(info.value)


def test_wrong_size_names_tensor(tmp_path):
    big = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=64, mlp_ratio=2)
    torch.save(big.state_dict(), tmp_path / "big.pt")
    small = _timm("vit_small_patch16_dinov3", (32, 32), embed_dim=32, mlp_ratio=2)
    with pytest.raises(WeightsError, match="has shape"):
        load_encoder_weights(small, tmp_path / "big.pt")


def test_sharded_safetensors(meta_source, tmp_path):
    state = {k: v.contiguous() for k, v in meta_source.state_dict().items()}
    keys = sorted(state)
    half = len(keys) // 2
    save_file({k: state[k] for k in keys[:half]}, tmp_path / "model-00001-of-00002.safetensors")
    save_file({k: state[k] for k in keys[half:]}, tmp_path / "model-00002-of-00002.safetensors")
    weight_map = {k: f"model-0000{1 + (i >= half)}-of-00002.safetensors" for i, k in enumerate(keys)}
    (tmp_path / "model.safetensors.index.json").write_text(__import__("json").dumps({"weight_map": weight_map}))
    encoder = _timm("vit_small_patch16_dinov3_qkvb", (32, 32), embed_dim=32, mlp_ratio=2)
    assert load_encoder_weights(encoder, tmp_path).loaded == len(state)
    assert os.path.basename(load_encoder_weights(encoder, tmp_path).path) == "model.safetensors.index.json"


def test_dinov2_other_grid_difference(hf_dirs, capsys):
    """A DINOv2 encoder run at a grid other than the one it was built for resizes its position table with timm's
    antialiased bicubic, transformers with the plain one: a property of the models, not of the weights. Measured
    here so that the docs' statement stays true."""
    root, models = hf_dirs
    encoder = _timm("vit_small_patch14_dinov2", (56, 56), embed_dim=32, mlp_ratio=2)
    load_encoder_weights(encoder, root / "dinov2")
    shrunk = _max_diff(models["dinov2"], encoder, (42, 70))
    with capsys.disabled():
        print(f"\ndinov2 built for 4x4, run at a 3x5 grid: max |diff| {shrunk:.3g} (timm's antialiased resize)")
    assert shrunk > TOL  # if timm or transformers change their resize, the docs' statement must change too


# ======================================================================================================================
# the CLI (train_ms2.py --weights / --teacher-weights / --allow-partial-weights)
# ======================================================================================================================
def test_cli_prints_one_line_per_file_and_refuses_partial(tmp_path, capsys, one_thread):

    source = build_mscrf("tiny", img_size=(32, 64))
    torch.save({"model": source.state_dict()}, tmp_path / "student.pt")  # a whole-model file: its encoder.* part

    def parse(argv):
        return cli.resolve_args(cli.build_parser().parse_args(argv))

    args = parse(
        ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--weights", str(tmp_path / "student.pt")]
    )
    model = build.build_student(args)
    line = capsys.readouterr().out
    assert line.startswith("--weights: encoder weights ") and "timm, prefix 'encoder.'" in line
    for a, b in zip(model.encoder.state_dict().values(), source.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)

    partial = {k: v for k, v in source.encoder.state_dict().items() if not k.startswith("blocks.1.")}
    torch.save(partial, tmp_path / "partial.pt")
    args = parse(
        ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--teacher-weights", str(tmp_path / "partial.pt")]
    )
    with pytest.raises(ValueError, match=r"^--teacher-weights: .*partial\.pt.*--allow-partial-weights"):
        build.build_teacher(args, model.config)
    args.allow_partial_weights = True
    build.build_teacher(args, model.config)
    out = capsys.readouterr().out
    assert "PARTIAL" in out and "WARNING: --teacher-weights loaded only" in out and "--allow-partial-weights" in out

    # --weights-prefix names a prefix the loader does not detect
    torch.save({"net.backbone." + k: v for k, v in source.encoder.state_dict().items()}, tmp_path / "net.pt")
    argv = ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--weights", str(tmp_path / "net.pt")]
    with pytest.raises(ValueError, match=r"^--weights: .*no known encoder layout"):
        build.build_student(parse(argv))
    build.build_student(parse([*argv, "--weights-prefix", "net.backbone."]))
    assert "prefix 'net.backbone.'" in capsys.readouterr().out

    (tmp_path / "weights.txt").write_text("https://example.org/dinov3.pth\n")
    args = parse(
        ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--weights", str(tmp_path / "weights.txt")]
    )
    with pytest.raises(ValueError, match=r"^--weights: .*weights\.txt is not a weights file: it is text"):
        build.build_student(args)


def test_cli_accepts_a_directory(tmp_path, one_thread):

    folder = tmp_path / "hub"
    folder.mkdir()
    with pytest.raises(FileNotFoundError, match=r"--weights: .*hub is a directory without a weights file"):
        build.build_student(
            cli.resolve_args(
                cli.build_parser().parse_args(["--synthetic", "--preset", "tiny", "--weights", str(folder)])
            )
        )


@pytest.mark.parametrize("arch", ["vit_small_patch14_dinov2", "vit_small_patch14_reg4_dinov2"])
def test_meta_dinov2_layout(arch, tmp_path, capsys, one_thread):
    """Meta's DINOv2 .pth: ``register_tokens``, ``mask_token``, and a position table that includes the class
    position (timm's reg4 models add it to the class token instead)."""
    source = _timm(arch, (56, 56), embed_dim=32, mlp_ratio=2)
    _randomize(source, 7)
    state = {"mask_token": torch.randn(1, 32)}
    for key, value in source.state_dict().items():
        state[key.replace("reg_token", "register_tokens")] = value
    if source.no_embed_class:
        class_pos = torch.randn(1, 1, 32)
        state["cls_token"] = source.cls_token.detach() - class_pos
        state["pos_embed"] = torch.cat([class_pos, source.pos_embed.detach()], dim=1)
    torch.save(state, tmp_path / "dinov2_vits14_pretrain.pth")
    encoder = _timm(arch, (56, 56), embed_dim=32, mlp_ratio=2)
    report = load_encoder_weights(encoder, tmp_path / "dinov2_vits14_pretrain.pth")
    assert report.format == "meta-dinov2" and report.loaded == report.expected
    diff = _max_diff(source, encoder, (56, 56))
    with capsys.disabled():
        print(f"\nmeta-dinov2 -> {arch}: max |diff| {diff:.3g}")
    assert diff < TOL


def test_a_file_of_two_encoders_loads_the_one_asked_for_never_the_first_found(tmp_path, capsys, one_thread):
    """A distillation run's own file (student.* and teacher.*, two different encoders): without a prefix the loader
    refuses to guess (at fc1e028 it took student. for any flag, so --teacher-weights gave the teacher the student's
    weights); prefix= or prefer_prefix= picks one, and the report line says the file holds both. In train_ms2.py
    --teacher-weights takes teacher., --weights takes student., each said; --*-prefix picks another."""
    student, teacher = build_mscrf("tiny", img_size=(32, 64)), build_mscrf("tiny", img_size=(32, 64))
    _randomize(teacher.encoder, 7)
    both = {"student." + k: v for k, v in student.encoder.state_dict().items()}
    both |= {"teacher." + k: v for k, v in teacher.encoder.state_dict().items()}
    path = tmp_path / "run_encoders.pt"
    torch.save(both, path)

    def same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))

    fresh = build_mscrf("tiny", img_size=(32, 64)).encoder
    with pytest.raises(WeightsError, match=r"holds 2 encoders, under the prefixes \['student.', 'teacher.'\]: which"):
        load_encoder_weights(fresh, path)
    report = load_encoder_weights(fresh, path, prefer_prefix="teacher.")
    assert same(fresh, teacher.encoder) and report.prefix == "teacher."
    assert report.encoders == ["student.", "teacher."] and "(the file holds 2 encoders: 'student.', 'teacher.')" in str(
        report
    )
    assert load_encoder_weights(fresh, path, prefix="student.", prefer_prefix="teacher.").prefix == "student."
    assert same(fresh, student.encoder)
    one = tmp_path / "one.pt"  # a file of one encoder loads it whatever prefer_prefix says
    torch.save({"student." + k: v for k, v in student.encoder.state_dict().items()}, one)
    assert load_encoder_weights(fresh, one, prefer_prefix="teacher.").encoders == []

    args = cli.resolve_args(
        cli.build_parser().parse_args(
            ["--synthetic", "--preset", "tiny", "--img-size", "32", "64", "--weights", str(path)]
            + ["--teacher-weights", str(path)]
        )
    )
    capsys.readouterr()
    model = build.build_student(args)
    rgb = build.build_teacher(args, model.config)
    out = capsys.readouterr().out
    assert same(model.encoder, student.encoder) and same(rgb, teacher.encoder)
    assert (
        "--teacher-weights: took the encoder under 'teacher.', the one --teacher-weights takes from a file of " in out
    )
    assert "--weights: took the encoder under 'student.'" in out and "--teacher-weights-prefix PREFIX picks" in out
