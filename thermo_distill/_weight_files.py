"""Reading a weights file (or the file inside a directory): safetensors, sharded indexes, torch pickles read with
``weights_only=True`` (and errors that say why one cannot be), the containers a state_dict sits in, and the
checkpoint's own name. Public through :mod:`thermo_distill.weights`."""

from __future__ import annotations

import json
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

__all__ = ["WeightsError", "read_checkpoint", "safe_torch_load"]

_CONTAINERS = ("state_dict", "model", "module", "model_ema", "teacher", "student", "model_state_dict")
_DIR_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json")


class WeightsError(ValueError):
    """A weights file that cannot be loaded exactly: the message names the file, the tensors and what to do."""


WeightsError.__module__ = "thermo_distill.weights"  # where users import and catch it


def _find_in_directory(folder: Path) -> Path:
    for name in _DIR_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p for ext in ("*.safetensors", "*.pth", "*.pt", "*.ckpt", "*.bin") for p in folder.glob(ext))
    if len(found) == 1:
        return found[0]
    if not found:
        raise FileNotFoundError(
            f"{folder} is a directory without a weights file: expected {' or '.join(_DIR_FILES[::2])} (a Hugging "
            "Face save_pretrained / timm hub folder) or one .safetensors/.pth/.pt/.ckpt/.bin file"
        )
    raise WeightsError(f"{folder} holds {len(found)} weights files {[p.name for p in found]}; pass the one to load")


def _looks_like_text(path: Path) -> bool:
    head = path.read_bytes()[:512] if path.stat().st_size < 1 << 20 else path.open("rb").read(512)
    if not head or head[:2] == b"PK" or head[:1] == b"\x80":
        return False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\n\r\t" for c in text)


def _load_safetensors(path: Path) -> dict[str, Tensor]:
    try:
        from safetensors.torch import load_file
    except ImportError as err:  # pragma: no cover - safetensors comes with timm
        raise ImportError(f"reading {path} needs safetensors: pip install safetensors") from err
    try:
        return load_file(str(path), device="cpu")
    except Exception as err:  # noqa: BLE001 - safetensors raises its own error types on a damaged/other file
        raise WeightsError(f"{path} is not a readable safetensors file ({type(err).__name__}: {err})") from None


def _is_refusal(error: Exception) -> bool:
    """Whether ``torch.load(weights_only=True)`` refused a readable file for holding Python objects (an
    "Unsupported global"), as opposed to failing on a damaged one ("Unsupported operand", "invalid load key")."""
    return "GLOBAL" in str(error) or "Unsupported global" in str(error)


def safe_torch_load(path: str | Path, what: str = "weights file") -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with errors that say what is wrong: a text file,
    a damaged file (truncated, edited, another format), or a readable file that holds Python objects besides
    tensors (the one case where ``weights_only=False`` is a way out, for a trusted file).

    Raises:
        WeightsError: the file cannot be read safely; the message names the file and the reason.

    Example:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "broken.pt")
        >>> with open(path, "wb") as f:
        ...     _ = f.write(bytes([0x80, 0x02]) + b" not a checkpoint")
        >>> safe_torch_load(path)
        Traceback (most recent call last):
        ...
        thermo_distill.weights.WeightsError: ...broken.pt is damaged or not a weights file ...
    """
    path = Path(path)
    if _looks_like_text(path):
        start = path.read_bytes()[:40].decode("utf-8", "replace")
        raise WeightsError(
            f"{path} is not a {what}: it is text (starts {start!r}); pass the .safetensors/.pth/.pt/.bin/.ckpt "
            "file (or the folder holding it)"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        lines = str(err).strip().splitlines() or [""]
        if not _is_refusal(err):
            detail = next((line.strip() for line in lines if "Unsupported" in line or "load key" in line), lines[-1])
            raise WeightsError(
                f"{path} is damaged or not a {what} (its pickle data cannot be read: {detail.strip()}); the file "
                "was cut short, edited or is another format: copy or save it again"
            ) from None
        detail = next((line for line in lines if "GLOBAL" in line or "Unsupported global" in line), lines[0])
        raise WeightsError(
            f"{path} cannot be read safely (torch.load weights_only=True refused it: {detail.strip()}). It holds "
            "Python objects besides tensors (e.g. a Lightning checkpoint with an argparse Namespace in its "
            "hyper-parameters). If you trust the file, extract its tensors once and pass that file instead: "
            f"python -c \"import torch; c = torch.load('{path}', weights_only=False); "
            "torch.save(c.get('state_dict', c), 'weights.pt')\""
        ) from None
    except Exception as err:  # noqa: BLE001 - torch raises RuntimeError/EOFError/UnicodeDecodeError... on damage
        raise WeightsError(
            f"{path} is damaged or not a {what} ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from None


def _load_index(path: Path) -> dict[str, Tensor]:
    index = json.loads(path.read_text())
    shards = sorted(set(index.get("weight_map", {}).values()))
    if not shards:
        raise WeightsError(f"{path}: a sharded-checkpoint index without a weight_map")
    state: dict[str, Tensor] = {}
    for shard in shards:
        file = path.parent / shard
        state.update(_load_safetensors(file) if shard.endswith(".safetensors") else safe_torch_load(file))
    return state


def _checkpoint_name(path: Path, raw: Any) -> str | None:
    """The checkpoint's own name: a config.json beside it (HF ``_name_or_path``/architectures, timm
    ``architecture`` + tag) or a name stored in the checkpoint."""
    config = path.parent / "config.json"
    if config.is_file():
        try:
            data = json.loads(config.read_text())
        except (OSError, ValueError):
            data = {}
        if isinstance(data, dict):
            if data.get("_name_or_path"):
                return str(data["_name_or_path"])
            if data.get("architecture"):
                tag = (data.get("pretrained_cfg") or {}).get("tag")
                return f"{data['architecture']}.{tag}" if tag else str(data["architecture"])
            if data.get("architectures"):
                return f"{data['architectures'][0]} ({data.get('model_type', '?')})"
    if isinstance(raw, Mapping):
        for key in ("name", "arch", "model_name", "architecture"):
            if isinstance(raw.get(key), str):
                return raw[key]
    return None


def read_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], Path, str | None]:
    """The tensors of a weights file (or of the file inside a directory), the file read and its name.

    Raises:
        FileNotFoundError: no such file, or a directory without a weights file.
        WeightsError: a text file, an unreadable pickle (with how to proceed), no name -> tensor mapping inside.
    """
    path = Path(path)
    if path.is_dir():
        path = _find_in_directory(path)
    elif not path.is_file():
        raise FileNotFoundError(f"encoder weights file not found: {path}")
    if path.name.endswith(".index.json"):
        raw: Any = _load_index(path)
    elif path.suffix == ".safetensors":
        raw = _load_safetensors(path)
    else:
        raw = safe_torch_load(path)
    name = _checkpoint_name(path, raw)
    state = raw
    for _ in range(3):  # containers nest (a Lightning ckpt of a model holding {"model": ...})
        if not isinstance(state, Mapping):
            break
        inner = next((state[k] for k in _CONTAINERS if isinstance(state.get(k), Mapping)), None)
        if inner is None or _all_tensors(state):
            break
        state = inner
    if not isinstance(state, Mapping) or not state:
        raise WeightsError(f"{path}: expected a state_dict (name -> tensor), got {type(state).__name__}")
    tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
    if not tensors:
        raise WeightsError(f"{path}: no tensor inside (keys such as {list(state)[:5]})")
    return tensors, path, name


def _all_tensors(state: Mapping) -> bool:
    return all(isinstance(v, Tensor) for v in state.values())
