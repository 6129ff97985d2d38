"""Write a synthetic dataset in exactly the MS^2 layout (see :mod:`rgbhs.synthetic.writer`)::

python examples/synthetic_ms2.py OUT_DIR --thermal-size 128 320 --rgb-size 192 612 --frames-per-seq 10
"""

from __future__ import annotations

import sys

from rgbhs.synthetic.writer import main

if __name__ == "__main__":
    sys.exit(main())
