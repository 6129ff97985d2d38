"""Export a trained thermal model (``student.pt`` of ``train_ms2.py``) to ONNX and ``torch.export``, with a parity
check against eager PyTorch::

    python examples/export.py --checkpoint runs/synthetic_mono/student.pt --format onnx

The command is :mod:`rgbhs.export_cli`; the export itself :mod:`rgbhs.export`, the parity check :mod:`rgbhs.onnx_check`.
"""

from __future__ import annotations

from rgbhs.entry import run_script
from rgbhs.export_cli import main

if __name__ == "__main__":
    run_script(main, "export.py", (ValueError, FileNotFoundError))
