"""A restricted unpickler for users' ``.pkl`` files (infos, predictions).

Pickle runs code on load: a file can name any importable callable. This loader admits only
plain containers and scalars, numpy arrays, dtypes and scalars; anything else is refused
with a message naming the file and the global it tried to load.
"""

from __future__ import annotations

import io
import os
import pickle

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
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "slice"),
    ("builtins", "range"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}


class UnsafePickleError(ValueError):
    """The file asked to load a global this loader does not admit."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str, extra: dict | None = None):
        super().__init__(file)
        self._where = where
        self._extra = extra or {}

    def find_class(self, module: str, name: str):
        if (module, name) in self._extra:
            return self._extra[(module, name)]
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._where}: refused to load {module}.{name}: guide-bench reads only plain "
            "data (dicts, lists, numbers, strings, numpy arrays) from pickles"
        )


def safe_loads(data: bytes, where: str = "<bytes>", extra: dict | None = None):
    """Unpickle ``data`` admitting only plain data; ``extra`` maps (module, name) to stand-ins."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), where, extra).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError) as e:
        raise ValueError(f"{where}: not a readable pickle ({type(e).__name__}: {e})") from None


def safe_load(path: str | os.PathLike, extra: dict | None = None):
    """Load a pickle file through the restricted unpickler."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, "rb") as f:
        return safe_loads(f.read(), str(path), extra)
