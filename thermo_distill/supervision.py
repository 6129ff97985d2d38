"""HierarchicalSupervision: the RGB-HS alignment loss (paper Sec. 3.2-3.4) for any two ViT encoders.

It fits into a training loop that already exists::

    hs = HierarchicalSupervision(teacher=rgb_vit, student=model.encoder)
    pred = model(thermal)          # the normal forward; hooks capture the student's patch maps
    out = hs(rgb)                  # rgb: raw 0..255; teacher forward under no_grad + alignment against the maps
    (depth_loss(pred, gt) + out.loss).backward()

Design (and why):

- The teacher input cannot silently be wrong: ``hs(rgb)`` takes the RGB image in a declared range (``max_value``,
  255 by default) and builds the teacher's input itself with declared statistics (``teacher_normalization``,
  ImageNet's by default: what DINOv3's LVD-1689M models were trained with), so the default path is right for real
  weights. A batch normalized beforehand (a data loader that does it in its workers) is declared with
  ``rgb_input="normalized"``. The confidence always comes from the unnormalized image.
- Data never stops a run: the declared range is compared with the first batches only (until one of them settles
  it, at most a few calls), never with one batch mid-training; afterwards nothing is inspected, values outside the
  range (resize overshoot) are clipped for the confidence and a dark batch gets a low confidence.

- The teacher is frozen (``requires_grad_(False)``), put in eval mode before every forward and run under
  ``torch.no_grad()`` (not ``inference_mode``, whose tensors the loss could not save for backward). It is kept out of
  ``state_dict()`` and ``parameters()`` (checkpoints hold the student's training state, the teacher comes from its
  own weights file) but follows ``.to()``/``.cuda()``/``.half()``.
- The student is *not* a submodule: its parameters belong to the user's model and optimizer. Only the projectors
  (when widths differ) are parameters of this module.
- Student hooks capture only forwards with grad enabled, never during the backward pass (activation-checkpoint
  recomputation), and teacher hooks only inside ``hs(...)``, so validation passes, visualizations and extra teacher
  runs never disturb the next loss. Captures are released by every ``hs(...)`` call, successful or not.
- One live wrapper per student: a second one on the same student is refused while the first is attached (both
  would capture every forward). A wrapper that is garbage-collected without :meth:`remove` takes its hooks off.
- Pickling and copying (``torch.save``, ``pickle``, ``copy.deepcopy``, Lightning ``ddp_spawn``) drop the taps and
  re-attach new ones to the copied student and teacher; a copy of the *student alone* (an EMA) carries only inert
  hooks (see :mod:`thermo_distill.features`), never ones writing into this wrapper.
"""

from __future__ import annotations

import math
import sys
import warnings
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import check_loss_options as _check_loss_options
from ._checks import check_max_value as _check_max_value
from ._discovery import find_blocks, option_hint
from ._runtime import has_data as _has_data
from .features import FeatureTap, live_taps, unwrap_model
from .functional import SupervisionOutput, hierarchical_loss
from .verification import LuminanceConfidence

__all__ = ["HierarchicalSupervision", "SupervisionOutput", "spaced_layers", "IMAGENET_MEAN", "IMAGENET_STD"]

# What Meta's DINOv3 (LVD-1689M) and DINOv2 ViTs were trained with, per channel (R, G, B) of images in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_NORMALIZATIONS = {"imagenet": (IMAGENET_MEAN, IMAGENET_STD)}
_RGB_INPUTS = ("raw", "normalized")

_TAP_OPTIONS = ("blocks", "prefix_tokens", "patch_size", "max_pending", "layout", "strides")
_STUDENT_ROLE = "HierarchicalSupervision student"
# The declared input range is compared with at most this many first batches: a batch that is clearly in range
# settles it at once; only as many consecutive near-black batches are taken for a wrong declaration.
_RANGE_CHECK_CALLS = 8
# A raw batch whose brightest value is below this fraction of max_value is near-black: it may be a dark frame, or
# an image in a smaller range than declared (in [0, 1], or already normalized), so it settles nothing.
_NEAR_BLACK = 0.03
# Beyond this fraction of the range (below 0, above max_value) no resize overshoot goes: a wrong declaration.
_OUT_OF_RANGE = 0.25


def _release(*taps: FeatureTap) -> None:
    for tap in taps:
        tap.remove()


def spaced_layers(student_layers: Sequence[int], student_depth: int, teacher_depth: int) -> list[int]:
    """Teacher blocks at the same relative depth as the student blocks: block ``i`` of ``D_s`` (output at depth
    fraction ``(i + 1) / D_s``) maps to teacher block ``round((i + 1) * D_t / D_s) - 1``, so the last maps to the
    last and, for every block of a 12-block student and a 24-block teacher, the teacher blocks are 1, 3, ..., 23.

    Example:
        >>> spaced_layers(range(12), 12, 24)[:3], spaced_layers([11], 12, 24)
        ([1, 3, 5], [23])
    """
    for name, depth in (("student_depth", student_depth), ("teacher_depth", teacher_depth)):
        if isinstance(depth, bool) or not isinstance(depth, int) or depth <= 0:
            raise ValueError(f"{name} must be a positive int, got {depth!r}")
    out = []
    for index in student_layers:
        if not 0 <= index < student_depth:
            raise ValueError(f"student layer {index} is out of range 0..{student_depth - 1}")
        out.append(max(0, min(teacher_depth - 1, math.floor((index + 1) * teacher_depth / student_depth + 0.5) - 1)))
    return out


def _widths(value: int | Sequence[int] | None, found: Sequence[int | None], count: int, name: str) -> list[int] | None:
    if value is None:
        return None if any(w is None for w in found) else [int(w) for w in found]  # type: ignore[arg-type]
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value] * count
    if len(value) != count or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        raise ValueError(f"{name} must be a positive int or {count} positive ints (one per layer), got {value!r}")
    return list(value)


def _channel_stats(value: Any, name: str) -> tuple[float, float, float]:
    try:
        stats = tuple(float(v) for v in torch.as_tensor(value, dtype=torch.float64).flatten().tolist())
    except (TypeError, ValueError, RuntimeError):
        stats = ()
    if len(stats) != 3 or not all(math.isfinite(v) for v in stats):
        raise ValueError(f"{name} must be 3 finite numbers (R, G, B), got {value!r}")
    return stats  # type: ignore[return-value]


def _normalization(value: Any) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """``teacher_normalization`` as (mean, std) of images in [0, 1], or None (the teacher gets ``rgb`` as it is)."""
    if value is None or value == "none":
        return None
    if isinstance(value, str):
        if value not in _NORMALIZATIONS:
            raise ValueError(
                f"teacher_normalization must be one of {sorted(_NORMALIZATIONS)}, 'none'/None or a (mean, std) pair "
                f"of images in [0, 1], got {value!r}"
            )
        return _NORMALIZATIONS[value]
    if not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"teacher_normalization must be a name, None or a (mean, std) pair, got {value!r}")
    mean = _channel_stats(value[0], "teacher_normalization mean")
    std = _channel_stats(value[1], "teacher_normalization std")
    if not all(v > 0 for v in std):
        raise ValueError(f"teacher_normalization std must be positive, got {std}")
    if max(*mean, *std) > 1.5:
        raise ValueError(
            f"teacher_normalization statistics are those of images in [0, 1] (ImageNet: mean {IMAGENET_MEAN}, std "
            f"{IMAGENET_STD}), got mean {mean} and std {std}, which look like 0..255 units: divide them by 255 (the "
            "wrapper divides rgb by max_value first)"
        )
    return mean, std


def _suggestion(mean: tuple[float, ...], std: tuple[float, ...]) -> str:
    if all(abs(a - b) < 1e-4 for a, b in zip((*mean, *std), (*IMAGENET_MEAN, *IMAGENET_STD), strict=True)):
        return "'imagenet'"
    return f"({tuple(round(v, 6) for v in mean)}, {tuple(round(v, 6) for v in std)})"


def _compiled_before() -> bool:
    """Whether torch.compile has built any graph in this process (without importing dynamo when it never ran)."""
    utils = sys.modules.get("torch._dynamo.utils")
    try:
        return utils is not None and int(utils.counters["stats"]["unique_graphs"]) > 0
    except (AttributeError, KeyError, TypeError):
        return False


class HierarchicalSupervision(nn.Module):
    r"""The RGB-HS alignment loss between a frozen RGB teacher ViT and a thermal student encoder, from hooks.

    ``hs(rgb)`` returns :func:`~thermo_distill.functional.hierarchical_loss` (paper Eq. 2-12) between the patch maps
    captured from the student's forward(s) since the last call and the teacher's maps on ``rgb``:

    .. math::
        \frac{1}{N L} \sum_{n} \sum_{l} w_n \big[\lambda_{map} L_{corr} + \lambda_{cos} L_{cos}
        + \lambda_{kl} L_{KL}\big]^{(n, l)}

    - the teacher's input: ``rgb`` is the raw image in ``[0, max_value]`` (``rgb_input="raw"``, default); the
      wrapper gives the teacher ``(rgb / max_value - mean) / std`` with ``teacher_normalization``'s statistics
      (ImageNet's by default, those of DINOv3's LVD-1689M and DINOv2 ViTs). ``rgb_input="normalized"`` declares
      ``rgb`` already normalized with those statistics (passed on unchanged); ``teacher_normalization=None`` passes
      the raw ``rgb`` unchanged (a teacher that normalizes inside). :meth:`teacher_input` shows what the teacher gets.
    - layers: ``layers`` (default every student block: the paper's L is the number of encoder layers);
      ``teacher_layers`` default to the same indices when the depths are equal, else to :func:`spaced_layers`.
    - widths: when student and teacher widths differ, ``projector="auto"`` creates one trainable 1x1 conv per
      layer (student -> teacher width) here, so that ``hs.parameters()`` can be handed to the optimizer. The widths
      are read at construction (``embed_dim``, timm ``feature_info``, per-stage lists such as ``num_features``) and
      checked against what the layers output at every call (an error says what was found and what to pass).
    - grids: each layer has its own grid (the patch grid of a ViT; the grid a stage returns or its stride for
      hierarchical encoders); teacher maps are resized (bilinear, antialiased) to each student grid.
    - verification: the confidence is ``LuminanceConfidence`` of the unnormalized image unless ``confidence=`` is
      passed; ``verification`` chooses how it is applied (see ``hierarchical_loss``).
    - several student forwards before one ``hs(rgb)`` (stereo: left then right) are concatenated along the batch in
      order; ``rgb`` must hold the matching RGB images in the same order.
    - the explicit path: ``hs(rgb, student_maps=maps)`` takes maps you extracted (timm ``forward_intermediates``,
      HF ``output_hidden_states``, dinov3 ``get_intermediate_layers``) instead of the hooks, with the same loss;
      build with ``capture=False`` for students the hooks cannot reach (fullgraph compile, FSDP2, exported models).

    Args:
        teacher: frozen RGB encoder (timm ViT/Eva, HF Dinov2/DINOv3ViT, dinov3 ``DinoVisionTransformer``...).
        student: the thermal encoder (the module your model runs; DDP/compiled wrappers are unwrapped).
        layers: student block indices (negative allowed). Default: every block.
        teacher_layers: teacher block indices, one per student layer.
        lambda_map, lambda_cos, lambda_kl, temperature, corr_mode, normalize, verification: as
            :func:`~thermo_distill.functional.hierarchical_loss`.
        token_norm: apply each model's final norm to its captured layers (``FeatureTap(norm=True)``).
        projector: ``"auto"`` (1x1 convs when widths differ), ``None`` (widths must match), or a sequence of
            ``len(layers)`` modules mapping student maps to the teacher width.
        max_value: white level of the raw RGB image (255 for 8-bit, 1.0 for [0, 1], 65535 for 16-bit).
        teacher_normalization: the teacher's input statistics: ``"imagenet"`` (default), a ``(mean, std)`` pair of
            3 values each for images in [0, 1], or ``None`` (no normalization: the teacher gets ``rgb`` as passed).
        rgb_input: ``"raw"`` (``rgb`` in ``[0, max_value]``; the wrapper normalizes it for the teacher) or
            ``"normalized"`` (``rgb`` already normalized with ``teacher_normalization``; undone for the confidence).
        teacher_dtype: run the teacher in this dtype (``torch.bfloat16``, ``torch.float16``): its weights are cast
            once (halving its memory; it is frozen, so nothing is lost for training) and its input too; the losses
            are still computed in float32. ``None``: the teacher's own dtype.
        capture: hook the student (default). ``False``: no student hooks; every call takes ``student_maps=``.
        contrast_norm: ``contrast_norm`` of :class:`~thermo_distill.verification.LuminanceConfidence`.
        student_width, teacher_width: channel counts (an int, or one per layer) when they cannot be read from the
            models, or are read wrongly (the error at the first call says which to pass).
        student_options, teacher_options: ``blocks``/``prefix_tokens``/``patch_size``/``max_pending``/``layout``/
            ``strides`` options of the :class:`~thermo_distill.features.FeatureTap` of each model.
        teacher_input_mean, teacher_input_std: deprecated (a ``FutureWarning`` says what to write instead): the
            statistics, in the units of the raw image, of an ``rgb`` normalized beforehand; they mean
            ``rgb_input="normalized", teacher_normalization=(mean / max_value, std / max_value)``.

    Shape:
        - rgb: :math:`(B, 3, H_{rgb}, W_{rgb})`, ``B`` = the student forwards' total batch; float or uint8.
        - confidence: :math:`(B,)` in [0, 1].

    Example:
        >>> import timm
        >>> kw = dict(pretrained=False, depth=2, num_heads=2)
        >>> teacher = timm.create_model("vit_small_patch16_dinov3", embed_dim=64, **kw)
        >>> student = timm.create_model("vit_small_patch16_dinov3", embed_dim=32, **kw)
        >>> hs = HierarchicalSupervision(teacher, student)  # widths differ: two 1x1 projectors
        >>> _ = student(torch.rand(2, 3, 32, 64))           # the thermal forward (your model's encoder)
        >>> out = hs(torch.rand(2, 3, 32, 64) * 255)        # raw RGB; the teacher gets it ImageNet-normalized
        >>> out.loss.backward()
        >>> sorted(out.as_dict())[:3], len(list(hs.parameters()))
        (['confidence', 'cos_loss', 'kl_loss'], 4)
        >>> hs.remove()
    """

    def __init__(
        self,
        teacher: nn.Module,
        student: nn.Module,
        *,
        layers: Sequence[int] | None = None,
        teacher_layers: Sequence[int] | None = None,
        lambda_map: float = 0.5,
        lambda_cos: float = 1.0,
        lambda_kl: float = 0.1,
        temperature: float = 1.0,
        corr_mode: str = "columns",
        normalize: bool = True,
        verification: str | None = "weight",
        token_norm: bool = False,
        projector: str | Sequence[nn.Module] | None = "auto",
        teacher_input_mean: Sequence[float] | Tensor | None = None,
        teacher_input_std: Sequence[float] | Tensor | None = None,
        max_value: float = 255.0,
        contrast_norm: str = "max",
        student_width: int | Sequence[int] | None = None,
        teacher_width: int | Sequence[int] | None = None,
        student_options: Mapping[str, Any] | None = None,
        teacher_options: Mapping[str, Any] | None = None,
        teacher_normalization: str | tuple[Sequence[float], Sequence[float]] | None = "imagenet",
        rgb_input: str = "raw",
        teacher_dtype: torch.dtype | None = None,
        capture: bool = True,
    ) -> None:
        super().__init__()
        verification = _check_loss_options(verification, corr_mode, temperature, lambda_map, lambda_cos, lambda_kl)
        self.loss_options = dict(
            lambda_map=lambda_map,
            lambda_cos=lambda_cos,
            lambda_kl=lambda_kl,
            temperature=temperature,
            corr_mode=corr_mode,
            normalize=normalize,
            verification=verification,
        )
        if teacher_dtype is not None and not (
            isinstance(teacher_dtype, torch.dtype) and teacher_dtype.is_floating_point
        ):
            raise ValueError(
                f"teacher_dtype must be a floating torch.dtype (e.g. torch.bfloat16) or None, got {teacher_dtype!r}"
            )
        if not isinstance(capture, bool):
            raise ValueError(f"capture must be True or False, got {capture!r}")
        self.teacher_dtype = teacher_dtype
        self.capture = capture
        stats = self._input_contract(teacher_normalization, rgb_input, teacher_input_mean, teacher_input_std, max_value)
        teacher_module, student_module = unwrap_model(teacher), unwrap_model(student)
        student_params = {id(p) for p in student_module.parameters()}
        if teacher_module is student_module or any(id(p) in student_params for p in teacher_module.parameters()):
            raise ValueError(
                "teacher and student share parameters; the teacher is frozen, so give the student its own copy "
                "(e.g. copy.deepcopy(teacher))"
            )
        for tap in live_taps(student_module):
            if getattr(tap, "role", None) == _STUDENT_ROLE:
                raise RuntimeError(
                    f"{type(student_module).__name__} already has a HierarchicalSupervision attached (its hooks "
                    "would capture every forward for both wrappers); call remove() on the first wrapper (or use it "
                    "as a context manager) before creating another on the same student"
                )
        taps = {}
        for name, options in (("student", student_options), ("teacher", teacher_options)):
            options = dict(options or {})
            unknown = sorted(set(options) - set(_TAP_OPTIONS))
            if unknown:
                raise ValueError(f"{name}_options accepts {list(_TAP_OPTIONS)}, got unknown key(s) {unknown}")
            taps[name] = {**options, "options_name": f"{name}_options"}

        # Private attributes outside nn.Module's registries: not in state_dict(), parameters(), children().
        object.__setattr__(self, "_teacher", teacher_module)
        object.__setattr__(self, "_student", student_module)
        teacher_module.requires_grad_(False)
        teacher_module.eval()
        if teacher_dtype is not None:
            teacher_module.to(teacher_dtype)

        def prefixed(role: str, make: Callable[[], Any]) -> Any:
            try:
                return make()
            except (ValueError, TypeError) as error:
                raise type(error)(f"{role}: {error}") from None

        student_tap = prefixed(
            "student",
            lambda: FeatureTap(student_module, layers, norm=token_norm, grad_only=True, **taps["student"]),
        )
        if not capture:
            student_tap.remove()  # its configuration converts the maps passed in; no hook on the student
        try:
            if teacher_layers is None:
                blocks = prefixed(
                    "teacher",
                    lambda: find_blocks(teacher_module, taps["teacher"].get("blocks"), option_hint("teacher_options"))[
                        0
                    ],
                )
                teacher_layers = (
                    list(student_tap.layers)
                    if len(blocks) == student_tap.depth
                    else spaced_layers(student_tap.layers, student_tap.depth, len(blocks))
                )
            elif isinstance(teacher_layers, (int, str)) or len(teacher_layers) != len(student_tap.layers):
                raise ValueError(
                    f"teacher_layers must give one teacher block per student layer ({len(student_tap.layers)}), "
                    f"got {teacher_layers!r}"
                )
            teacher_tap = prefixed(
                "teacher",
                lambda: FeatureTap(
                    teacher_module, list(teacher_layers), norm=token_norm, enabled=False, **taps["teacher"]
                ),
            )
        except BaseException:
            student_tap.remove()
            raise
        student_tap.role = _STUDENT_ROLE
        object.__setattr__(self, "_student_tap", student_tap)
        object.__setattr__(self, "_teacher_tap", teacher_tap)
        object.__setattr__(
            self,
            "_tap_kwargs",
            (
                dict(layers=layers, norm=token_norm, grad_only=True, **taps["student"]),
                dict(layers=list(teacher_layers), norm=token_norm, enabled=False, **taps["teacher"]),
            ),
        )
        weakref.finalize(self, _release, student_tap, teacher_tap).atexit = False

        try:
            self.projectors = self._build_projectors(projector, student_width, teacher_width)
            confidence_white = max_value if self.rgb_input == "raw" else 1.0  # undone normalization: [0, 1]
            self.confidence_fn = LuminanceConfidence(max_value=confidence_white, contrast_norm=contrast_norm)
        except BaseException:
            self.remove()
            raise
        # Python floats (exact in float64 too), made into tensors once per device and dtype; not in checkpoints.
        self.teacher_statistics: tuple[tuple[float, ...], tuple[float, ...]] | None = stats
        self._statistics_cache: dict[tuple[torch.device, torch.dtype], tuple[Tensor, Tensor]] = {}
        self._range_checks_left = _RANGE_CHECK_CALLS
        self._near_black_seen: list[tuple[float, float]] = []

    def _input_contract(
        self,
        teacher_normalization: Any,
        rgb_input: str,
        teacher_input_mean: Any,
        teacher_input_std: Any,
        max_value: float,
    ) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """Validate the teacher-input arguments; set ``rgb_input``, ``max_value``, ``teacher_normalization``; return
        the (mean, std) the teacher's input is normalized with, in [0, 1] units (None: none)."""
        if rgb_input not in _RGB_INPUTS:
            raise ValueError(f"rgb_input must be one of {list(_RGB_INPUTS)}, got {rgb_input!r}")
        _check_max_value(max_value)
        self.max_value = float(max_value)
        if teacher_input_mean is None and teacher_input_std is None:
            stats = _normalization(teacher_normalization)
            if rgb_input == "normalized" and stats is None:
                raise ValueError(
                    "rgb_input='normalized' needs the statistics rgb was normalized with: pass "
                    "teacher_normalization='imagenet' or a (mean, std) pair of images in [0, 1]"
                )
            self.rgb_input = rgb_input
            self.teacher_normalization = teacher_normalization if isinstance(teacher_normalization, str) else stats
            return stats
        # Deprecated: statistics in the units of the raw image, of an rgb normalized beforehand.
        if teacher_normalization != "imagenet" or rgb_input != "raw":
            raise ValueError(
                "teacher_input_mean/teacher_input_std (deprecated) cannot be combined with teacher_normalization or "
                "rgb_input; write rgb_input='normalized', teacher_normalization=(mean, std) of images in [0, 1]"
            )
        raw_mean = (
            _channel_stats(teacher_input_mean, "teacher_input_mean") if teacher_input_mean is not None else (0.0,) * 3
        )
        raw_std = (
            _channel_stats(teacher_input_std, "teacher_input_std") if teacher_input_std is not None else (1.0,) * 3
        )
        if not all(v > 0 for v in raw_std):
            raise ValueError(f"teacher_input_std must be positive, got {teacher_input_std!r}")
        mean = tuple(v / max_value for v in raw_mean)
        std = tuple(v / max_value for v in raw_std)
        warnings.warn(
            "teacher_input_mean/teacher_input_std are deprecated: for an rgb normalized beforehand write "
            f"rgb_input='normalized', teacher_normalization={_suggestion(mean, std)} (statistics of images in "
            "[0, 1]; max_value is then not needed); or pass the raw image with max_value= and let the wrapper "
            "normalize it (the default, teacher_normalization='imagenet')",
            FutureWarning,
            stacklevel=3,
        )
        if max(*raw_mean, *raw_std) <= 1 and max_value > 1:
            warnings.warn(
                f"teacher_input_mean/std look like statistics of images in [0, 1], but max_value={max_value}: the "
                "undone image would be scored as nearly black (confidence ~0). Pass max_value=1.0 if the raw "
                "images are in [0, 1]",
                stacklevel=3,
            )
        self.rgb_input = "normalized"
        self.teacher_normalization = (mean, std)
        return mean, std

    # ---------------------------------------------------------------------------------------------------------------
    def _build_projectors(
        self,
        projector: str | Sequence[nn.Module] | None,
        student_width: int | Sequence[int] | None,
        teacher_width: int | Sequence[int] | None,
    ) -> nn.ModuleList | None:
        count = len(self._student_tap.layers)
        if projector is not None and not isinstance(projector, str):
            modules = list(projector)
            if len(modules) != count or not all(isinstance(m, nn.Module) for m in modules):
                raise ValueError(f"projector must be 'auto', None or {count} nn.Modules (one per layer)")
            return nn.ModuleList(modules)
        if projector not in ("auto", None):
            raise ValueError(f"projector must be 'auto', None or a sequence of modules, got {projector!r}")
        s_widths = _widths(student_width, self._student_tap.widths, count, "student_width")
        t_widths = _widths(teacher_width, self._teacher_tap.widths, count, "teacher_width")
        # What the layers must output: checked at every call, so that a width read wrongly (an attribute that
        # is not the stage's output width) is an error naming the real widths, never a projector of wrong shape.
        sources = {
            "student": "student_width" if student_width is not None else self._student_tap.width_sources,
            "teacher": "teacher_width" if teacher_width is not None else self._teacher_tap.width_sources,
        }
        object.__setattr__(self, "_expected_widths", {"student": s_widths, "teacher": t_widths, "sources": sources})
        if s_widths is None or t_widths is None:
            if projector is None:
                return None  # the channel counts are checked at every call
            missing = " and ".join(
                n for n, w in (("student_width", s_widths), ("teacher_width", t_widths)) if w is None
            )
            raise ValueError(
                f"cannot read the channel count of the {missing.replace('_width', '')} model (no embed_dim, "
                f"num_features or config.hidden_size); pass {missing}= so that projector='auto' can build its "
                "projectors now, or projector=None when the widths are equal"
            )
        if s_widths == t_widths:
            return None
        if projector is None:
            raise ValueError(
                f"student widths {s_widths} differ from teacher widths {t_widths}; use projector='auto' (trainable "
                "1x1 convs, student -> teacher width) or pass your own projector modules"
            )
        # Created where the student lives, in its dtype, so that the usual loop needs no extra .to().
        reference = next((p for p in self._student.parameters() if p.is_floating_point()), None)
        factory = {} if reference is None else {"device": reference.device, "dtype": reference.dtype}
        return nn.ModuleList(
            nn.Identity() if s == t else nn.Conv2d(s, t, kernel_size=1, **factory)
            for s, t in zip(s_widths, t_widths, strict=True)
        )

    @property
    def teacher(self) -> nn.Module:
        """The frozen teacher (not a submodule)."""
        return self._teacher

    @property
    def student(self) -> nn.Module:
        """The student encoder (not a submodule: its parameters belong to your model)."""
        return self._student

    @property
    def layers(self) -> tuple[int, ...]:
        return self._student_tap.layers

    @property
    def teacher_layers(self) -> tuple[int, ...]:
        return self._teacher_tap.layers

    @property
    def student_tap(self) -> FeatureTap:
        return self._student_tap

    @property
    def teacher_tap(self) -> FeatureTap:
        return self._teacher_tap

    def _apply(self, fn: Callable, recurse: bool = True) -> HierarchicalSupervision:
        # .to()/.cuda()/.half() reach the teacher although it is not registered; teacher_dtype, when given, stays.
        super()._apply(fn, recurse)
        self._teacher._apply(fn)
        if self.teacher_dtype is not None:
            self._teacher.to(self.teacher_dtype)
        return self

    def _statistics(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``teacher_statistics`` as (1, 3, 1, 1) tensors on ``device`` in ``dtype`` (made once, then cached)."""
        key = (device, dtype)
        found = self._statistics_cache.get(key)
        if found is None:
            assert self.teacher_statistics is not None
            mean, std = (torch.tensor(v, dtype=dtype, device=device).view(1, 3, 1, 1) for v in self.teacher_statistics)
            found = self._statistics_cache[key] = (mean, std)
        return found

    def train(self, mode: bool = True) -> HierarchicalSupervision:
        super().train(mode)
        self._teacher.eval()
        return self

    def clear(self) -> None:
        """Drop the student maps captured since the last call (e.g. after a grad-enabled pass without a loss)."""
        self._student_tap.clear()

    # ---------------------------------------------------------------------------------------------------------------
    def forward(
        self,
        rgb: Tensor,
        *,
        confidence: Tensor | None = None,
        student_maps: Sequence[Any] | None = None,
        student_size: int | tuple[int, int] | None = None,
    ) -> SupervisionOutput:
        """Alignment loss of the student forwards since the last call (or of ``student_maps``) against the teacher
        on ``rgb``.

        Args:
            rgb: the RGB images, as declared at construction (``rgb_input``, ``max_value``).
            confidence: per-sample confidence in [0, 1] to use instead of the luminance confidence of ``rgb``.
            student_maps: the explicit path: the student's outputs of ``hs.layers``, one per layer in that order,
                extracted by you (timm ``forward_intermediates``, HF ``output_hidden_states[i + 1]``, dinov3
                ``get_intermediate_layers``): maps ``(B, C, H, W)`` or tokens ``(B, P + H*W, C)`` / ``(B, H*W, C)``.
                The same projectors, resizing and loss as the hook path.
            student_size: the ``(H, W)`` of the student's input image, for the grid of tokens in ``student_maps``
                (default: the size of ``rgb``).

        Raises:
            RuntimeError: no student forward with grad enabled since the last call (or the hooks were removed).
            ValueError: ``rgb`` does not match the captured batch or the declared range, or a map shape or width
                does not match what the wrapper was built for.
        """
        if self.removed:
            raise RuntimeError("HierarchicalSupervision was removed (hs.remove()); create a new one to train again")
        explicit, pending = student_maps is not None, self._student_tap.pending
        student_maps = self._student_maps(student_maps, student_size, rgb)
        batch = student_maps[0].shape[0]
        if not isinstance(rgb, Tensor) or rgb.ndim != 4:
            shape = tuple(rgb.shape) if isinstance(rgb, Tensor) else type(rgb).__name__
            raise ValueError(f"rgb must be a (B, C, H, W) tensor, got {shape}")
        if rgb.shape[0] != batch:
            if explicit:
                raise ValueError(f"rgb has batch {rgb.shape[0]} but the student_maps passed have batch {batch}")
            raise ValueError(
                f"rgb has batch {rgb.shape[0]} but the student forwards captured since the last hs(...) call have "
                f"{batch} samples in total ({pending} forward(s)); pass the RGB images of exactly those forwards, "
                "concatenated in the same order (e.g. torch.cat([rgb_left, rgb_right])), and call hs(rgb) after "
                "every training forward (run extra passes under torch.no_grad(), or call hs.clear())"
            )
        if self._range_checks_left > 0:
            self._check_range(rgb, confidence)
        self._check_widths("student", student_maps)

        self._teacher.eval()
        teacher_rgb = self.teacher_input(rgb)
        with torch.no_grad(), self._teacher_tap.capturing():
            self._teacher(teacher_rgb)
        teacher_maps = self._teacher_tap.pop()
        self._check_widths("teacher", teacher_maps)

        pairs_s, pairs_t = [], []
        for index, (s, t) in enumerate(zip(student_maps, teacher_maps, strict=True)):
            if self.projectors is not None:
                s = self.projectors[index](s)
            if s.shape[1] != t.shape[1]:
                raise ValueError(
                    f"layer {index} (student block {self.layers[index]}, teacher block {self.teacher_layers[index]}): "
                    f"student maps have {s.shape[1]} channels and teacher maps {t.shape[1]}; use projector='auto' "
                    "with student_width/teacher_width, or your own projectors"
                )
            if not t.dtype.is_floating_point or t.element_size() < 4:  # a bf16/fp16 teacher: float32 from here on
                t = t.float()
            if s.shape[-2:] != t.shape[-2:]:
                with torch.no_grad():
                    shrink = t.shape[-2] > s.shape[-2] or t.shape[-1] > s.shape[-1]
                    t = F.interpolate(
                        t, size=tuple(s.shape[-2:]), mode="bilinear", align_corners=False, antialias=shrink
                    )
            pairs_s.append(s)
            pairs_t.append(t)

        if self.loss_options["verification"] is None:
            confidence = None
        elif confidence is None:
            confidence = self.confidence_fn(self.unnormalized(rgb))
        # A given confidence's range was checked on the first calls; hierarchical_loss detaches and clamps it.
        return hierarchical_loss(pairs_s, pairs_t, confidence=confidence, **self.loss_options)

    # ---------------------------------------------------------------------------------------------------------------
    def teacher_input(self, rgb: Tensor) -> Tensor:
        """What the teacher receives for ``rgb``: ``(rgb / max_value - mean) / std`` with ``teacher_normalization``
        (``rgb_input="raw"``), or ``rgb`` itself (``rgb_input="normalized"`` or no normalization), in the teacher's
        dtype (``teacher_dtype``).

        Example:
            >>> import timm
            >>> vit = lambda: timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=1, embed_dim=16,
            ...                                 num_heads=1)
            >>> hs = HierarchicalSupervision(vit(), vit())
            >>> hs.teacher_input(torch.full((1, 3, 2, 2), 255.0))[0, :, 0, 0]  # white: (1 - mean) / std
            tensor([2.2489, 2.4286, 2.6400])
            >>> hs.remove()
        """
        x = rgb
        target = self.teacher_dtype or next(
            (p.dtype for p in self._teacher.parameters() if p.is_floating_point()), None
        )
        if self.rgb_input == "raw" and self.teacher_statistics is not None:
            if rgb.ndim != 4 or rgb.shape[1] != 3:
                raise ValueError(
                    f"rgb must be (B, 3, H, W) for the teacher's normalization (3 channel statistics), got "
                    f"{tuple(rgb.shape)}; pass teacher_normalization=None for other inputs"
                )
            # float32 arithmetic (float64 for a float64 image or teacher), then the teacher's dtype
            dtype = torch.float64 if torch.float64 in (rgb.dtype, target) else torch.float32
            mean, std = self._statistics(rgb.device, dtype)
            x = (rgb.to(dtype) / self.max_value - mean) / std
        if target is not None and x.dtype != target:
            x = x.to(target)
        elif not x.is_floating_point():
            x = x.float()
        return x

    def unnormalized(self, rgb: Tensor) -> Tensor:
        """The image the confidence is computed on: ``rgb`` itself (``rgb_input="raw"``, in ``[0, max_value]``) or,
        for ``rgb_input="normalized"``, ``rgb * std + mean`` (in [0, 1])."""
        if rgb.shape[1] != 3:
            raise ValueError(
                f"rgb has {rgb.shape[1]} channels; the luminance confidence needs 3 (R, G, B). Pass confidence= "
                "or verification=None"
            )
        if self.rgb_input == "raw":
            return rgb.detach()
        raw = rgb.detach()
        raw = raw.double() if raw.dtype == torch.float64 else raw.float()
        mean, std = self._statistics(raw.device, raw.dtype)
        return raw * std + mean

    def _student_maps(self, student_maps: Sequence[Any] | None, student_size: Any, rgb: Any) -> list[Tensor]:
        """The student's maps: from ``student_maps`` (explicit path) or the hooks' captures (released here)."""
        pending = self._student_tap.pending
        if student_maps is not None:
            if pending:
                self._student_tap.clear()
                raise ValueError(
                    f"hs(rgb, student_maps=...) got maps while the student hooks also captured {pending} forward(s) "
                    "since the last call; build the wrapper with capture=False for the explicit path (or leave out "
                    "student_maps= to use the captures)"
                )
            if student_size is None and isinstance(rgb, Tensor) and rgb.ndim == 4:
                student_size = tuple(rgb.shape[-2:])
            try:
                return self._student_tap.maps_from(student_maps, image_size=student_size)
            except (ValueError, TypeError) as error:
                raise type(error)(f"student_maps: {error}") from None
        if not self.capture:
            raise RuntimeError(
                "this HierarchicalSupervision was built with capture=False (no student hooks): pass the student's "
                "maps, hs(rgb, student_maps=[...]), one per entry of hs.layers"
            )
        try:
            return self._student_tap.pop()
        except RuntimeError as error:
            if pending == 0:
                hint = ""
                if _compiled_before():
                    hint = (
                        ". torch.compile has compiled code in this process: a model compiled and run before this "
                        "wrapper was created keeps its compiled graph, which has no hooks (torch does not guard "
                        "module hooks). Create the wrapper before the first call of the compiled model, or call "
                        "torch.compiler.reset() once after creating it, or pass the maps: hs(rgb, student_maps=...)"
                    )
                raise RuntimeError(
                    "no student forward was captured since the last hs(...) call: run the student (your model) on "
                    "the thermal batch with grad enabled before hs(rgb); forwards under torch.no_grad() or "
                    f"inference_mode are not captured{hint}"
                ) from error
            raise

    def _check_widths(self, role: str, maps: Sequence[Tensor]) -> None:
        """The channels of each layer against the widths the projectors were built for (a shape check, no data)."""
        expected = self._expected_widths[role]
        if expected is None:
            return
        found = [int(m.shape[1]) for m in maps]
        if found == list(expected):
            return
        index = next(i for i, (f, e) in enumerate(zip(found, expected, strict=True)) if f != e)
        sources = self._expected_widths["sources"][role]
        source = sources if isinstance(sources, str) else (sources[index] or "?")
        blocks = self.layers if role == "student" else self.teacher_layers
        options = f"{role}_options" if role == "student" else "teacher_options"
        raise ValueError(
            f"layer {index} ({role} block {blocks[index]}) outputs {found[index]} channels, but the wrapper was built "
            f"for {expected[index]} (read from {source}); the {role}'s layers output widths {tuple(found)}: pass "
            f"{role}_width={tuple(found)} (or the right {options}={{'blocks': ...}})"
        )

    def _check_range(self, rgb: Tensor, confidence: Tensor | None) -> None:
        """Compare the first batches with the declared input (``rgb_input``, ``max_value``, the statistics): a batch
        clearly in range settles it (never checked again); values no resize overshoot explains are an error; only
        ``_RANGE_CHECK_CALLS`` near-black batches in a row count as a wrong declaration. No batch mid-training is
        ever judged."""
        if not _has_data(rgb):
            return
        if confidence is not None and isinstance(confidence, Tensor) and confidence.is_floating_point():
            low_c, high_c = (float(v) for v in torch.stack(torch.aminmax(confidence.detach().float())).tolist())
            if low_c < -1e-6 or high_c > 1 + 1e-6:
                raise ValueError(
                    f"confidence must lie in [0, 1] (luminance_confidence's range), got values in [{low_c:.4g}, "
                    f"{high_c:.4g}] on the first call; outside it the weighted loss can go negative"
                )
        if self.rgb_input == "raw" and not rgb.is_floating_point():
            # Integer images: the dtype says the range, the values need not be looked at.
            if self.max_value < 2 or (rgb.dtype == torch.uint8 and self.max_value > 255):
                raise ValueError(
                    f"rgb is {rgb.dtype}, but max_value={self.max_value:g}: pass the white level of the data "
                    "(max_value=255 for uint8 images)"
                )
            self._range_checks_left = 0
            return
        if self.rgb_input == "raw":
            low, high = (float(v) for v in torch.stack(torch.aminmax(rgb.detach().float())).tolist())
            top = self.max_value
            declared = f"rgb_input='raw' declares raw intensities in [0, {top:g}] (max_value={top:g})"
            if low < -_OUT_OF_RANGE * top:
                raise ValueError(
                    f"the rgb batch has values down to {low:.4g}, but {declared}: it looks mean/std normalized "
                    "already. Pass the raw image (the wrapper normalizes it for the teacher), or declare the "
                    "normalization: rgb_input='normalized', teacher_normalization='imagenet' (or its (mean, std))"
                )
            if high > (1 + _OUT_OF_RANGE) * top:
                raise ValueError(
                    f"the rgb batch has values up to {high:.4g}, but {declared}: pass the white level of the data "
                    "as max_value (255 for 8-bit images, 65535 for 16-bit ones, 1.0 for images in [0, 1])"
                )
            if high > _NEAR_BLACK * top:
                self._range_checks_left = 0  # in range: settled
                return
            unit_hint = (
                "images in [0, 1] (pass max_value=1.0)"
                if low >= -_OUT_OF_RANGE
                else "images normalized already (pass rgb_input='normalized' with their teacher_normalization)"
            )
        else:
            unit = self.unnormalized(rgb)
            low, high = (float(v) for v in torch.stack(torch.aminmax(unit)).tolist())
            if low < -_OUT_OF_RANGE or high > 1 + _OUT_OF_RANGE:
                raise ValueError(
                    "rgb_input='normalized' declares rgb normalized with teacher_normalization="
                    f"{self.teacher_normalization!r}, but undone with those statistics the rgb batch spans "
                    f"[{low:.4g}, {high:.4g}] instead of [0, 1]: pass the raw image with rgb_input='raw' and its "
                    "max_value, or the statistics it was normalized with"
                )
            if bool((rgb.detach() < 0).any()):
                self._range_checks_left = 0  # darker than the mean somewhere, as normalized images are: settled
                return
            unit_hint = "raw images in [0, 1], not normalized (pass rgb_input='raw', max_value=1.0)"
        self._near_black_seen.append((low, high))
        self._range_checks_left -= 1
        if self._range_checks_left == 0:
            seen = ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in self._near_black_seen)
            what = (
                f"under {_NEAR_BLACK:.0%} of max_value={self.max_value:g}"
                if self.rgb_input == "raw"
                else "without a value below 0 (a normalized image is negative wherever it is darker than the mean)"
            )
            raise ValueError(
                f"the first {_RANGE_CHECK_CALLS} rgb batches all lie {what} (ranges {seen}): these look like "
                f"{unit_hint}. As declared, the teacher would see wrong inputs and the confidence would be wrong"
            )

    # ---------------------------------------------------------------------------------------------------------------
    @property
    def removed(self) -> bool:
        """Whether :meth:`remove` was called (no hook left on student or teacher)."""
        return self._teacher_tap.removed

    def remove(self) -> None:
        """Take every hook off student and teacher; the student is exactly as it was before the wrapper."""
        for name in ("_student_tap", "_teacher_tap"):
            tap = self.__dict__.get(name)
            if tap is not None:
                tap.remove()

    def __enter__(self) -> HierarchicalSupervision:
        return self

    # Pickling / deepcopy: the taps (hooks + captures) are dropped and made anew on the restored student/teacher.
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_statistics_cache"] = {}  # device tensors: made again where the copy runs
        removed = self._teacher_tap.removed
        state["_student_tap"] = state["_teacher_tap"] = None
        state["_attached"] = not removed
        return state

    def __setstate__(self, state: dict) -> None:
        attached = state.pop("_attached", True)
        super().__setstate__(state)
        student_kwargs, teacher_kwargs = self._tap_kwargs
        student_tap = FeatureTap(self._student, **student_kwargs)
        teacher_tap = FeatureTap(self._teacher, **teacher_kwargs)
        student_tap.role = _STUDENT_ROLE
        self.__dict__["_student_tap"], self.__dict__["_teacher_tap"] = student_tap, teacher_tap
        if not self.capture:
            student_tap.remove()
        if not attached:
            self.remove()
        else:
            weakref.finalize(self, _release, student_tap, teacher_tap).atexit = False

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def extra_repr(self) -> str:
        options = ", ".join(f"{k}={v!r}" for k, v in self.loss_options.items())
        return (
            f"teacher={type(self._teacher).__name__}, student={type(self._student).__name__}, "
            f"layers={list(self.layers)}, teacher_layers={list(self.teacher_layers)}, {options}, "
            f"rgb_input={self.rgb_input!r}, max_value={self.max_value}, "
            f"teacher_normalization={self.teacher_normalization!r}"
        )
