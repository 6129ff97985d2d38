"""Pretrain the synthetic RGB "foundation" teacher of the ``--synthetic`` runs (see :mod:`rgbhs.synthetic.teacher`)::

python examples/pretrain_teacher.py --output runs/teacher/teacher.pt
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    os.environ.setdefault("GOMP_SPINCOUNT", "1000")  # see train_ms2.py: long OpenMP spins stall a shared machine

from rgbhs.entry import run_script  # noqa: E402
from rgbhs.synthetic.teacher import main  # noqa: E402

if __name__ == "__main__":
    run_script(main, "pretrain_teacher.py", (ValueError,))
