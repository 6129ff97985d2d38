"""The capture state machine of one :class:`~thermo_distill.features.FeatureTap`: what its hooks saw since the
last ``pop()``, one record a forward, and the checks that refuse a record whose maps would be wrong."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ._runtime import in_backward, is_compiling

__all__ = ["Capture"]


def _image_sizes(args: tuple, kwargs: dict) -> list[tuple[int, int]]:
    """Spatial sizes of the (B, C, H, W) image(s) in a call: the first 4-D tensor, or a list of them."""
    for value in (*args, *kwargs.values()):
        if isinstance(value, Tensor) and value.ndim == 4:
            return [(int(value.shape[-2]), int(value.shape[-1]))]
        if isinstance(value, (list, tuple)) and value and all(isinstance(v, Tensor) and v.ndim == 4 for v in value):
            return [(int(v.shape[-2]), int(v.shape[-1])) for v in value]
    return []


def _tensors_of(output: Any) -> list[Tensor]:
    if isinstance(output, Tensor):
        return [output]
    if isinstance(output, (list, tuple)):
        return [t for t in output if isinstance(t, Tensor)]
    return []


class Capture:
    """What one tap's hooks captured since the last :meth:`FeatureTap.pop`: a record a forward (the image sizes, each
    hooked block's output by reference and its tensors' versions, blocks run twice), started when the image enters
    the patch embedding. Knows nothing of maps: the tap converts the records that :meth:`check` passes."""

    def __init__(
        self,
        model_name: str,
        layers: tuple[int, ...],
        max_pending: int,
        grad_only: bool,
        enabled: bool,
        at_capture: Callable[[Any], Any] | None = None,
    ):
        # at_capture: what must be computed from a block's output while the forward runs (the final norm, whose
        # FSDP2-sharded parameters are whole only then), kept beside the output as record["computed"]
        self.model_name, self.layers, self.max_pending = model_name, layers, max_pending
        self.at_capture = at_capture
        self.grad_only, self.enabled = grad_only, enabled
        self.records: list[dict] = []
        self.current: dict | None = None
        self.orphans = 0
        self.dropped = 0

    def clear(self) -> None:
        self.records, self.current, self.orphans, self.dropped = [], None, 0, 0

    def active(self) -> bool:
        if not self.enabled or (self.grad_only and not torch.is_grad_enabled()):
            return False
        return not in_backward()

    def on_input(self, args: tuple, kwargs: dict) -> None:
        if in_backward():  # activation-checkpoint recomputation: not a forward of its own
            return
        if not self.active():
            # A forward we must not capture (e.g. under no_grad): its blocks must not land in an older record.
            self.current = None
            return
        sizes = _image_sizes(args, kwargs)
        current = self.current
        if current is not None and not current["outputs"]:
            # The embedding runs once per crop before any block (dinov3 multi-crop lists): same forward.
            current["sizes"].extend(sizes)
            return
        current = {"sizes": list(sizes), "outputs": {}, "versions": {}, "repeated": [], "computed": {}}
        if len(self.records) >= self.max_pending:
            self.records.pop(0)
            self.dropped += 1
            if self.dropped == 1:
                warnings.warn(
                    f"FeatureTap on {self.model_name}: more than max_pending={self.max_pending} forwards "
                    "captured without pop(); dropping the oldest. Call hs(rgb) after every training forward, run "
                    "other passes under torch.no_grad(), or call hs.clear() / tap.clear()",
                    stacklevel=4,
                )
        self.records.append(current)
        self.current = current

    def abort(self) -> None:
        """The forward being captured raised: forget its record, so the next step starts clean."""
        current = self.current
        if current is not None:
            self.records = [r for r in self.records if r is not current]
            self.current = None

    def on_exit(self, output: Any) -> None:
        # torch calls always_call hooks with None when forward raised. In the backward pass (a recomputation of
        # non-reentrant activation checkpointing) None only means the recomputation stopped early, as it does once
        # it has what backward needs: the forward's capture must survive it.
        if output is None and not is_compiling() and not in_backward():
            self.abort()

    def on_block(self, position: int, output: Any) -> None:
        if in_backward():  # recomputation (see on_exit): neither a new capture nor an aborted forward
            return
        if output is None and not is_compiling():
            self.abort()
            return
        current = self.current
        if current is None or not self.active():
            if current is None and self.active():
                self.orphans += 1  # explained by pop() if nothing else was captured
            return
        if position in current["outputs"]:
            current["repeated"].append(position)
            return
        current["outputs"][position] = output
        if not is_compiling():
            current["versions"][position] = [t._version for t in _tensors_of(output)]
        if self.at_capture is not None:
            current["computed"][position] = self.at_capture(output)

    def check(self, number: int, record: dict) -> None:
        """Refuse a record whose maps would be wrong: a block run twice, a block missing, an output changed in place."""
        outputs = record["outputs"]
        where = f"forward #{number + 1} since the last pop()"
        if record["repeated"]:
            raise RuntimeError(
                f"{where} ran block(s) {sorted(set(record['repeated']))} more than once; FeatureTap expects each "
                "block to run once per forward (call the model once per input instead of reusing blocks)"
            )
        missing = sorted(set(self.layers) - set(outputs))
        if missing:
            raise RuntimeError(
                f"{where} did not capture block(s) {missing} of {self.model_name} (captured "
                f"{sorted(outputs)}): the forward stopped early, raised, or ran those blocks without grad. "
                "Reentrant activation checkpointing (use_reentrant=True) runs blocks under no_grad; use "
                "use_reentrant=False, or capture fewer layers"
            )
        for position, versions in record["versions"].items():
            now = [t._version for t in _tensors_of(outputs[position])]
            if now != versions:
                raise RuntimeError(
                    f"the output of block {position} was modified in place after FeatureTap captured it ({where}); "
                    "the captured map would be wrong. Avoid in-place ops on block outputs (e.g. x += ...)"
                )
