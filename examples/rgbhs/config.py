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
    "amp",  # "bf16" / "fp16" / "off"; older checkpoints hold True / False (see restored_amp)
    "teacher_dtype",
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
    "teacher_dtype": "float32",
    "shard_teacher": False,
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


# ======================================================================================================================
# Mixed precision: --amp and --teacher-dtype
# ======================================================================================================================
AMP_CHOICES = ("auto", "bf16", "fp16", "off")  # "auto" is what `--amp` alone means
TEACHER_DTYPE_CHOICES = ("float32", "bfloat16", "float16")


def amp_choice(text: str) -> str:
    """argparse type of --amp: one of :data:`AMP_CHOICES` (a type, not ``choices=``, so that a --config file's
    ``amp: true`` / ``amp: false``, written by runs before --amp took a value, still reads)."""
    if text not in AMP_CHOICES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(AMP_CHOICES)}, got {text!r}")
    return text


def resolve_amp(value: str | bool | None, device_type: str, *, bf16_supported: bool) -> str:
    """The autocast of a run, ``"bf16"``, ``"fp16"`` (with a GradScaler) or ``"off"``, from the --amp value.

    - not given (None): ``"bf16"`` on a CUDA device with bfloat16, else ``"off"``. Off on the CPU: a CPU run gives
      the numbers it gave before --amp took a value, and bf16 on a CPU without native bf16 units is emulated
      (docs/benchmarks.md measured it slower than float32 on this project's CPU);
    - ``"auto"`` (``--amp`` alone) or True (``amp: true`` in a --config file): mixed precision on, in the device's
      best format: ``"bf16"`` where it has bfloat16 (the CPU, CUDA from Ampere on), else ``"fp16"``;
    - False: ``"off"``; ``"bf16"`` / ``"fp16"`` / ``"off"``: themselves.

    Raises:
        ValueError: any other value.

    Example:
        >>> resolve_amp(None, "cuda", bf16_supported=True), resolve_amp(None, "cpu", bf16_supported=True)
        ('bf16', 'off')
        >>> resolve_amp("auto", "cuda", bf16_supported=False), resolve_amp(False, "cuda", bf16_supported=True)
        ('fp16', 'off')
    """
    if value is None:
        return "bf16" if device_type == "cuda" and bf16_supported else "off"
    if value is True or value == "auto":
        return "bf16" if bf16_supported else "fp16"
    if value is False:
        return "off"
    if isinstance(value, str) and value in AMP_CHOICES:
        return value
    raise ValueError(f"--amp must be one of {', '.join(AMP_CHOICES)}, got {value!r}")


def restored_amp(value: str | bool, device_type: str) -> str:
    """The --amp of a checkpoint's saved flags. Checkpoints written before --amp took a value hold True / False:
    True meant fp16 + GradScaler on CUDA and bf16 on the CPU, and a resumed run keeps that (its scaler state
    included); strings are returned as they are."""
    if value is True:
        return "fp16" if device_type == "cuda" else "bf16"
    if value is False:
        return "off"
    return value


def device_supports_bf16(device_type: str) -> bool:
    """bfloat16 autocast and tensors: every CPU (emulated where it has no bf16 units), CUDA from Ampere on."""
    import torch

    return device_type == "cpu" or (device_type == "cuda" and torch.cuda.is_bf16_supported())


def amp_dtype(amp: str) -> Any:
    """The autocast dtype of a resolved --amp (``torch.bfloat16``, ``torch.float16``), None for ``"off"``."""
    import torch

    return {"bf16": torch.bfloat16, "fp16": torch.float16, "off": None}[amp]


def teacher_dtype(name: str) -> Any:
    """The teacher's dtype of --teacher-dtype (``"float32"`` -> ``torch.float32``, ...)."""
    import torch

    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]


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
_NOT_CONFIGURABLE = ("config", "overwrite")  # --overwrite: typed for one run, never read from a file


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
    given = data.pop(BASE_KEY, None)
    bases = [given] if isinstance(given, str) and given else given or []
    if not isinstance(bases, list) or not all(isinstance(b, str) and b for b in bases):
        raise ValueError(
            f"--config {path}: {BASE_KEY} must be a file name or a list of file names (relative to this file, e.g. "
            f"'{BASE_KEY}: paper.yaml'), got {given!r}"
        )
    merged: dict[str, Any] = {}
    for base in bases:
        merged.update(read_config_file(path.parent / base, (*_seen, path)))
    merged.update({str(k).replace("-", "_"): v for k, v in data.items()})
    return merged


def apply_config(args: argparse.Namespace, parser: argparse.ArgumentParser, config: Mapping[str, Any]) -> None:
    """Set every flag of ``config`` that the command line did not give (flags override the file), converted and
    checked as the parser would: the flag must exist, choices hold, ``type`` is applied to strings, ``nargs`` flags
    take lists, switches take true/false."""
    actions: dict[str, argparse.Action] = {}
    for action in parser._actions:  # a switch and its opposite share a dest: the first, the switch, is the key's
        if action.dest not in ("help", *_NOT_CONFIGURABLE):
            actions.setdefault(action.dest, action)
    if "overwrite" in config:
        raise ValueError(
            "--config: overwrite is not read from a file (a file reused for another run would replace runs by "
            "itself): pass --overwrite on the command line"
        )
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
    """One value of ``key`` as the command line would give it. A number or a string goes through the flag's own
    ``type`` as its text, so that the file gets the command line's checks (``epochs: 2.5`` is refused as
    ``--epochs 2.5`` is, never truncated or passed on as a float); a float's text reads back as the same float."""
    flag = "--" + key.replace("_", "-")
    numeric = action.type in (int, float)
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        if numeric:  # a bool is an int to Python, not a number of a flag
            kind = "an integer" if action.type is int else "a number"
            raise ValueError(f"--config: {key} ({flag}) takes {kind}, got {value!r}")
    elif action.type is not None:
        try:
            value = action.type(value if isinstance(value, str) else str(value))
        except (argparse.ArgumentTypeError, ValueError, TypeError) as error:
            message = str(error)
            if action.type is int:
                message = f"takes an integer, as {flag} on the command line does, got {value!r}"
            elif action.type is float:
                message = f"takes a number, got {value!r}"
            raise ValueError(f"--config: {key}: {message}") from None
    if action.choices is not None and value not in action.choices:
        raise ValueError(f"--config: {key} must be one of {list(action.choices)}, got {value!r}")
    return value


# Not recorded in a resolved config.yaml: where the run lives (the file's own folder) is no property of what it
# trains, and a run made again from the file (its header says how) would otherwise write into, and replace, the run
# it was read from. A hand-written config may still name an output-dir.
_NOT_RECORDED = ("output_dir",)
# What a training run writes into --output-dir that another run must not replace without --overwrite.
RUN_FILES = ("student.pt", "metrics.json", "best.pt", "last.pt")


def resolved_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """Every configurable flag of a resolved run (``--output-dir`` aside), by flag name, as YAML writes it."""

    def plain(value: Any) -> Any:
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        return value

    skip = ("help", *_NOT_CONFIGURABLE, *_NOT_RECORDED)
    dests = dict.fromkeys(a.dest for a in parser._actions if a.dest not in skip)  # a switch's opposite: one key
    return {k.replace("_", "-"): plain(getattr(args, k, None)) for k in dests}


def write_resolved_config(args: argparse.Namespace, parser: argparse.ArgumentParser, path: Path) -> None:
    """Write every flag of a resolved run to ``path`` (YAML), readable again with ``--config``."""
    import yaml

    header = (
        "# The resolved configuration of this run (every flag of train_ms2.py, given or default; not --output-dir,\n"
        "# this file's folder: a run made from it writes where its own --output-dir says).\n"
        f"# Again: python examples/train_ms2.py --config {path} --output-dir NEW_FOLDER\n"
    )
    values = resolved_config(args, parser)
    path.write_text(header + yaml.safe_dump(values, sort_keys=False, default_flow_style=None), encoding="utf-8")


def check_output_dir(
    args: argparse.Namespace, parser: argparse.ArgumentParser, output_dir: Path, *, early: bool = False
) -> str | None:
    """Before a new training run writes into ``output_dir``: refuse a folder that holds another run's files
    (:data:`RUN_FILES`) unless ``--overwrite`` is given. The same configuration again (its ``config.yaml`` equal to
    this run's) reruns that run and replaces it with what it gave: allowed, and the returned line says so.

    ``early``: before anything is prepared, without the weight files (the synthetic teacher sets them later); where
    nothing else differs it returns None and the check at the start of training decides.

    Raises:
        ValueError: the folder holds a run of another (or an unknown) configuration, with what differs and the
            flags that proceed (``--output-dir``, ``--resume``, ``--overwrite``).
    """
    present = [name for name in RUN_FILES if (output_dir / name).is_file()]
    if not present or getattr(args, "overwrite", None):
        return f"--overwrite: replacing the run in {output_dir} ({', '.join(present)})" if present else None
    import yaml

    previous, differ = output_dir / "config.yaml", ["its config.yaml is missing"]
    if previous.is_file():
        try:
            theirs = yaml.safe_load(previous.read_text(encoding="utf-8")) or {}
        except yaml.YAMLError:
            theirs = {}
        theirs = {str(k).replace("_", "-"): v for k, v in dict(theirs).items() if k not in ("output-dir", "output_dir")}
        ours = yaml.safe_load(yaml.safe_dump(resolved_config(args, parser)))  # as it would read back
        keys = sorted(set(ours) | set(theirs))
        keys = [k for k in keys if not (early and k in ("weights", "teacher-weights"))]
        differ = [f"{k} {theirs.get(k)!r} there, {ours.get(k)!r} here" for k in keys if ours.get(k) != theirs.get(k)]
    if not differ and early:
        return None
    if not differ:
        return f"{output_dir} holds a run of this same configuration: running it again replaces its files"
    more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
    raise ValueError(
        f"--output-dir {output_dir} holds another run ({', '.join(present)}; {'; '.join(differ[:4])}{more}): this "
        f"run would overwrite it. Give this run a folder of its own (--output-dir NEW_FOLDER), continue that run "
        f"(--resume {output_dir / 'last.pt'}), or pass --overwrite to replace it"
    )
