"""How far one ``--synthetic`` comparison can be trusted: the seed spread of *RGB-HS - no teacher* measured for the
main job's configuration, and the plain sentence the main job prints beside its own difference.

One run of ``train_ms2.py --synthetic`` trains RGB-HS and the same network without the teacher and prints their
difference; that difference moves from seed to seed (another seed draws another synthetic tree, another decoder
initialization and other batches) by about as much as the teacher changes it. The spreads below were measured by
``benchmarks/label_scarce_study.py`` (docs/alignment_study.md) for exactly this configuration, per labelled
fraction: the paired difference F - B (same seed) of the Avg test AbsRel, one value per seed.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

# labelled fraction -> the measured paired differences (RGB-HS - no teacher, Avg test AbsRel) by seed.
MEASURED_SPREAD: dict[float, dict[str, Any]] = {
    # F - B at fraction 1 of benchmarks/label_scarce_study.py: the main job's own configuration, seeds 0-2.
    1.0: {
        "per_seed": [+0.002332, -0.001017, +0.000618],
        "seeds": [0, 1, 2],
        "source": "docs/alignment_study.md, benchmarks/label_scarce_study.py",
    },
}

# Flags that do not change what a --synthetic run trains (paths, logging, loader workers) or that the spread covers
# (the seed: a spread over seeds is what a new seed falls into).
_NOT_TRAINING = frozenset(
    {
        "config", "data_root", "data_cache", "teacher_cache", "rebuild_teacher", "no_comparison", "output_dir",
        "workers", "preprocess", "log_every", "num_vis", "seed", "resume", "checkpoint", "eval_only", "profile",
        "no_onnx", "overwrite", "explicit", "from_config", "weights", "teacher_weights", "labelled_fraction",
    }
)  # fmt: skip


def configuration_differences(args: argparse.Namespace, reference: argparse.Namespace) -> list[str]:
    """The training flags on which ``args`` differs from ``reference`` (the resolved flags of ``--synthetic``), plus
    ``--weights`` / ``--teacher-weights`` when given (the main job uses its cached synthetic teacher for both).

    Example:
        >>> a, b = argparse.Namespace(lr=1e-3, seed=3, explicit=[]), argparse.Namespace(lr=5e-4, seed=0, explicit=[])
        >>> configuration_differences(a, b)
        ['--lr']
    """
    keys = sorted((set(vars(args)) | set(vars(reference))) - _NOT_TRAINING)
    differ = [k for k in keys if _plain(getattr(args, k, None)) != _plain(getattr(reference, k, None))]
    differ += [k for k in ("weights", "teacher_weights") if k in getattr(args, "explicit", ())]
    return [f"--{k.replace('_', '-')}" for k in differ]


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def spread_sentence(
    difference: float,
    measured: Mapping[str, Any] | None,
    *,
    differences: Sequence[str] = (),
    setting: str = "",
) -> str:
    """The lines printed under the comparison: this run's Avg AbsRel difference beside the measured seed spread of
    the same difference, and whether it is within it (``|difference| <= 2 std``: a single seed's difference falls
    there about 95 % of the time when the teacher changes nothing on average).

    ``measured``: ``{"per_seed": [...], "seeds": [...], "source": str}`` or None (no spread measured for this
    setting). ``differences``: the flags by which this run differs from the measured configuration.

    Example:
        >>> m = {"per_seed": [-0.004, -0.006, -0.002], "seeds": [0, 1, 2], "source": "docs/x.md"}
        >>> print(spread_sentence(-0.002, m).splitlines()[-1][:59])
        This difference is within the seed spread (|-0.0020| <= 2 x
    """
    head = f"Avg AbsRel difference of this run (RGB-HS - no teacher{setting}): {difference:+.4f}."
    if measured is None or differences:
        why = f"it differs in {', '.join(differences)}" if differences else "none was measured for it"
        return (
            f"{head}\nNo seed spread is known for this configuration ({why}): the difference of one run is not a "
            "measurement of the teacher's effect (docs/alignment_study.md measured it over seeds)."
        )
    values = [float(v) for v in measured["per_seed"]]
    mean, std = statistics.fmean(values), statistics.stdev(values)
    seeds = ", ".join(f"{s}: {v:+.4f}" for s, v in zip(measured["seeds"], values, strict=True))
    consistent = abs(mean) > std and len({v > 0 for v in values}) == 1
    effect = (
        f"the teacher {'helped' if mean < 0 else 'hurt'} on every seed"
        if consistent
        else "the teacher's effect was not distinguishable from zero"
    )
    lines = [
        head,
        f"The same difference measured over {len(values)} seeds of exactly this configuration ({measured['source']}):",
        f"  mean {mean:+.4f}, std {std:.4f} (seed {seeds}): {effect}.",
    ]
    bound = 2 * std
    if abs(difference) <= bound:
        lines.append(
            f"This difference is within the seed spread (|{difference:+.4f}| <= 2 x {std:.4f} = {bound:.4f}): one run "
            "cannot tell whether the teacher helps."
        )
    else:
        verdict = "larger than seed noise" if consistent else "unusual for this configuration; try another --seed"
        lines.append(
            f"This difference is outside the seed spread (|{difference:+.4f}| > 2 x {std:.4f} = {bound:.4f}): "
            f"{verdict}."
        )
    return "\n".join(lines)
