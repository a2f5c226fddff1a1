"""Checkpoint I/O, all of it: released ``.pth`` (mmcv) files read with
``torch.load(weights_only=True)``, own weights as safetensors with the config and class names in
the metadata, and a training run's ``checkpoints/`` directory (weights, optimizer state,
``latest.json``).

- :func:`read_checkpoint` reads a file once (its bytes give the tensors and the sha256);
  :func:`read_header` reads only a safetensors header (config, metadata) without the tensors.
- :func:`write_safetensors` is the one writer: metadata keys and tensors in sorted order, so the
  same weights give the same bytes (the safetensors library writes its metadata in hash order,
  which changes from process to process).
- Every failure is one line naming the file: what it is (not a checkpoint, truncated, a pickle
  that needs more than tensors) and never torch's advice to load it with ``weights_only=False``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import shutil
import struct
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from guide_bench.core.errors import UserError
from guide_bench.model.config import ModelConfig, load_config

FORMAT = "guide-bench-model"
MAX_LISTED = 5


def _short(items, n=MAX_LISTED) -> str:
    items = list(items)
    more = f" (+{len(items) - n} more)" if len(items) > n else ""
    return ", ".join(map(str, items[:n])) + more


# ---------------------------------------------------------------- safetensors

_DTYPES = {torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16",
           torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8",
           torch.uint8: "U8", torch.bool: "BOOL"}


def metadata(cfg: ModelConfig | None, extra: dict | None = None) -> dict[str, str]:
    """The metadata of own weights: format, config, class names (without a config: none of
    them), then ``extra`` (strings as they are, other values as JSON), so predict reads the
    config from the file alone."""
    meta = {}
    if cfg is not None:
        meta = {"format": FORMAT, "config": json.dumps(cfg.to_dict()),
                "class_names": json.dumps(list(cfg.class_names))}
    meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in (extra or {}).items()})
    return meta


def write_safetensors(path, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> None:
    """A safetensors file (atomically) with sorted metadata keys and tensors ordered by element
    size then name (every tensor aligned to its element size)."""
    from guide_bench.core.fileio import atomic_write  # noqa: PLC0415

    bad = [k for k, v in meta.items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise UserError(f"{path}: safetensors metadata must map strings to strings ({bad[0]!r})")
    items = sorted(tensors.items(), key=lambda kv: (-kv[1].element_size(), kv[0]))
    header, blobs, offset = {"__metadata__": dict(sorted(meta.items()))}, [], 0
    for name, t in items:
        if t.dtype not in _DTYPES:
            raise UserError(f"{path}: tensor {name} has dtype {t.dtype}, which safetensors cannot hold")
        blob = t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        header[name] = {"dtype": _DTYPES[t.dtype], "shape": list(t.shape),
                        "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with atomic_write(path) as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for blob in blobs:
            f.write(blob)


def _parse_header(path: Path, head: bytes, size: int) -> tuple[dict, dict]:
    """(metadata, tensor entries) of a safetensors file from its first bytes; checks that the
    header and every tensor's bytes fit in the ``size`` bytes of the file."""
    if size < 8:
        raise UserError(f"{path}: not a safetensors file ({size} bytes; truncated?)")
    (n,) = struct.unpack("<Q", head[:8])
    if n > size - 8:
        raise UserError(f"{path}: truncated safetensors file (the header says {n} bytes, the file has "
                         f"{size - 8} after the length)")
    try:
        header = json.loads(head[8:8 + n])
    except ValueError:
        raise UserError(f"{path}: not a safetensors file (its header is not JSON)") from None
    if not isinstance(header, dict):
        raise UserError(f"{path}: not a safetensors file (its header is not a JSON object)")
    meta = header.pop("__metadata__", None) or {}
    try:
        end = max((int(e["data_offsets"][1]) for e in header.values()), default=0)
    except (TypeError, KeyError, IndexError, ValueError):
        raise UserError(f"{path}: not a safetensors file (a tensor entry without data_offsets)") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: not a safetensors file (its __metadata__ is not an object)")
    if 8 + n + end > size:
        raise UserError(f"{path}: truncated safetensors file ({size} bytes, its tensors need {8 + n + end})")
    return dict(meta), header


def read_header(path) -> tuple[dict, dict]:
    """(metadata, tensor entries) of a safetensors file, reading the header only."""
    path = _existing(path)
    with open(path, "rb") as f:
        head = f.read(8)
        n = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
        size = path.stat().st_size
        head += f.read(min(n, max(size - 8, 0)))
    return _parse_header(path, head, size)


# ---------------------------------------------------------------- reading


@dataclass
class Checkpoint:
    """A checkpoint file read once: its tensors, metadata and sha256."""

    path: Path
    state_dict: dict
    meta: dict
    sha256: str

    @property
    def config(self) -> ModelConfig | None:
        """The config embedded in own weights, else None (released ``.pth`` files)."""
        return _config_of(self.meta, self.path)

    @property
    def temporal(self) -> bool | None:
        return _temporal_of(self.meta) if self.path.suffix == ".safetensors" else None


def _existing(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    return path


def read_checkpoint(path) -> Checkpoint:
    """A .pth/.pt (mmcv ``state_dict`` + ``meta`` or a plain dict of tensors, ``module.``
    prefixes stripped) or a .safetensors file, read once."""
    path = _existing(path)
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if path.suffix == ".safetensors":
        from safetensors.torch import load  # noqa: PLC0415

        meta, _ = _parse_header(path, data, len(data))
        try:
            sd = load(data)
        except Exception as e:  # safetensors raises its own error types
            raise UserError(f"{path}: not a readable safetensors file ({e})") from None
        return Checkpoint(path, sd, meta, sha)
    obj = torch_load(path, data)
    meta = {}
    if isinstance(obj, dict) and "state_dict" in obj:
        meta = obj.get("meta") if isinstance(obj.get("meta"), dict) else {}
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise UserError(f"{path}: expected a dict of tensors (or an mmcv checkpoint with 'state_dict')")
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in obj.items()}
    return Checkpoint(path, sd, meta, sha)


def read_state_dict(path) -> tuple[dict, dict]:
    """(state dict, metadata) of a checkpoint file (see :func:`read_checkpoint`)."""
    ck = read_checkpoint(path)
    return ck.state_dict, ck.meta


def _numpy_globals() -> list:
    import numpy as np
    from numpy.core import multiarray  # numpy < 2 (the project pins it)

    names = [multiarray._reconstruct, np.ndarray, np.dtype, multiarray.scalar]
    names += [type(np.dtype(t)) for t in ("f4", "f8", "i4", "i8", "u1", "?")]
    return names


def torch_load(path, data: bytes | None = None, what: str = "torch checkpoint"):
    """``torch.load(weights_only=True)`` of ``path`` (or its bytes ``data``), failing in one
    line that says what the file is. Numpy arrays in an mmcv ``meta`` are plain data too."""
    path = Path(path)
    if data is None:
        data = _existing(path).read_bytes()
    if data[:4] == b"PK\x03\x04":
        if not zipfile.is_zipfile(io.BytesIO(data)):
            raise UserError(f"{path}: truncated or corrupt {what} (a zip archive without its directory)")
    elif data[:1] != b"\x80":  # neither torch's zip format nor a (legacy torch) pickle
        raise UserError(f"{path}: not a {what} (neither a torch zip archive nor a pickle; "
                         f"{len(data)} bytes starting {data[:8]!r})")
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        needs = f"needs {found.group(1)}" if found else "holds objects other than tensors and plain data"
        raise UserError(f"{path}: refused: the {what}'s pickle {needs}; only tensors and plain data "
                         "are loaded, no code from a file is run") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise UserError(f"{path}: truncated or corrupt {what} ({_first_sentence(e)})") from None


def _first_sentence(e: Exception) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    text = text.split(". ")[0].rstrip(".")
    return "unreadable" if "weights_only" in text else text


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
        raise UserError(f"{where}: does not fit config {getattr(model, 'cfg', None) and model.cfg.name}: "
                         + "; ".join(problems))


def load_state_dict(model: torch.nn.Module, sd: dict, where: str) -> None:
    """Strictly load ``sd`` into ``model`` (or a DDP wrapper's module); floating tensors are cast
    to the model's dtype (the shipped float16 file into a float32 model)."""
    model = model.module if hasattr(model, "module") else model
    check_state_dict(model, sd, where)
    own = model.state_dict()
    sd = {k: v.to(own[k].dtype) if v.dtype != own[k].dtype and v.is_floating_point() else v
          for k, v in sd.items()}
    model.load_state_dict(sd, strict=True)


def load_weights(model: torch.nn.Module, path) -> dict:
    """Strictly load ``path`` into ``model``; returns the checkpoint's metadata."""
    ck = read_checkpoint(path)
    load_state_dict(model, ck.state_dict, str(path))
    return ck.meta


def _config_of(meta: dict, where) -> ModelConfig | None:
    if meta.get("format") != FORMAT or "config" not in meta:
        return None
    try:
        return load_config(json.loads(meta["config"]))
    except ValueError as e:
        raise UserError(f"{where}: the embedded model config is not usable ({e})") from None


def config_of_checkpoint(path) -> ModelConfig | None:
    """The config embedded in own safetensors weights (read from the header only), else None."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return None
    return _config_of(read_header(path)[0], path)


def temporal_of_checkpoint(path, meta: dict | None = None) -> bool | None:
    """Whether own weights were trained with the temporal instance bank (clips of > 1 frame):
    the ``temporal`` metadata key, else the training record's ``clip_len``; None when unknown
    (released ``.pth`` files, checkpoints written before the key existed). ``meta``: the file's
    metadata if already read (else its header is read)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return None
    return _temporal_of(read_header(path)[0] if meta is None else meta)


def _temporal_of(meta: dict) -> bool | None:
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


def save_checkpoint(model: torch.nn.Module, path, extra: dict | None = None, dtype=None) -> None:
    """Write ``model``'s weights (floating tensors as ``dtype`` if given) with its config and class
    names embedded."""
    model = model.module if hasattr(model, "module") else model
    sd = {k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v)
          for k, v in model.state_dict().items()}
    cfg = getattr(model, "cfg", None)
    write_safetensors(path, sd, metadata(cfg if isinstance(cfg, ModelConfig) else None, extra))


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


# ---------------------------------------------------------------- a training run's checkpoints

WEIGHTS, STATE, META, LATEST = "model.safetensors", "state.pt", "meta.json", "latest.json"
_STEP_DIR = re.compile(r"step_\d{6}")
STATE_KEYS = ("optimizer", "scheduler", "step", "torch_rng")


def remove_stale_temps(run: Path) -> list[Path]:
    """Remove what a killed run left half-written: ``checkpoints/.tmp_step_*`` directories and
    the temporary files of atomic writes (``.NAME.*.tmp``) in the run and its checkpoints
    directory. Returns what was removed. Only one training run may use a run directory."""
    removed = []
    root = run / "checkpoints"
    for d in sorted(root.glob(".tmp_step_*")) if root.is_dir() else []:
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    for where in (run, root):
        for f in sorted(where.glob(".*.tmp")) if where.is_dir() else []:
            f.unlink(missing_ok=True)
            removed.append(f)
    return removed


def save_run_checkpoint(run: Path, step: int, model, state: dict, meta: dict, keep: int) -> Path:
    """``checkpoints/step_NNNNNN`` (weights, ``state.pt``, ``meta.json``), written in
    ``.tmp_step_NNNNNN`` and renamed, then ``latest.json`` replaced atomically; keeps the last
    ``keep`` (0: all) and any holding a file named ``keep``. ``meta["training"]`` goes into the
    weights' metadata (predict reads ``clip_len`` from it)."""
    from guide_bench.core.fileio import atomic_write  # noqa: PLC0415

    root = run / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:06d}"
    tmp = root / f".tmp_{name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_checkpoint(model, tmp / WEIGHTS, {"training": json.dumps(meta["training"])})
    torch.save(canonical(state), tmp / STATE)
    (tmp / META).write_text(json.dumps(meta["record"], indent=1))
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    with atomic_write(root / LATEST, "w") as f:
        json.dump({"step": step, "dir": name}, f)
    kept = sorted(p for p in root.glob("step_*") if p.is_dir())
    for old in kept[:-keep] if keep > 0 else []:
        if old.name != name and not (old / "keep").exists():
            shutil.rmtree(old, ignore_errors=True)
    return final


def canonical(obj):
    """A copy of nested dicts / lists / tuples with dict keys sorted, every container a fresh
    object and every str interned: the pickle (which writes an object it has seen as a
    reference) then depends on the values only, not on which objects a resumed run happened to
    share with an uninterrupted one (tensors are kept as they are)."""
    if isinstance(obj, dict):
        return {canonical(k): canonical(v) for k, v in sorted(obj.items(), key=_sort_key)}
    if isinstance(obj, (list, tuple)):
        return type(obj)(canonical(v) for v in obj)
    if isinstance(obj, str):
        return sys.intern(str(obj))
    return obj


def _sort_key(item):
    k = item[0]
    return (type(k).__name__, k if isinstance(k, (int, float, str)) else repr(k))


def latest_checkpoint(run: Path) -> Path | None:
    """The directory ``checkpoints/latest.json`` names, None without that file; one line naming
    the file when it is not the pointer this module writes or names a missing checkpoint."""
    p = run / "checkpoints" / LATEST
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{p}: not JSON ({e}); it should read "
                         '{"step": N, "dir": "step_NNNNNN"}') from None
    name = d.get("dir") if isinstance(d, dict) else None
    if not isinstance(name, str) or not _STEP_DIR.fullmatch(name):
        raise UserError(f"{p}: field dir must name a checkpoint directory step_NNNNNN, got {name!r}")
    ck = p.parent / name
    if not (ck / WEIGHTS).is_file():
        raise UserError(f"{p}: points to {ck}, which holds no {WEIGHTS}")
    return ck


def read_training_state(ck: Path) -> dict:
    """``state.pt`` of a run checkpoint (optimizer, scheduler, step, torch RNG), one line if it
    is not one."""
    path = ck / STATE
    state = torch_load(_existing(path), what="training state")
    missing = [k for k in STATE_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise UserError(f"{path}: not a training state (missing {', '.join(missing)})")
    if not isinstance(state["step"], int) or not isinstance(state["torch_rng"], torch.Tensor):
        raise UserError(f"{path}: field step must be an int and torch_rng a tensor")
    return state
