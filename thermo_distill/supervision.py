"""HierarchicalSupervision: the RGB-HS alignment loss (paper Sec. 3.2-3.4) for any two ViT encoders.

It fits into a training loop that already exists::

    hs = HierarchicalSupervision(teacher=rgb_vit, student=model.encoder)
    pred = model(thermal)          # the normal forward; hooks capture the student's patch maps
    out = hs(rgb)                  # rgb: raw 0..255; teacher forward under no_grad + alignment against the maps
    (depth_loss(pred, gt) + out.loss).backward()

The wrapper only orchestrates; each job is a component of its own, where its rules are written down:

- the teacher's input as declared (``_teacher_input.TeacherInput``): the teacher input cannot silently be wrong:
  ``hs(rgb)`` takes the RGB image in a declared range (``max_value``, 255 by default) and builds the teacher's input
  itself with declared statistics (``teacher_normalization``, ImageNet's by default: what DINOv3's LVD-1689M models
  were trained with), so the default path is right for real weights. A batch normalized beforehand (a data loader
  that does it in its workers) is declared with ``rgb_input="normalized"``. The confidence always comes from the
  unnormalized image;
- the first-batches check of that declaration (``_range_check.RangeCheck``): once a batch has settled the
  declaration no batch stops the run, and no alignment step trains on an unsettled one: the declared range is
  compared with the first batches only (until one of them settles it, at most a few calls), never with one batch
  mid-training; a batch that fits both the declaration and a common mistake (a dark frame or [0, 1] images) has its
  alignment terms withheld (loss 0, a warning); afterwards nothing is inspected, values outside the range (resize
  overshoot) are clipped for the confidence and a dark batch gets a low confidence;
- the frozen teacher (``_teacher.FrozenTeacher``): ``requires_grad_(False)``, eval mode before every forward,
  ``torch.no_grad()`` (not ``inference_mode``, whose tensors the loss could not save for backward), its dtype, the
  image sizes its patch embedding takes (said before it runs). It is kept out of ``state_dict()`` and
  ``parameters()`` (checkpoints hold the student's training state, the teacher comes from its own weights file) but
  follows ``.to()``/``.cuda()``/``.half()``; ``remove()`` gives back what freezing changed;
- the capture of both encoders (``_taps.PairTaps``, on :class:`~thermo_distill.features.FeatureTap`): student hooks
  capture only forwards with grad enabled, never during the backward pass (activation-checkpoint recomputation), and
  teacher hooks only inside ``hs(...)``, so validation passes, visualizations and extra teacher runs never disturb
  the next loss; captures are released by every ``hs(...)`` call, successful or not. One live wrapper per student:
  a second one on the same student is refused while the first is attached (both would capture every forward). A
  wrapper that is garbage-collected without :meth:`~HierarchicalSupervision.remove` takes its hooks off. Pickling
  and copying (``torch.save``, ``pickle``, ``copy.deepcopy``, Lightning ``ddp_spawn``) drop the taps and re-attach
  new ones to the copied student and teacher; a copy of the *student alone* (an EMA) carries only inert hooks (see
  :mod:`thermo_distill.features`), never ones writing into this wrapper;
- what each encoder looks like (:class:`~thermo_distill.EncoderLayout`, ``_discovery``) and the conversion of block
  outputs to maps (``_conversion``);
- the layer pairs, their widths and the projectors (``_pairing.LayerPairing``): the student is *not* a submodule
  (its parameters belong to the user's model and optimizer); only the projectors (when widths differ) are
  parameters of this module;
- the loss itself: :func:`~thermo_distill.functional.hierarchical_loss`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import check_loss_options
from ._pairing import LayerPairing, spaced_layers
from ._range_check import RangeCheck
from ._taps import PairTaps
from ._teacher import FrozenTeacher
from ._teacher_input import IMAGENET_MEAN, IMAGENET_STD, TeacherInput
from .features import unwrap_model
from .functional import SupervisionOutput, hierarchical_loss
from .verification import LuminanceConfidence

__all__ = ["HierarchicalSupervision", "SupervisionOutput", "spaced_layers", "IMAGENET_MEAN", "IMAGENET_STD"]


def _check_rgb(rgb: Any, batch: int, explicit: bool, pending: int) -> None:
    """``rgb`` is a batch of images with the student maps' batch size (the message says how to get there)."""
    if not isinstance(rgb, Tensor) or rgb.ndim != 4:
        shape = tuple(rgb.shape) if isinstance(rgb, Tensor) else type(rgb).__name__
        raise ValueError(f"rgb must be a (B, C, H, W) tensor, got {shape}")
    if rgb.shape[0] == batch:
        return
    if explicit:
        raise ValueError(f"rgb has batch {rgb.shape[0]} but the student_maps passed have batch {batch}")
    raise ValueError(
        f"rgb has batch {rgb.shape[0]} but the student forwards captured since the last hs(...) call have "
        f"{batch} samples in total ({pending} forward(s)); pass the RGB images of exactly those forwards, "
        "concatenated in the same order (e.g. torch.cat([rgb_left, rgb_right])), and call hs(rgb) after "
        "every training forward (run extra passes under torch.no_grad(), or call hs.clear())"
    )


def _withheld(out: SupervisionOutput) -> SupervisionOutput:
    """``out`` with its alignment terms withheld: every term times 0, so the loss is 0 but keeps its graph (a
    backward reaches the same parameters, as DDP needs) and a NaN still shows; the confidence is kept."""
    zero = {name: getattr(out, name) * 0 for name in ("loss", "map_loss", "cos_loss", "kl_loss", "per_layer")}
    return dataclasses.replace(out, **zero)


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
      build with ``capture=False`` for students the hooks cannot reach (fullgraph compile, exported models).
      ``teacher_maps=`` likewise takes teacher maps you computed (the teacher is not run then).
    - processes: a DDP or FSDP2 (``fully_shard``) student works on the hook path as on the explicit one, and so does
      an FSDP2-sharded teacher (per block + root, ``reshard_after_forward=True``; ``token_norm`` included: the norm
      is applied inside the forward). Under a process group the first-batches range check and
      ``contrast_norm="batch"`` are taken over the global batch (every rank the same decision), so ``hs(...)`` is a
      collective then: every rank calls it, as every rank runs the training step.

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
        contrast_norm: ``contrast_norm`` of :class:`~thermo_distill.verification.LuminanceConfidence`
            (``"batch"``: over the global batch under a process group).
        student_width, teacher_width: channel counts (an int, or one per layer) when they cannot be read from the
            models, or are read wrongly (the error at the first call says which to pass).
        student_options, teacher_options: ``blocks``/``prefix_tokens``/``patch_size``/``max_pending``/``layout``/
            ``strides``/``encoder_layout`` options of the :class:`~thermo_distill.features.FeatureTap` of each model
            (what discovery found: :attr:`student_layout`, :attr:`teacher_layout`, :meth:`describe`).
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
        verification = check_loss_options(verification, corr_mode, temperature, lambda_map, lambda_cos, lambda_kl)
        self.loss_options = dict(
            lambda_map=lambda_map,
            lambda_cos=lambda_cos,
            lambda_kl=lambda_kl,
            temperature=temperature,
            corr_mode=corr_mode,
            normalize=normalize,
            verification=verification,
        )
        if not isinstance(capture, bool):
            raise ValueError(f"capture must be True or False, got {capture!r}")
        self.capture = capture
        declared = TeacherInput.from_arguments(
            teacher_normalization, rgb_input, teacher_input_mean, teacher_input_std, max_value
        )
        teacher_module, student_module = unwrap_model(teacher), unwrap_model(student)
        student_params = {id(p) for p in student_module.parameters()}
        if teacher_module is student_module or any(id(p) in student_params for p in teacher_module.parameters()):
            raise ValueError(
                "teacher and student share parameters; the teacher is frozen, so give the student its own copy "
                "(e.g. copy.deepcopy(teacher))"
            )
        taps = PairTaps(
            student_module, teacher_module, layers=layers, teacher_layers=teacher_layers, token_norm=token_norm,
            student_options=student_options, teacher_options=teacher_options, capture=capture,
        )  # fmt: skip
        try:
            frozen = FrozenTeacher(teacher_module, teacher_dtype)
            pairing = LayerPairing(taps.student_tap, taps.teacher_tap, student_width, teacher_width)
            reference = next((p for p in student_module.parameters() if p.is_floating_point()), None)
            self.projectors = pairing.projectors(projector, reference)
            self.confidence_fn = LuminanceConfidence(max_value=declared.confidence_white, contrast_norm=contrast_norm)
        except BaseException:
            taps.remove()
            raise
        # The components, outside nn.Module's registries: not in state_dict(), parameters(), children().
        self.__dict__.update(
            _input=declared, _range=RangeCheck(declared), _frozen=frozen,
            _taps=taps, _pairing=pairing,
        )  # fmt: skip

    # ---------------------------------------------------------------------------------------------------------------
    # What the components hold, under the names of the public contract.
    teacher = property(lambda self: self._frozen.module, doc="The frozen teacher (not a submodule).")
    student = property(
        lambda self: self._taps.student,
        doc="The student encoder (not a submodule: its parameters belong to your model).",
    )
    teacher_dtype = property(lambda self: self._frozen.dtype, doc="The teacher's own dtype, or None.")
    rgb_input = property(lambda self: self._input.rgb_input, doc="``'raw'`` or ``'normalized'``.")
    max_value = property(lambda self: self._input.max_value, doc="The white level of the raw RGB image.")
    teacher_normalization = property(lambda self: self._input.normalization, doc="As given (a name or (mean, std)).")
    teacher_statistics = property(
        lambda self: self._input.statistics,
        doc="(mean, std) of images in [0, 1] the teacher's input is normalized with.",
    )
    layers = property(lambda self: self._pairing.layers, doc="The student block of each layer.")
    teacher_layers = property(lambda self: self._pairing.teacher_layers, doc="The teacher block of each layer.")
    student_tap = property(lambda self: self._taps.student_tap, doc="The student's FeatureTap.")
    teacher_tap = property(lambda self: self._taps.teacher_tap, doc="The teacher's FeatureTap.")
    student_layout = property(
        lambda self: self._taps.student_tap.encoder_layout, doc="What the student looks like (EncoderLayout)."
    )
    teacher_layout = property(
        lambda self: self._taps.teacher_tap.encoder_layout, doc="What the teacher looks like (EncoderLayout)."
    )

    @property
    def removed(self) -> bool:
        """Whether :meth:`remove` was called (no hook left on student or teacher)."""
        return self._taps.removed

    def describe(self) -> str:
        """Two lines: what discovery found (or what was declared) of the student and of the teacher, and the pairs.

        Example:
            >>> import timm
            >>> vit = lambda: timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=1, embed_dim=16,
            ...                                 num_heads=1)
            >>> hs = HierarchicalSupervision(vit(), vit())
            >>> print(hs.describe())  # doctest: +ELLIPSIS
            student: timm encoder: 1 blocks at 'blocks', widths 16 (feature_info), 5 prefix tokens, patch 16x16, ...
            teacher: timm encoder: 1 blocks at 'blocks', ..., layers [0] -> [0]
            >>> hs.remove()
        """
        pairs = f"layers {list(self.layers)} -> {list(self.teacher_layers)}"
        return f"student: {self.student_layout}\nteacher: {self.teacher_layout}, {pairs}"

    def _apply(self, fn: Callable, recurse: bool = True) -> HierarchicalSupervision:
        # .to()/.cuda()/.half() reach the teacher although it is not registered; teacher_dtype, when given, stays.
        super()._apply(fn, recurse)
        self._frozen.apply(fn)
        return self

    def train(self, mode: bool = True) -> HierarchicalSupervision:
        super().train(mode)
        if not self._frozen.released:  # after remove() the teacher is the user's again
            self._frozen.module.eval()
        return self

    def clear(self) -> None:
        """Drop the student maps captured since the last call (e.g. after a grad-enabled pass without a loss)."""
        self._taps.student_tap.clear()

    # ---------------------------------------------------------------------------------------------------------------
    def forward(
        self,
        rgb: Tensor,
        *,
        confidence: Tensor | None = None,
        student_maps: Sequence[Any] | None = None,
        student_size: int | tuple[int, int] | None = None,
        maps_layout: str | None = None,
        teacher_maps: Sequence[Any] | None = None,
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
                (default: the size of ``rgb``; pass it when the thermal and RGB images differ in size).
            maps_layout: ``"NCHW"`` (default) or ``"NHWC"``: the layout of the 4-D maps in ``student_maps`` (and
                ``teacher_maps``), that of where they came from (timm ``forward_intermediates`` returns NCHW, also
                for timm Swin whose blocks are NHWC; HF Hiera's ``reshaped_hidden_states`` are NHWC), never taken
                from the encoder's blocks.
            teacher_maps: the teacher's outputs of ``hs.teacher_layers``, computed by you (its own intermediates, a
                broadcast from the ranks that hold a sharded teacher, a cache of features of fixed views): one per
                layer in that order, maps ``(B, C, H, W)`` (or in ``maps_layout``) or tokens on the grid of
                ``rgb``'s size, converted and checked as ``student_maps`` are (count, grid, widths, batch; a
                floating dtype). The teacher is not run then; ``rgb`` still gives the confidence (and is checked as
                declared). They are detached: the teacher is frozen. With ``token_norm=True``, tokens given here get
                the teacher's final norm.

        Raises:
            RuntimeError: no student forward with grad enabled since the last call (or the hooks were removed).
            ValueError: ``rgb`` does not match the captured batch or the declared range, or a map shape or width
                or dtype (of ``student_maps``/``teacher_maps``) does not match what the wrapper was built for, or
                the teacher's patch embedding refuses its size.

        Warns:
            UserWarning: on the first calls, a batch that does not settle the declared input (a dark raw batch, a
            grey normalized one): its alignment terms are withheld (every term 0, still differentiable).
        """
        if self.removed:
            raise RuntimeError("HierarchicalSupervision was removed (hs.remove()); create a new one to train again")
        explicit, pending = student_maps is not None, self._taps.pending
        student = self._taps.student_maps(student_maps, student_size, rgb, maps_layout)
        _check_rgb(rgb, student[0].shape[0], explicit, pending)
        # False: the declaration is unsettled and this call depends on it (see _range_check)
        inert = self._input.statistics is None or self._input.rgb_input == "normalized"
        inert = inert and (confidence is not None or self.loss_options["verification"] is None)
        trains = self._range.observe(rgb, confidence, inert=inert)
        self._pairing.check_widths("student", student)
        if teacher_maps is None:
            self._frozen.check_size(tuple(rgb.shape[-2:]))  # before the teacher runs: the sizes it takes, and how
            teacher = self._taps.teacher_maps(lambda: self._frozen.run(self.teacher_input(rgb)))
        else:
            teacher = self._taps.given_teacher_maps(teacher_maps, rgb, student[0].shape[0], maps_layout)
        self._pairing.check_widths("teacher", teacher)
        pairs_s, pairs_t = self._pairing.pair(student, teacher, self.projectors)
        if self.loss_options["verification"] is None:
            confidence = None
        elif confidence is None:
            confidence = self.confidence_fn(self._input.unnormalized(rgb))
        # A given confidence's range was checked on the first calls; hierarchical_loss detaches and clamps it.
        out = hierarchical_loss(pairs_s, pairs_t, confidence=confidence, **self.loss_options)
        return out if trains else _withheld(out)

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
        return self._input.for_teacher(rgb, self._frozen.input_dtype())

    def unnormalized(self, rgb: Tensor) -> Tensor:
        """The image the confidence is computed on: ``rgb`` itself (``rgb_input="raw"``, in ``[0, max_value]``) or,
        for ``rgb_input="normalized"``, ``rgb * std + mean`` (in [0, 1])."""
        return self._input.unnormalized(rgb)

    # ---------------------------------------------------------------------------------------------------------------
    def remove(self) -> None:
        """Take every hook off student and teacher; the student is exactly as it was before the wrapper, and the
        teacher is given back as it was given: each parameter's ``requires_grad``, each module's train/eval mode
        and, when ``teacher_dtype`` cast it, its dtype (a warning says when that cast rounded its weights). Moves by
        ``hs.to(...)`` stay."""
        taps = self.__dict__.get("_taps")
        if taps is not None:
            taps.remove()
        frozen = self.__dict__.get("_frozen")
        if frozen is not None:
            frozen.release()

    def __enter__(self) -> HierarchicalSupervision:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def __setstate__(self, state: dict) -> None:
        if "_tap_kwargs" in state:  # pickled by thermo_distill before the split into components (fc1e028)
            from ._pickled import components_of_fc1e028_state

            state = components_of_fc1e028_state(state)
        super().__setstate__(state)

    def extra_repr(self) -> str:
        options = ", ".join(f"{k}={v!r}" for k, v in self.loss_options.items())
        return (
            f"teacher={type(self.teacher).__name__}, student={type(self.student).__name__}, "
            f"layers={list(self.layers)}, teacher_layers={list(self.teacher_layers)}, {options}, "
            f"rgb_input={self.rgb_input!r}, max_value={self.max_value}, "
            f"teacher_normalization={self.teacher_normalization!r}"
        )
