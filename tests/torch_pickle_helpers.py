"""Pickle byte streams shaped like torch's, made without torch (it is not installed here).

Fake modules ``torch``, ``torch._utils``, ``torch.storage`` are put in ``sys.modules`` only
while dumping, so the stream names exactly the globals a real CPU tensor pickle names:
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)`` and
``torch.storage._load_from_bytes(<legacy torch.save stream>)``.
"""

from __future__ import annotations

import collections
import io
import pickle
import sys
import types

import numpy as np

MAGIC = 0x1950A86A20F9469CFC6C
_NAMES = {np.dtype("float32"): "FloatStorage", np.dtype("float64"): "DoubleStorage",
          np.dtype("int64"): "LongStorage", np.dtype("int32"): "IntStorage", np.dtype("bool"): "BoolStorage"}


def _modules():
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    storage = types.ModuleType("torch.storage")
    tensor_mod = types.ModuleType("torch._tensor")

    def _rebuild_tensor_v2(*a):
        raise AssertionError("never called: only its name is pickled")

    def _load_from_bytes(b):
        raise AssertionError("never called")

    def _rebuild_from_type_v2(*a):
        raise AssertionError("never called")

    pairs = ((_rebuild_tensor_v2, utils), (_load_from_bytes, storage), (_rebuild_from_type_v2, tensor_mod))
    for fn, mod in pairs:
        fn.__module__, fn.__qualname__ = mod.__name__, fn.__name__
        setattr(mod, fn.__name__, fn)
    for name in _NAMES.values():
        cls = type(name, (), {"__module__": "torch"})
        setattr(torch, name, cls)
    tensor_cls = type("Tensor", (), {"__module__": "torch"})
    torch.Tensor = tensor_cls
    torch._utils, torch.storage, torch._tensor = utils, storage, tensor_mod
    return {"torch": torch, "torch._utils": utils, "torch.storage": storage, "torch._tensor": tensor_mod}


class FakeStorage:
    def __init__(self, flat: np.ndarray, mods, payload=None, truncate=0):
        self.flat, self.mods, self.payload, self.truncate = flat, mods, payload, truncate

    def __reduce__(self):
        b = io.BytesIO()
        for obj in (MAGIC, 1001, {"protocol_version": 1001, "little_endian": True,
                                  "type_sizes": {"short": 2, "int": 4, "long": 4}}):
            pickle.dump(obj, b, protocol=2)
        stype = getattr(self.mods["torch"], _NAMES[self.flat.dtype])
        p = pickle.Pickler(b, protocol=2)
        pid = ("storage", stype, "140", "cpu", len(self.flat), None)
        p.persistent_id = lambda o: pid if o is self else None
        p.dump(self if self.payload is None else self.payload)
        pickle.dump(["140"], b, protocol=2)
        b.write(np.int64(len(self.flat)).tobytes())
        b.write(self.flat.tobytes()[: len(self.flat) * self.flat.itemsize - self.truncate])
        return (self.mods["torch.storage"]._load_from_bytes, (b.getvalue(),))


class FakeTensor:
    """Pickles like ``torch.from_numpy(arr)`` (or a strided view, or wrapped in _rebuild_from_type_v2)."""

    def __init__(self, arr: np.ndarray, mods, transpose=False, wrapped=False, offset=0, payload=None,
                 truncate=0):
        self.arr, self.mods = np.ascontiguousarray(arr), mods
        self.transpose, self.wrapped = transpose, wrapped
        self.offset, self.payload, self.truncate = offset, payload, truncate

    def __reduce_ex__(self, proto):
        flat = np.concatenate([np.zeros(self.offset, self.arr.dtype), self.arr.ravel()])
        size, stride = self.arr.shape, tuple(s // self.arr.itemsize for s in self.arr.strides)
        if self.transpose:
            size, stride = size[::-1], stride[::-1]
        args = (FakeStorage(flat, self.mods, self.payload, self.truncate), self.offset, size, stride, False,
                collections.OrderedDict())
        rebuild = self.mods["torch._utils"]._rebuild_tensor_v2
        if self.wrapped:
            wrap = self.mods["torch._tensor"]._rebuild_from_type_v2
            return (wrap, (rebuild, self.mods["torch"].Tensor, args, {}))
        return (rebuild, args)


def dumps_with_fake_torch(make_obj, protocol=2) -> bytes:
    """``make_obj(mods)`` builds the object (using FakeTensor); returns its pickle bytes."""
    mods = _modules()
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        return pickle.dumps(make_obj(mods), protocol=protocol)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
