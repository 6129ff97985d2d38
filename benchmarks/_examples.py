"""Makes the reference application (the ``rgbhs`` package in ``examples/``) importable from a benchmark script.

The one ``sys.path`` edit of ``benchmarks/``: a script run as ``python benchmarks/x.py`` has ``benchmarks/`` on its
path, not ``examples/``. Import it before ``rgbhs``: ``import _examples  # noqa: F401``.
"""

from __future__ import annotations

import sys
from pathlib import Path

EXAMPLES = str(Path(__file__).resolve().parent.parent / "examples")
if EXAMPLES not in sys.path:
    sys.path.insert(0, EXAMPLES)
