"""Depth from a trained thermal model (``student.pt`` of ``train_ms2.py``) on your own raw thermal images.

::

    python examples/predict.py --checkpoint runs/synthetic_mono/student.pt --input my_frames/ --output out/

Everything is in :mod:`rgbhs.predict` (the command) and :mod:`rgbhs.predict_io` (reading and writing the files).
"""

from __future__ import annotations

from rgbhs.entry import run_script
from rgbhs.predict import main

if __name__ == "__main__":
    run_script(main, "predict.py", (ValueError, FileNotFoundError))
