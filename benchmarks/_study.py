"""What the seed studies of ``benchmarks/`` share (``proxy_study``, ``alignment_control``, ``label_scarce_study``):
their resumable results file, the ``--conditions`` flag, and the rule by which a paired difference over seeds
counts.

Example:
    >>> sign_rule([-0.004, -0.006, -0.002], " **better**", " **worse**")
    ' **better**'
    >>> sign_rule([-0.004, +0.001, -0.002], " **better**", " **worse**")
    ''
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


def save_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` to ``path`` through a temporary file, so that a study killed mid-write keeps its last runs."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def load_results(path: Path, protocol: Mapping[str, Any], **empty: Any) -> dict[str, Any]:
    """The results in ``path``, or a new record ``{"protocol": ..., **empty}``; a file written under another
    protocol is refused (a study resumes only the protocol it started)."""
    data = json.loads(path.read_text()) if path.is_file() else {"protocol": dict(protocol), **empty}
    if data["protocol"] != dict(protocol):
        raise ValueError(f"{path} holds another protocol ({data['protocol']}); give another --out or delete it")
    return data


def parse_conditions(text: str, known: Iterable[str]) -> list[str]:
    """``--conditions a,b``: the names, each one of ``known``."""
    known = list(known)
    chosen = [c.strip() for c in text.split(",") if c.strip()]
    unknown = [c for c in chosen if c not in known]
    if unknown:
        raise ValueError(f"--conditions: unknown {unknown}; expected names from {known}")
    return chosen


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (NaN for one value)."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else float("nan"))


def sign_rule(diffs: Sequence[float], negative: str, positive: str) -> str:
    """The studies' rule for a paired difference over seeds: it counts when ``|mean| > std`` and every seed has
    the sign of the mean; then ``negative`` (mean below 0) or ``positive``, else ``""`` (also for one seed)."""
    if len(diffs) < 2:
        return ""
    m, sd = mean_std(diffs)
    signs = {math.copysign(1, d) for d in diffs if d != 0}
    if abs(m) > sd and signs == {math.copysign(1, m)}:
        return negative if m < 0 else positive
    return ""
