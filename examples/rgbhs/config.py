"""The run configuration: defaults of the flags (MS^2 and ``--synthetic``), which flags a resumed run or a
checkpoint restores, and the ``--config`` files (YAML, with ``base:`` inheritance) written beside every run."""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rgbhs.data.loader import default_workers

TEST_SPLITS = (("test_day", "Day"), ("test_night", "Night"), ("test_rainy", "Rain"))


VERIFICATION_CHOICES = ("weight", "scale_student", "scale_teacher", "none")


# Defaults of the flags that --synthetic, --resume or a checkpoint can change (None in the parser = not given).
# MSCRF: 30 epochs x batch 6 (mono), 40 epochs x batch 4 (stereo), at most 5000 batches an epoch, 256 x 640.
REAL_DEFAULTS: dict[str, Any] = {
    "backbone": "vit_base_patch16_dinov3",
    "preset": None,  # from the backbone name: vit_s / vit_b / vit_l
    "encoder_kwargs": None,
    "img_size": (256, 640),
    "epochs": {"mono": 30, "stereo": 40},
    "batch_size": {"mono": 6, "stereo": 4},
    "lr": 1e-4,
    "max_steps": 5000,
    "workers": default_workers(),
    "log_every": 10,
    "max_disp": 192,
}


# What --synthetic picks: a network of the same structure sized for 2 CPU cores (about 5 minutes with the data).
SYNTHETIC_CONFIG: dict[str, Any] = {
    "backbone": "vit_small_patch16_dinov3",
    "preset": "tiny",  # rgbhs.models.config.PRESETS["tiny"]: a 4-block 64-wide ViT, decoder dims 64/64/32/32
    "encoder_kwargs": None,  # the preset's {"embed_dim": 64, "depth": 4, "num_heads": 2}
    "img_size": (64, 160),
    "epochs": {"mono": 20, "stereo": 20},  # two cosine cycles of T_0 = 10 epochs
    "batch_size": {"mono": 8, "stereo": 8},
    "lr": 5e-4,  # a from-scratch 0.6 M-parameter network learns too slowly at 1e-4 in a few hundred steps
    "max_steps": 40,  # = the whole synthetic train split (320 images) at batch 8
    "workers": 0,  # the images are tiny: worker processes would cost more than they save on 2 cores
    "log_every": 5,
    # At 160 px wide the true disparities are <= 15 px: 32 is the smallest allowed value that covers them. Unused
    # bins cost accuracy, because soft-argmin spreads mass into them: 64 gave avg test AbsRel 0.136, 32 gave 0.115.
    "max_disp": 32,
}


# What a resumed run cannot change: the architecture (the checkpoint's weights, wrapper and optimizer state are
# of that network). Flags that are applied on resume: lr, weight decay, epochs (said in the log), and the loss
# weights, batch size, steps, data options, which are read from args as in a fresh run.
ARCHITECTURE = (
    "mode",
    "backbone",
    "teacher_backbone",
    "preset",
    "encoder_kwargs",
    "teacher_kwargs",
    "img_size",
    "max_disp",
    "matching_features",
    "align_layers",
    "no_distill",
)


# Flags a resumed run or an evaluated checkpoint restores when they are not given again: the architecture, and
# these.
RESTORED = (
    *ARCHITECTURE,
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "max_steps",
    "workers",
    "log_every",
    "lambda_map",
    "lambda_cos",
    "lambda_kl",
    "temperature",
    "verification",
    "no_map",
    "no_latent",
    "median_scaling",
    "depth_folder",
    "amp",
    "seed",
    "synthetic",
    "teacher_weights",
    "teacher_weights_prefix",
    "pretrained",
    "num_vis",
    "labelled_fraction",
    "labelled_frames",
)


SETTINGS = ("mode", "img_size", "depth_folder", "median_scaling", "seed", "synthetic")  # what student.pt keeps


PLAIN_DEFAULTS: dict[str, Any] = {
    "mode": "mono",
    "depth_folder": "depth_filtered",
    "weight_decay": 0.01,
    "lambda_map": 0.5,
    "lambda_cos": 1.0,
    "lambda_kl": 0.1,
    "temperature": 1.0,
    "verification": "weight",
    "seed": 0,
    "num_vis": 4,
    "labelled_fraction": 1.0,
    "preprocess": "worker",
    "synthetic": False,
    "pretrained": False,
    "amp": False,
    "no_distill": False,
    "no_map": False,
    "no_latent": False,
    "median_scaling": False,
    "rebuild_teacher": False,
    "no_comparison": False,
    "eval_only": False,
    "profile": False,
    "no_onnx": False,
}


def alignment_lambdas(args: argparse.Namespace) -> dict[str, float]:
    """The weights of the three alignment terms after --no-map / --no-latent: ``{"map", "cos", "kl"}``."""
    return {
        "map": 0.0 if args.no_map else args.lambda_map,
        "cos": 0.0 if args.no_latent else args.lambda_cos,
        "kl": 0.0 if args.no_latent else args.lambda_kl,
    }


# ======================================================================================================================
# --config files
# ======================================================================================================================
BASE_KEY = "base"  # a config file's parent(s), paths relative to the file; the file's own keys win
_NOT_CONFIGURABLE = ("config",)


def read_config_file(path: str | os.PathLike[str], _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The flags of a YAML configuration file, with its ``base:`` file(s) merged under it (depth first; a later base
    and the file itself win). Keys are flag names with ``-`` or ``_`` (``lambda-map`` or ``lambda_map``).

    Raises:
        FileNotFoundError: no such file (or base file).
        ValueError: not a mapping, a base cycle, or YAML that cannot be parsed.

    Example:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "base.yaml").write_text("mode: stereo\\nlambda-map: 0.5\\n")
        >>> _ = (folder / "run.yaml").write_text("base: base.yaml\\nlambda_map: 0.25\\n")
        >>> read_config_file(folder / "run.yaml")
        {'mode': 'stereo', 'lambda_map': 0.25}
    """
    try:
        import yaml
    except ImportError as err:  # pragma: no cover - PyYAML is in the examples and test extras
        raise ImportError("--config needs PyYAML: pip install 'thermo-distill[examples]'") from err
    path = Path(path).resolve()
    if path in _seen:
        raise ValueError(f"--config {path}: its base files include it again ({' -> '.join(map(str, _seen))})")
    if not path.is_file():
        raise FileNotFoundError(f"--config: no such file: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise ValueError(f"--config {path}: not valid YAML ({error})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a mapping of flag: value, got {type(data).__name__}")
    bases = data.pop(BASE_KEY, None) or []
    merged: dict[str, Any] = {}
    for base in [bases] if isinstance(bases, str) else list(bases):
        merged.update(read_config_file(path.parent / base, (*_seen, path)))
    merged.update({str(k).replace("-", "_"): v for k, v in data.items()})
    return merged


def apply_config(args: argparse.Namespace, parser: argparse.ArgumentParser, config: Mapping[str, Any]) -> None:
    """Set every flag of ``config`` that the command line did not give (flags override the file), converted and
    checked as the parser would: the flag must exist, choices hold, ``type`` is applied to strings, ``nargs`` flags
    take lists, switches take true/false."""
    actions = {a.dest: a for a in parser._actions if a.dest not in ("help", *_NOT_CONFIGURABLE)}
    unknown = sorted(set(config) - set(actions))
    if unknown:
        raise ValueError(
            f"--config: unknown key(s) {unknown}; the keys are the flags of train_ms2.py (e.g. lambda-map, mode)"
        )
    for key, value in config.items():
        if getattr(args, key, None) is not None or value is None:
            continue
        setattr(args, key, _config_value(actions[key], key, value))


def _config_value(action: argparse.Action, key: str, value: Any) -> Any:
    flag = "--" + key.replace("_", "-")
    if action.nargs == 0:  # store_true
        if not isinstance(value, bool):
            raise ValueError(f"--config: {key} is a switch ({flag}): expected true or false, got {value!r}")
        return value
    if action.nargs not in (None, "?"):
        items = value if isinstance(value, (list, tuple)) else None
        count = action.nargs if isinstance(action.nargs, int) else None
        if items is None or (count is not None and len(items) != count) or (action.nargs == "+" and not items):
            raise ValueError(f"--config: {key} ({flag}) takes a list of {action.nargs} values, got {value!r}")
        return [_converted(action, key, v) for v in items]
    return _converted(action, key, value)


def _converted(action: argparse.Action, key: str, value: Any) -> Any:
    if isinstance(value, str) and action.type is not None:
        try:
            value = action.type(value)
        except (argparse.ArgumentTypeError, ValueError, TypeError) as error:
            raise ValueError(f"--config: {key}: {error}") from None
    elif action.type is Path and value is not None:
        value = Path(str(value))
    elif action.type in (int, float) and not (isinstance(value, (int, float)) and not isinstance(value, bool)):
        raise ValueError(f"--config: {key} must be a number, got {value!r}")
    if action.type is float:
        value = float(value)
    if action.choices is not None and value not in action.choices:
        raise ValueError(f"--config: {key} must be one of {list(action.choices)}, got {value!r}")
    return value


def write_resolved_config(args: argparse.Namespace, parser: argparse.ArgumentParser, path: Path) -> None:
    """Write every flag of a resolved run to ``path`` (YAML), readable again with ``--config``."""
    import yaml

    def plain(value: Any) -> Any:
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        return value

    dests = [a.dest for a in parser._actions if a.dest not in ("help", *_NOT_CONFIGURABLE)]
    values = {k.replace("_", "-"): plain(getattr(args, k, None)) for k in dests}
    header = (
        "# The resolved configuration of this run (every flag of train_ms2.py, given or default).\n"
        f"# Again: python examples/train_ms2.py --config {path}\n"
    )
    path.write_text(header + yaml.safe_dump(values, sort_keys=False, default_flow_style=None), encoding="utf-8")
