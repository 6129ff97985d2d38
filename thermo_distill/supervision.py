"""HierarchicalSupervision: the RGB-HS alignment loss (paper Sec. 3.2-3.4) for any two ViT encoders.

It fits into a training loop that already exists::

    hs = HierarchicalSupervision(teacher=rgb_vit, student=model.encoder)
    pred = model(thermal)          # the normal forward; hooks capture the student's patch maps
    out = hs(rgb)                  # teacher forward under no_grad + alignment against the captured maps
    (depth_loss(pred, gt) + out.loss).backward()

Design (and why):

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
import warnings
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .features import FeatureTap, _find_blocks, live_taps, unwrap_model
from .functional import SupervisionOutput, _check_loss_options, hierarchical_loss
from .verification import LuminanceConfidence

__all__ = ["HierarchicalSupervision", "SupervisionOutput", "spaced_layers"]

_TAP_OPTIONS = ("blocks", "prefix_tokens", "patch_size", "max_pending", "layout")
_STUDENT_ROLE = "HierarchicalSupervision student"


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


def _channel_stats(value: Any, name: str) -> Tensor | None:
    if value is None:
        return None
    stats = torch.as_tensor(value, dtype=torch.float32).flatten()
    if stats.numel() != 3 or not torch.isfinite(stats).all():
        raise ValueError(f"{name} must be 3 finite numbers (R, G, B), got {value!r}")
    return stats.view(1, 3, 1, 1)


class HierarchicalSupervision(nn.Module):
    r"""The RGB-HS alignment loss between a frozen RGB teacher ViT and a thermal student ViT, from hooks.

    ``hs(rgb)`` returns :func:`~thermo_distill.functional.hierarchical_loss` (paper Eq. 2-12) between the patch maps
    captured from the student's forward(s) since the last call and the teacher's maps on ``rgb``:

    .. math::
        \frac{1}{N L} \sum_{n} \sum_{l} w_n \big[\lambda_{map} L_{corr} + \lambda_{cos} L_{cos}
        + \lambda_{kl} L_{KL}\big]^{(n, l)}

    - layers: ``layers`` (default every student block: the paper's L is the number of encoder layers);
      ``teacher_layers`` default to the same indices when the depths are equal, else to :func:`spaced_layers`.
    - widths: when student and teacher widths differ, ``projector="auto"`` creates one trainable 1x1 conv per
      layer (student -> teacher width) here, so that ``hs.parameters()`` can be handed to the optimizer.
    - grids: teacher maps are resized (bilinear, antialiased) to the student grid when the grids differ (other
      patch size or input size).
    - verification: the confidence is ``LuminanceConfidence`` of ``rgb`` (after undoing ``teacher_input_mean/std``)
      unless ``confidence=`` is passed; ``verification`` chooses how it is applied (see ``hierarchical_loss``).
    - several student forwards before one ``hs(rgb)`` (stereo: left then right) are concatenated along the batch in
      order; ``rgb`` must hold the matching RGB images in the same order.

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
        teacher_input_mean, teacher_input_std: the per-channel normalization applied to ``rgb`` for the teacher;
            undone before the confidence. In the units of the raw image: torchvision-style statistics
            ``(0.485, 0.456, 0.406)`` mean an image in [0, 1], so pass ``max_value=1.0`` with them.
        max_value: white level of the raw RGB image (255 for 8-bit, 1.0 for [0, 1]).
        contrast_norm: ``contrast_norm`` of :class:`~thermo_distill.verification.LuminanceConfidence`.
        student_width, teacher_width: channel counts (an int, or one per layer) when they cannot be read from the
            models (``embed_dim``, ``num_features``, ``config.hidden_size``).
        student_options, teacher_options: ``blocks``/``prefix_tokens``/``patch_size``/``max_pending``/``layout``
            options of the :class:`~thermo_distill.features.FeatureTap` of each model.

    Shape:
        - rgb: :math:`(B, 3, H_{rgb}, W_{rgb})` as the teacher takes it, ``B`` = the student forwards' total batch.
        - confidence: :math:`(B,)`.

    Example:
        >>> import timm
        >>> kw = dict(pretrained=False, depth=2, num_heads=2)
        >>> teacher = timm.create_model("vit_small_patch16_dinov3", embed_dim=64, **kw)
        >>> student = timm.create_model("vit_small_patch16_dinov3", embed_dim=32, **kw)
        >>> hs = HierarchicalSupervision(teacher, student)  # widths differ: two 1x1 projectors
        >>> _ = student(torch.rand(2, 3, 32, 64))           # the thermal forward (your model's encoder)
        >>> out = hs(torch.rand(2, 3, 32, 64) * 255)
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
            taps[name] = options

        # Private attributes outside nn.Module's registries: not in state_dict(), parameters(), children().
        object.__setattr__(self, "_teacher", teacher_module)
        object.__setattr__(self, "_student", student_module)
        teacher_module.requires_grad_(False)
        teacher_module.eval()

        def prefixed(role: str, make: Callable[[], Any]) -> Any:
            try:
                return make()
            except (ValueError, TypeError) as error:
                raise type(error)(f"{role}: {error}") from None

        student_tap = prefixed(
            "student",
            lambda: FeatureTap(student_module, layers, norm=token_norm, grad_only=True, **taps["student"]),
        )
        try:
            if teacher_layers is None:
                blocks = prefixed("teacher", lambda: _find_blocks(teacher_module, taps["teacher"].get("blocks"))[0])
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
            self.confidence_fn = LuminanceConfidence(max_value=max_value, contrast_norm=contrast_norm)
            mean = _channel_stats(teacher_input_mean, "teacher_input_mean")
            std = _channel_stats(teacher_input_std, "teacher_input_std")
            if std is not None and not (std > 0).all():
                raise ValueError(f"teacher_input_std must be positive, got {teacher_input_std!r}")
        except BaseException:
            self.remove()
            raise
        if (mean is not None and bool((mean <= 1).all()) or std is not None and bool((std <= 1).all())) and (
            max_value > 1
        ):
            warnings.warn(
                f"teacher_input_mean/std look like statistics of images in [0, 1], but max_value={max_value}: the "
                "undone image would be scored as nearly black (confidence ~0). Pass max_value=1.0 if the raw "
                "images are in [0, 1]",
                stacklevel=2,
            )
        # Non-persistent buffers: they follow .to() but stay out of checkpoints.
        self.register_buffer("teacher_input_mean", mean, persistent=False)
        self.register_buffer("teacher_input_std", std, persistent=False)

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
        # .to()/.cuda()/.half() reach the teacher although it is not registered.
        super()._apply(fn, recurse)
        self._teacher._apply(fn)
        return self

    def train(self, mode: bool = True) -> HierarchicalSupervision:
        super().train(mode)
        self._teacher.eval()
        return self

    def clear(self) -> None:
        """Drop the student maps captured since the last call (e.g. after a grad-enabled pass without a loss)."""
        self._student_tap.clear()

    # ---------------------------------------------------------------------------------------------------------------
    def forward(self, rgb: Tensor, *, confidence: Tensor | None = None) -> SupervisionOutput:
        """Alignment loss of the student forwards since the last call against the teacher on ``rgb``.

        Raises:
            RuntimeError: no student forward with grad enabled since the last call (or the hooks were removed).
            ValueError: ``rgb`` does not match the captured batch, or a map shape does not match.
        """
        if self._student_tap.removed:
            raise RuntimeError("HierarchicalSupervision was removed (hs.remove()); create a new one to train again")
        pending = self._student_tap.pending
        try:
            student_maps = self._student_tap.pop()
        except RuntimeError as error:
            if pending == 0:
                raise RuntimeError(
                    "no student forward was captured since the last hs(...) call: run the student (your model) on "
                    "the thermal batch with grad enabled before hs(rgb); forwards under torch.no_grad() or "
                    "inference_mode are not captured"
                ) from error
            raise
        batch = student_maps[0].shape[0]
        if not isinstance(rgb, Tensor) or rgb.ndim != 4:
            shape = tuple(rgb.shape) if isinstance(rgb, Tensor) else type(rgb).__name__
            raise ValueError(f"rgb must be a (B, C, H, W) tensor, got {shape}")
        if rgb.shape[0] != batch:
            raise ValueError(
                f"rgb has batch {rgb.shape[0]} but the student forwards captured since the last hs(...) call have "
                f"{batch} samples in total ({pending} forward(s)); pass the RGB images of exactly those forwards, "
                "concatenated in the same order (e.g. torch.cat([rgb_left, rgb_right])), and call hs(rgb) after "
                "every training forward (run extra passes under torch.no_grad(), or call hs.clear())"
            )

        self._teacher.eval()
        with torch.no_grad(), self._teacher_tap.capturing():
            self._teacher(rgb)
        teacher_maps = self._teacher_tap.pop()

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
            if s.shape[-2:] != t.shape[-2:]:
                with torch.no_grad():
                    shrink = t.shape[-2] > s.shape[-2] or t.shape[-1] > s.shape[-1]
                    t = F.interpolate(
                        t, size=tuple(s.shape[-2:]), mode="bilinear", align_corners=False, antialias=shrink
                    )
            pairs_s.append(s)
            pairs_t.append(t)

        if confidence is None and self.loss_options["verification"] is not None:
            confidence = self.confidence_fn(self._raw_rgb(rgb))
        return hierarchical_loss(pairs_s, pairs_t, confidence=confidence, **self.loss_options)

    def _raw_rgb(self, rgb: Tensor) -> Tensor:
        if rgb.shape[1] != 3:
            raise ValueError(
                f"rgb has {rgb.shape[1]} channels; the luminance confidence needs 3 (R, G, B). Pass confidence= "
                "or verification=None"
            )
        mean, std = self.teacher_input_mean, self.teacher_input_std
        if mean is None and std is None:
            return rgb.detach()
        raw = rgb.detach().float()
        if std is not None:
            raw = raw * std.to(raw.device)
        if mean is not None:
            raw = raw + mean.to(raw.device)
        # A black pixel normalized and restored may come back as -1e-8: clip rounding, keep real errors visible.
        tolerance = 1e-4 * self.confidence_fn.max_value
        return torch.where(raw > -tolerance, raw.clamp_min(0.0), raw)

    # ---------------------------------------------------------------------------------------------------------------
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
        removed = self._student_tap.removed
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
            f"layers={list(self.layers)}, teacher_layers={list(self.teacher_layers)}, {options}"
        )
