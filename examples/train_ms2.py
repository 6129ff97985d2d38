"""Train and evaluate RGB-HS (and its MSCRF baselines) on MS^2: one command for mono and stereo, train and eval.

::

    python examples/train_ms2.py --synthetic                  # RGB-HS (Mono) on a synthetic MS^2 tree, CPU, minutes
    python examples/train_ms2.py --config examples/configs/t1_rgbhs_mono.yaml --data-root /data/MS2 \\
        --weights dinov3_vitb16.pth --teacher-weights dinov3_vitb16.pth

The application lives in the package ``examples/rgbhs`` (this script's folder is on ``sys.path``): ``rgbhs.run``
composes it; ``examples/README.md`` lists every script and ``docs/ms2.md`` the protocol and every flag.
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    # GNU OpenMP threads spin for a long time before they sleep: on 2 cores with one other busy process a training
    # step of the synthetic run took 4-80x longer (measured). A short spin keeps the quiet-machine speed within
    # ~5-10 % and the contended one within ~2x. Set before torch loads libgomp; an explicit setting wins.
    os.environ.setdefault("GOMP_SPINCOUNT", "1000")

from rgbhs.entry import run_script  # noqa: E402
from rgbhs.run import main  # noqa: E402

if __name__ == "__main__":
    run_script(main, "train_ms2.py", (ValueError, OSError, FloatingPointError))
