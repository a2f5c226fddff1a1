"""Checkpoint I/O: released ``.pth`` (mmcv) via ``torch.load(weights_only=True)``, own checkpoints
as safetensors with the config and class names in the metadata.

Every failure is one line naming the file and the first mismatches.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch

from guide_bench.model.config import ModelConfig, load_config

FORMAT = "guide-bench-model"
MAX_LISTED = 5


def _short(items, n=MAX_LISTED) -> str:
    items = list(items)
    more = f" (+{len(items) - n} more)" if len(items) > n else ""
    return ", ".join(map(str, items[:n])) + more


def _numpy_globals() -> list:
    import numpy as np
    from numpy.core import multiarray  # numpy < 2 (the project pins it)

    names = [multiarray._reconstruct, np.ndarray, np.dtype, multiarray.scalar]
    names += [type(np.dtype(t)) for t in ("f4", "f8", "i4", "i8", "u1", "?")]
    return names


def read_state_dict(path) -> tuple[dict, dict]:
    """(state dict, metadata) of a .pth/.pt (mmcv ``state_dict`` + ``meta`` or a plain dict,
    ``module.`` prefixes stripped) or a .safetensors file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = dict(f.metadata() or {})
                sd = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as e:  # safetensors raises its own error types
            raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
        return sd, meta
    try:
        # numpy arrays in an mmcv ``meta`` are plain data too: admit exactly those globals
        with torch.serialization.safe_globals(_numpy_globals()):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: refused, the checkpoint's pickle wants more than tensors "
                         f"(weights_only=True): {first}") from None
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(f"{path}: not a torch checkpoint ({str(e).splitlines()[0]})") from None
    meta = {}
    if isinstance(obj, dict) and "state_dict" in obj:
        meta = obj.get("meta") if isinstance(obj.get("meta"), dict) else {}
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: expected a dict of tensors (or an mmcv checkpoint with 'state_dict')")
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in obj.items()}
    return sd, meta


def check_state_dict(model: torch.nn.Module, sd: dict, where: str) -> None:
    """Raise one line listing missing / unexpected keys and shape mismatches (strict load)."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k} {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}" for k in own
              if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_short(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_short(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatch(es): {_short(shapes)}")
    if problems:
        raise ValueError(f"{where}: does not fit config {getattr(model, 'cfg', None) and model.cfg.name}: "
                         + "; ".join(problems))


def load_weights(model: torch.nn.Module, path) -> dict:
    """Strictly load ``path`` into ``model``; returns the checkpoint's metadata."""
    sd, meta = read_state_dict(path)
    check_state_dict(model, sd, str(path))
    own = model.state_dict()
    sd = {k: v.to(own[k].dtype) if v.dtype != own[k].dtype and v.is_floating_point() else v
          for k, v in sd.items()}
    model.load_state_dict(sd, strict=True)
    return meta


def config_of_checkpoint(path) -> ModelConfig | None:
    """The config embedded in an own safetensors checkpoint, else None."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return None
    _, meta = read_state_dict(path)
    if meta.get("format") != FORMAT or "config" not in meta:
        return None
    return load_config(json.loads(meta["config"]))


def temporal_of_checkpoint(path, meta: dict | None = None) -> bool | None:
    """Whether an own checkpoint was trained with the temporal instance bank (clips of > 1 frame):
    the ``temporal`` metadata key, else the training record's ``clip_len``; None when unknown
    (released ``.pth`` files, checkpoints written before the key existed). ``meta``: the
    metadata :func:`load_weights` returned for ``path`` (else the file is read)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return None
    if meta is None:
        _, meta = read_state_dict(path)
    if "temporal" in meta:
        return _json_or_none(meta["temporal"]) is True
    training = _json_or_none(meta.get("training", "{}"))
    clip_len = training.get("clip_len") if isinstance(training, dict) else None
    return int(clip_len) > 1 if isinstance(clip_len, int) else None


def _json_or_none(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return None


def save_checkpoint(model: torch.nn.Module, path, extra: dict | None = None) -> None:
    """Write ``model``'s weights as safetensors with its config and class names embedded."""
    from safetensors.torch import save

    from guide_bench.core.fileio import atomic_write

    cfg: ModelConfig = model.cfg
    meta = {"format": FORMAT, "config": json.dumps(cfg.to_dict()),
            "class_names": json.dumps(list(cfg.class_names))}
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    sd = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    path = Path(path)
    with atomic_write(path) as f:
        f.write(save(sd, metadata=meta))


def load_resnet_weights(backbone: torch.nn.Module, path_or_state: str | Path | dict) -> None:
    """Load torchvision-named ResNet weights (e.g. ImageNet ``resnet50-19c8e357.pth``) into the
    backbone: ``fc.*`` dropped, every other name must match (strict)."""
    if isinstance(path_or_state, dict):
        sd, where = dict(path_or_state), "ResNet state dict"
    else:
        sd, _ = read_state_dict(path_or_state)
        where = str(path_or_state)
    sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    check_state_dict(backbone, sd, where)
    backbone.load_state_dict(sd, strict=True)
