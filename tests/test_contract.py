"""The public contract of the core, as it stood at fc1e028 before the core was split into components (issue 24):
every name in the modules' ``__all__``, the signatures of the public callables (names, kinds, defaults; new
parameters may only be added as keyword-only ones with a default), the wrapper's and the tap's public attributes,
``extra_repr``, ``state_dict`` keys and children, and objects pickled by that code.

``tests/data/pickled_fc1e028.pt`` was written by thermo_distill at fc1e028: two tiny timm DINOv3-style ViTs (depth 2,
patch 8, widths 32 and 16, seed 0), the student hooked by a ``HierarchicalSupervision`` and both held in an
``nn.ModuleDict``, torch.save'd with a thermal and an RGB batch and the loss that code computed on them.
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

import pytest
import timm
import torch
from torch import nn

from thermo_distill import FeatureTap, HierarchicalSupervision

pytestmark = pytest.mark.usefixtures("one_thread")

PICKLED = Path(__file__).parent / "data" / "pickled_fc1e028.pt"
EMPTY = repr(inspect.Parameter.empty)

ALL = {
    "thermo_distill": [
        "__version__",
        "functional",
        "metrics",
        "CorrelationLoss",
        "PooledCosineLoss",
        "TemperatureKLLoss",
        "LuminanceConfidence",
        "FeatureTap",
        "HierarchicalSupervision",
        "SupervisionOutput",
        "IMAGENET_MEAN",
        "IMAGENET_STD",
    ],
    "thermo_distill.functional": [
        "SupervisionOutput",
        "correlation_loss",
        "pooled_cosine_loss",
        "temperature_kl_loss",
        "luminance_confidence",
        "tokens_to_map",
        "global_pool",
        "hierarchical_loss",
    ],
    "thermo_distill.losses": ["CorrelationLoss", "PooledCosineLoss", "TemperatureKLLoss"],
    "thermo_distill.verification": ["LuminanceConfidence"],
    "thermo_distill.features": ["FeatureTap", "live_taps", "unwrap_model"],
    "thermo_distill.supervision": [
        "HierarchicalSupervision",
        "SupervisionOutput",
        "spaced_layers",
        "IMAGENET_MEAN",
        "IMAGENET_STD",
    ],
    "thermo_distill.metrics": [
        "DEPTH_METRIC_KEYS",
        "DISPARITY_METRIC_KEYS",
        "DepthMetricAccumulator",
        "DisparityMetricAccumulator",
        "MetricAccumulator",
        "depth_metrics",
        "disparity_metrics",
    ],
    "thermo_distill.weights": [
        "EncoderLoadReport",
        "WeightsError",
        "load_encoder_weights",
        "read_checkpoint",
        "safe_torch_load",
    ],
}

SIGNATURES = {
    "thermo_distill.CorrelationLoss": [
        ("mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
    ],
    "thermo_distill.PooledCosineLoss": [("pool", "KEYWORD_ONLY", "'max'"), ("reduction", "KEYWORD_ONLY", "'mean'")],
    "thermo_distill.TemperatureKLLoss": [
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("pool", "KEYWORD_ONLY", "'max'"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
        ("t_squared", "KEYWORD_ONLY", "False"),
    ],
    "thermo_distill.LuminanceConfidence": [
        ("max_value", "POSITIONAL_OR_KEYWORD", "255.0"),
        ("contrast_norm", "POSITIONAL_OR_KEYWORD", "'max'"),
    ],
    "thermo_distill.FeatureTap": [
        ("model", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("layers", "POSITIONAL_OR_KEYWORD", "None"),
        ("blocks", "KEYWORD_ONLY", "None"),
        ("prefix_tokens", "KEYWORD_ONLY", "None"),
        ("patch_size", "KEYWORD_ONLY", "None"),
        ("norm", "KEYWORD_ONLY", "False"),
        ("grad_only", "KEYWORD_ONLY", "False"),
        ("enabled", "KEYWORD_ONLY", "True"),
        ("max_pending", "KEYWORD_ONLY", "32"),
        ("layout", "KEYWORD_ONLY", "None"),
        ("strides", "KEYWORD_ONLY", "None"),
        ("options_name", "KEYWORD_ONLY", "None"),
    ],
    "thermo_distill.HierarchicalSupervision": [
        ("teacher", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("student", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("layers", "KEYWORD_ONLY", "None"),
        ("teacher_layers", "KEYWORD_ONLY", "None"),
        ("lambda_map", "KEYWORD_ONLY", "0.5"),
        ("lambda_cos", "KEYWORD_ONLY", "1.0"),
        ("lambda_kl", "KEYWORD_ONLY", "0.1"),
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("corr_mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("verification", "KEYWORD_ONLY", "'weight'"),
        ("token_norm", "KEYWORD_ONLY", "False"),
        ("projector", "KEYWORD_ONLY", "'auto'"),
        ("teacher_input_mean", "KEYWORD_ONLY", "None"),
        ("teacher_input_std", "KEYWORD_ONLY", "None"),
        ("max_value", "KEYWORD_ONLY", "255.0"),
        ("contrast_norm", "KEYWORD_ONLY", "'max'"),
        ("student_width", "KEYWORD_ONLY", "None"),
        ("teacher_width", "KEYWORD_ONLY", "None"),
        ("student_options", "KEYWORD_ONLY", "None"),
        ("teacher_options", "KEYWORD_ONLY", "None"),
        ("teacher_normalization", "KEYWORD_ONLY", "'imagenet'"),
        ("rgb_input", "KEYWORD_ONLY", "'raw'"),
        ("teacher_dtype", "KEYWORD_ONLY", "None"),
        ("capture", "KEYWORD_ONLY", "True"),
    ],
    "thermo_distill.SupervisionOutput": [
        ("loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("map_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("cos_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("kl_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("per_layer", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("confidence", "POSITIONAL_OR_KEYWORD", "None"),
    ],
    "thermo_distill.functional.SupervisionOutput": [
        ("loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("map_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("cos_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("kl_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("per_layer", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("confidence", "POSITIONAL_OR_KEYWORD", "None"),
    ],
    "thermo_distill.functional.correlation_loss": [
        ("student", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("teacher", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
        ("weight", "KEYWORD_ONLY", "None"),
    ],
    "thermo_distill.functional.pooled_cosine_loss": [
        ("student", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("teacher", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("pool", "KEYWORD_ONLY", "'max'"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
        ("weight", "KEYWORD_ONLY", "None"),
    ],
    "thermo_distill.functional.temperature_kl_loss": [
        ("student", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("teacher", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("pool", "KEYWORD_ONLY", "'max'"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
        ("weight", "KEYWORD_ONLY", "None"),
        ("t_squared", "KEYWORD_ONLY", "False"),
    ],
    "thermo_distill.functional.luminance_confidence": [
        ("rgb", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("max_value", "KEYWORD_ONLY", "255.0"),
        ("contrast_norm", "KEYWORD_ONLY", "'max'"),
    ],
    "thermo_distill.functional.tokens_to_map": [
        ("tokens", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("grid", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("prefix_tokens", "KEYWORD_ONLY", "0"),
    ],
    "thermo_distill.functional.global_pool": [
        ("x", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("pool", "POSITIONAL_OR_KEYWORD", "'max'"),
    ],
    "thermo_distill.functional.hierarchical_loss": [
        ("student_maps", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("teacher_maps", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("lambda_map", "KEYWORD_ONLY", "0.5"),
        ("lambda_cos", "KEYWORD_ONLY", "1.0"),
        ("lambda_kl", "KEYWORD_ONLY", "0.1"),
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("corr_mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("confidence", "KEYWORD_ONLY", "None"),
        ("verification", "KEYWORD_ONLY", "'weight'"),
    ],
    "thermo_distill.losses.CorrelationLoss": [
        ("mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
    ],
    "thermo_distill.losses.PooledCosineLoss": [
        ("pool", "KEYWORD_ONLY", "'max'"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
    ],
    "thermo_distill.losses.TemperatureKLLoss": [
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("pool", "KEYWORD_ONLY", "'max'"),
        ("reduction", "KEYWORD_ONLY", "'mean'"),
        ("t_squared", "KEYWORD_ONLY", "False"),
    ],
    "thermo_distill.verification.LuminanceConfidence": [
        ("max_value", "POSITIONAL_OR_KEYWORD", "255.0"),
        ("contrast_norm", "POSITIONAL_OR_KEYWORD", "'max'"),
    ],
    "thermo_distill.features.FeatureTap": [
        ("model", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("layers", "POSITIONAL_OR_KEYWORD", "None"),
        ("blocks", "KEYWORD_ONLY", "None"),
        ("prefix_tokens", "KEYWORD_ONLY", "None"),
        ("patch_size", "KEYWORD_ONLY", "None"),
        ("norm", "KEYWORD_ONLY", "False"),
        ("grad_only", "KEYWORD_ONLY", "False"),
        ("enabled", "KEYWORD_ONLY", "True"),
        ("max_pending", "KEYWORD_ONLY", "32"),
        ("layout", "KEYWORD_ONLY", "None"),
        ("strides", "KEYWORD_ONLY", "None"),
        ("options_name", "KEYWORD_ONLY", "None"),
    ],
    "thermo_distill.features.live_taps": [("model", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>")],
    "thermo_distill.features.unwrap_model": [("model", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>")],
    "thermo_distill.supervision.HierarchicalSupervision": [
        ("teacher", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("student", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("layers", "KEYWORD_ONLY", "None"),
        ("teacher_layers", "KEYWORD_ONLY", "None"),
        ("lambda_map", "KEYWORD_ONLY", "0.5"),
        ("lambda_cos", "KEYWORD_ONLY", "1.0"),
        ("lambda_kl", "KEYWORD_ONLY", "0.1"),
        ("temperature", "KEYWORD_ONLY", "1.0"),
        ("corr_mode", "KEYWORD_ONLY", "'columns'"),
        ("normalize", "KEYWORD_ONLY", "True"),
        ("verification", "KEYWORD_ONLY", "'weight'"),
        ("token_norm", "KEYWORD_ONLY", "False"),
        ("projector", "KEYWORD_ONLY", "'auto'"),
        ("teacher_input_mean", "KEYWORD_ONLY", "None"),
        ("teacher_input_std", "KEYWORD_ONLY", "None"),
        ("max_value", "KEYWORD_ONLY", "255.0"),
        ("contrast_norm", "KEYWORD_ONLY", "'max'"),
        ("student_width", "KEYWORD_ONLY", "None"),
        ("teacher_width", "KEYWORD_ONLY", "None"),
        ("student_options", "KEYWORD_ONLY", "None"),
        ("teacher_options", "KEYWORD_ONLY", "None"),
        ("teacher_normalization", "KEYWORD_ONLY", "'imagenet'"),
        ("rgb_input", "KEYWORD_ONLY", "'raw'"),
        ("teacher_dtype", "KEYWORD_ONLY", "None"),
        ("capture", "KEYWORD_ONLY", "True"),
    ],
    "thermo_distill.supervision.SupervisionOutput": [
        ("loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("map_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("cos_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("kl_loss", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("per_layer", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("confidence", "POSITIONAL_OR_KEYWORD", "None"),
    ],
    "thermo_distill.supervision.spaced_layers": [
        ("student_layers", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("student_depth", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("teacher_depth", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
    ],
    "thermo_distill.metrics.DepthMetricAccumulator": [
        ("min_depth", "KEYWORD_ONLY", "0.001"),
        ("max_depth", "KEYWORD_ONLY", "80.0"),
        ("median_scaling", "KEYWORD_ONLY", "False"),
    ],
    "thermo_distill.metrics.DisparityMetricAccumulator": [("max_disp", "KEYWORD_ONLY", "192.0")],
    "thermo_distill.metrics.MetricAccumulator": [
        ("kind", "POSITIONAL_OR_KEYWORD", "'depth'"),
        ("options", "VAR_KEYWORD", "<class 'inspect._empty'>"),
    ],
    "thermo_distill.metrics.depth_metrics": [
        ("pred", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("gt", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("min_depth", "KEYWORD_ONLY", "0.001"),
        ("max_depth", "KEYWORD_ONLY", "80.0"),
        ("median_scaling", "KEYWORD_ONLY", "False"),
    ],
    "thermo_distill.metrics.disparity_metrics": [
        ("pred_disp", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("gt_disp", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("max_disp", "KEYWORD_ONLY", "192.0"),
    ],
    "thermo_distill.weights.EncoderLoadReport": [
        ("path", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("loaded", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("missing_keys", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("unexpected_keys", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("format", "POSITIONAL_OR_KEYWORD", "'timm'"),
        ("expected", "POSITIONAL_OR_KEYWORD", "0"),
        ("prefix", "POSITIONAL_OR_KEYWORD", "''"),
        ("name", "POSITIONAL_OR_KEYWORD", "None"),
        ("skipped", "POSITIONAL_OR_KEYWORD", "<factory>"),
        ("compiled", "POSITIONAL_OR_KEYWORD", "False"),
        ("encoders", "POSITIONAL_OR_KEYWORD", "<factory>"),  # added after fc1e028 (issue 25 S5), with a default
    ],
    "thermo_distill.weights.WeightsError": [
        ("args", "VAR_POSITIONAL", "<class 'inspect._empty'>"),
        ("kwargs", "VAR_KEYWORD", "<class 'inspect._empty'>"),
    ],
    "thermo_distill.weights.load_encoder_weights": [
        ("encoder", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("path", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("strict", "KEYWORD_ONLY", "True"),
        ("prefix", "KEYWORD_ONLY", "None"),
        ("verbose", "KEYWORD_ONLY", "False"),
        ("prefer_prefix", "KEYWORD_ONLY", "None"),  # added after fc1e028 (issue 25 S5), keyword-only
    ],
    "thermo_distill.weights.read_checkpoint": [("path", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>")],
    "thermo_distill.weights.safe_torch_load": [
        ("path", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("what", "POSITIONAL_OR_KEYWORD", "'weights file'"),
    ],
    "HierarchicalSupervision.forward": [
        ("rgb", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("confidence", "KEYWORD_ONLY", "None"),
        ("student_maps", "KEYWORD_ONLY", "None"),
        ("student_size", "KEYWORD_ONLY", "None"),
    ],
    "HierarchicalSupervision.teacher_input": [("rgb", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>")],
    "HierarchicalSupervision.unnormalized": [("rgb", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>")],
    "HierarchicalSupervision.clear": [],
    "HierarchicalSupervision.remove": [],
    "HierarchicalSupervision.train": [("mode", "POSITIONAL_OR_KEYWORD", "True")],
    "FeatureTap.pop": [],
    "FeatureTap.maps_from": [
        ("outputs", "POSITIONAL_OR_KEYWORD", "<class 'inspect._empty'>"),
        ("image_size", "POSITIONAL_OR_KEYWORD", "None"),
    ],
    "FeatureTap.clear": [],
    "FeatureTap.capturing": [],
    "FeatureTap.remove": [],
}

# Public attributes besides nn.Module's own.
WRAPPER_ATTRIBUTES = [
    "capture",
    "clear",
    "confidence_fn",
    "layers",
    "loss_options",
    "max_value",
    "projectors",
    "remove",
    "removed",
    "rgb_input",
    "student",
    "student_tap",
    "teacher",
    "teacher_dtype",
    "teacher_input",
    "teacher_layers",
    "teacher_normalization",
    "teacher_statistics",
    "teacher_tap",
    "unnormalized",
]
# FeatureTap's public attributes at fc1e028 less ``role``, which existed only for the wrapper's one-wrapper rule (now
# kept by the wrapper's capture component) and was never documented.
TAP_ATTRIBUTES = [
    "blocks",
    "capturing",
    "clear",
    "depth",
    "enabled",
    "grad_only",
    "kind",
    "layers",
    "layout",
    "maps_from",
    "max_pending",
    "model",
    "norm",
    "options_name",
    "patch_size",
    "pending",
    "pop",
    "prefix_tokens",
    "remove",
    "removed",
    "width",
    "width_sources",
    "widths",
]
EXTRA_REPR = (
    "teacher=Eva, student=Eva, layers=[0, 1], teacher_layers=[0, 1], lambda_map=0.5, lambda_cos=1.0, lambda_kl=0.1, "
    "temperature=1.0, corr_mode='columns', normalize=True, verification='weight', rgb_input='raw', max_value=255.0, "
    "teacher_normalization='imagenet'"
)
TAP_REPR = (
    "FeatureTap(Eva, kind='timm', layers=[0, 1], prefix_tokens=5, patch_size=(16, 16), norm=False, grad_only=True, "
    "enabled=True)"
)
STATE_DICT = ["projectors.0.weight", "projectors.0.bias", "projectors.1.weight", "projectors.1.bias"]
CHILDREN = ["projectors", "confidence_fn"]


def _pair():
    torch.manual_seed(0)
    kw = dict(pretrained=False, depth=2, num_heads=2)
    teacher = timm.create_model("vit_small_patch16_dinov3", embed_dim=64, **kw)
    student = timm.create_model("vit_small_patch16_dinov3", embed_dim=32, **kw)
    return teacher, student


@pytest.mark.parametrize("module", sorted(ALL))
def test_every_public_name_is_where_it_was(module):
    found = importlib.import_module(module)
    assert set(ALL[module]) <= set(found.__all__)
    for name in ALL[module]:
        assert hasattr(found, name), f"{module}.{name}"


def _parameters(qualified: str) -> list[tuple[str, str, str]]:
    owner, _, name = qualified.rpartition(".")
    if owner in ("HierarchicalSupervision", "FeatureTap"):
        target = getattr({"HierarchicalSupervision": HierarchicalSupervision, "FeatureTap": FeatureTap}[owner], name)
    else:
        obj = getattr(importlib.import_module(owner), name)
        target = obj.__init__ if inspect.isclass(obj) else obj
    return [(p.name, p.kind.name, repr(p.default)) for p in inspect.signature(target).parameters.values()]


@pytest.mark.parametrize("qualified", sorted(SIGNATURES))
def test_signatures_keep_every_parameter_and_default(qualified):
    now = [p for p in _parameters(qualified) if p[0] != "self"]
    before = SIGNATURES[qualified]
    assert now[: len(before)] == before  # same names, order, kinds and defaults
    for name, kind, default in now[len(before) :]:  # additions: keyword-only, with a default
        assert kind == "KEYWORD_ONLY" and default != EMPTY, (qualified, name)


def test_wrapper_and_tap_attributes_repr_state_dict_and_children():
    teacher, student = _pair()
    hs = HierarchicalSupervision(teacher, student)
    base = set(dir(nn.Module()))
    assert set(WRAPPER_ATTRIBUTES) <= {a for a in dir(hs) if not a.startswith("_") and a not in base}
    assert set(TAP_ATTRIBUTES) <= {a for a in dir(hs.student_tap) if not a.startswith("_")}
    assert hs.extra_repr() == EXTRA_REPR
    assert repr(hs.student_tap) == TAP_REPR
    assert list(hs.state_dict()) == STATE_DICT
    assert [n for n, _ in hs.named_children()] == CHILDREN
    assert list(hs.parameters()) == list(hs.projectors.parameters())  # the teacher and student are not in it
    hs.remove()


def test_objects_pickled_by_the_code_before_the_split_load_and_train():
    from thermo_distill.features import _InertHook  # noqa: F401  (what the pickled hooks name)

    saved = torch.load(PICKLED, weights_only=False)
    holder, thermal, rgb = saved["holder"], saved["thermal"], saved["rgb"]
    hs, student = holder["hs"], holder["encoder"]
    assert hs.student is student and not hs.removed
    student(thermal)
    out = hs(rgb)
    torch.testing.assert_close(out.loss.detach(), saved["loss"], rtol=1e-6, atol=1e-7)
    out.loss.backward()
    assert all(p.grad is not None for p in hs.projectors.parameters())
    with pytest.raises(RuntimeError, match="already has a HierarchicalSupervision attached"):
        HierarchicalSupervision(hs.teacher, student)
    hs.remove()
    assert not any(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in student.modules())
