"""A restricted unpickler for users' ``.pkl`` files (infos, predictions).

Pickle runs code on load: a file can name any importable callable. This loader admits only
plain containers and scalars, numpy arrays, dtypes and scalars; anything else is refused
with a message naming the file and the global it tried to load.
"""

from __future__ import annotations

import io
import os
import pickle

import numpy as np

from guide_bench.core.errors import UserError

# (module, name) pairs a numpy-array pickle needs, and harmless builtins.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "bytes"),  # protocol-2 pickles rebuild empty bytes (e.g. of an empty array) this way
    ("builtins", "bytearray"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "slice"),
    ("builtins", "range"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}


_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}


class UnsafePickleError(UserError):
    """The file asked to load a global this loader does not admit."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str, extra: dict | None = None):
        super().__init__(file)
        self._where = where
        self._extra = extra or {}

    def find_class(self, module: str, name: str):
        module = _PY2_MODULES.get(module, module)  # protocol <= 2 pickles name Python 2 modules
        if (module, name) in self._extra:
            return self._extra[(module, name)]
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._where}: refused to load {module}.{name}: guide-bench reads only plain "
            "data (dicts, lists, numbers, strings, numpy arrays) from pickles"
        )


def _load(file, where: str, extra: dict | None):
    try:
        return _RestrictedUnpickler(file, where, extra).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError,
            KeyError) as e:
        raise UserError(f"{where}: not a readable pickle ({type(e).__name__}: {e})") from None
    except UnicodeDecodeError as e:  # a Python 2 str is read as ASCII text
        raise UserError(f"{where}: not a readable pickle (a Python 2 string holds non-ASCII bytes: {e}); "
                         "save the file again with Python 3") from None


def safe_load(path: str | os.PathLike, extra: dict | None = None, torch_tensors: bool = False):
    """Load a pickle file through the restricted unpickler (streamed, not read whole).

    ``torch_tensors=True`` also admits CPU torch tensors (as the released GUIDE dump holds),
    rebuilt as numpy arrays by :func:`torch_tensor_extra` without importing torch.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist")
    if torch_tensors:
        extra = {**torch_tensor_extra(str(path)), **(extra or {})}
    with open(path, "rb") as f:
        return _load(io.BufferedReader(f, 1 << 20), str(path), extra)


# ---------------------------------------------------------------------------------------------
# torch tensors without torch.
#
# A CPU tensor pickles as ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
# requires_grad, backward_hooks[, metadata])`` (newer torch may wrap it in
# ``torch._tensor._rebuild_from_type_v2(func, type, args, state)``). Its storage pickles as
# ``torch.storage._load_from_bytes(b)``, ``b`` being a legacy ``torch.save`` stream: four
# pickles (magic number, protocol version, system info, the object whose storages are
# persistent ids ``('storage', torch.<Type>Storage, key, location, numel, view_metadata)``),
# then the sorted storage keys, then per key an int64 element count and the raw bytes.
# The stand-ins below read exactly that and build numpy arrays; nothing else is admitted.

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001
_STORAGE_DTYPES = {
    "DoubleStorage": "<f8", "FloatStorage": "<f4", "HalfStorage": "<f2", "LongStorage": "<i8",
    "IntStorage": "<i4", "ShortStorage": "<i2", "CharStorage": "i1", "ByteStorage": "u1",
    "BoolStorage": "?",
}


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        self.dtype = np.dtype(_STORAGE_DTYPES[name])


class _Storage:
    """A storage's data once read: a flat numpy array."""

    def __init__(self, dtype: np.dtype, numel: int):
        self.dtype, self.numel, self.array = dtype, numel, None


class _TensorType:
    """Stand-in for the class ``torch.Tensor`` (only passed around, never called)."""


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    if not isinstance(storage, _Storage) or storage.array is None:
        raise UserError("torch tensor without readable storage")
    itemsize = storage.dtype.itemsize
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else storage_offset
    if storage_offset < 0 or (all(size) and last >= storage.numel):
        raise UserError("torch tensor reaches outside its storage")
    base = storage.array[storage_offset:]
    if not all(size):
        return np.zeros(size, storage.dtype)
    view = np.lib.stride_tricks.as_strided(base, shape=size, strides=[s * itemsize for s in stride])
    return np.array(view)


def _rebuild_from_type_v2(func, new_type, args, state):
    if func is not _rebuild_tensor_v2:
        raise UserError("unsupported torch tensor reconstruction")
    return func(*args)


def torch_tensor_extra(where: str) -> dict:
    """Stand-ins for the globals a pickled CPU torch tensor names (see the comment above)."""

    def load_from_bytes(data: bytes):
        return _read_legacy_torch_save(data, where)

    return {
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
        ("torch", "Tensor"): _TensorType,
        ("torch.storage", "_load_from_bytes"): load_from_bytes,
    }


class _LegacyUnpickler(_RestrictedUnpickler):
    """Reads the object pickle of a legacy torch.save stream: storages are persistent ids."""

    def __init__(self, file, where: str, storages: dict):
        super().__init__(file, where, {("torch", n): _StorageType(n) for n in _STORAGE_DTYPES})
        self._storages = storages

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 6 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise UnsafePickleError(f"{self._where}: unsupported torch persistent id {pid!r:.80}")
        _, stype, key, location, numel, view = pid
        if view is not None:
            raise UserError(f"{self._where}: torch storage views are not supported")
        if key not in self._storages:
            self._storages[key] = _Storage(stype.dtype, int(numel))
        return self._storages[key]


def _read_legacy_torch_save(data: bytes, where: str):
    f = io.BytesIO(data)
    if _load(f, where, None) != _LEGACY_MAGIC or _load(f, where, None) != _LEGACY_PROTOCOL:
        raise UserError(f"{where}: torch storage is not a legacy torch.save stream")
    info = _load(f, where, None)
    if not isinstance(info, dict) or not info.get("little_endian", False):
        raise UserError(f"{where}: torch storage saved on a big-endian machine is not supported")
    storages: dict = {}
    try:
        obj = _LegacyUnpickler(f, where, storages).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, IndexError, TypeError, KeyError) as e:
        raise UserError(f"{where}: unreadable torch storage ({type(e).__name__}: {e})") from None
    keys = _load(f, where, None)
    if not isinstance(keys, list) or sorted(keys) != sorted(storages):
        raise UserError(f"{where}: torch storage keys do not match the stored objects")
    for key in keys:
        st = storages[key]
        head = f.read(8)
        if len(head) != 8:
            raise UserError(f"{where}: truncated torch storage")
        numel = int(np.frombuffer(head, "<i8")[0])
        raw = f.read(numel * st.dtype.itemsize)
        if numel != st.numel or len(raw) != numel * st.dtype.itemsize:
            raise UserError(f"{where}: truncated or inconsistent torch storage")
        st.array = np.frombuffer(raw, st.dtype).copy()
    return obj
