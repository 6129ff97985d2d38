"""thermo_distill: hierarchical supervision of thermal depth networks by frozen RGB foundation models (RGB-HS)."""

from __future__ import annotations

from . import functional, metrics
from .features import EncoderLayout, FeatureTap
from .functional import SupervisionOutput
from .losses import CorrelationLoss, PooledCosineLoss, TemperatureKLLoss
from .supervision import IMAGENET_MEAN, IMAGENET_STD, HierarchicalSupervision
from .verification import LuminanceConfidence

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "functional",
    "metrics",
    "CorrelationLoss",
    "PooledCosineLoss",
    "TemperatureKLLoss",
    "LuminanceConfidence",
    "FeatureTap",
    "EncoderLayout",
    "HierarchicalSupervision",
    "SupervisionOutput",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]
