"""Small file helpers shared by every stage: atomic writes and content hashes."""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import os
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError

# Zip member date used by every writer: equal data gives equal bytes, whenever it is written.
FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
# ZipFile.open(info, "w") compresses at the info's level (python 3.13 renamed the slot).
_LEVEL_ATTR = "compress_level" if "compress_level" in zipfile.ZipInfo.__slots__ else "_compresslevel"


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb"):
    """Open a temporary file ``.NAME.<rand>.tmp`` beside ``path``; rename it onto ``path`` only
    on success.

    A killed or failing writer never leaves a half-written ``path`` behind; a SIGKILL leaves the
    temp, which the next writer of ``path`` that owns it removes (``sweep_temps``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno in _DISK_FULL:
            full = DiskFull(f"{path}: {os.strerror(e.errno)} while writing it (the file is unchanged); "
                            "free some space and rerun")
            full.errno = e.errno
            raise full from None
        raise


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


class DiskFull(OSError):
    """A write ran out of space (or quota); the message names the file (the CLI prints it)."""


def temp_glob(path: str | os.PathLike) -> str:
    """The glob of ``atomic_write``'s temps of ``path`` (beside it)."""
    return f".{glob.escape(Path(path).name)}.*.tmp"


def sweep_temps(path: str | os.PathLike) -> list[str]:
    """Remove the temps ``atomic_write`` left beside ``path`` when its writer was killed; returns
    their names. Only for a caller that owns ``path`` (holds its lock, guide_bench.core.outdir),
    so that no live writer's temp is among them."""
    path = Path(path)
    removed = []
    for stale in sorted(path.parent.glob(temp_glob(path))):
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
            removed.append(stale.name)
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def zip_add_bytes(zf: zipfile.ZipFile, name: str, data: bytes, compresslevel: int = 1) -> None:
    """Add a member with the fixed date."""
    info = zipfile.ZipInfo(name, date_time=FIXED_ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    zf.writestr(info, data, compresslevel=compresslevel)


def zip_add_array(zf: zipfile.ZipFile, name: str, arr: np.ndarray, compresslevel: int = 1) -> None:
    """Stream ``arr`` as the ``.npy`` member ``name`` (no copy of a large grid), fixed date."""
    arr = np.ascontiguousarray(arr)
    if arr.dtype.hasobject:
        raise UserError(f"zip member {name}: object arrays are not written (they would need pickle)")
    info = zipfile.ZipInfo(name, date_time=FIXED_ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    setattr(info, _LEVEL_ATTR, compresslevel)
    info.file_size = arr.nbytes + 128  # a hint only: > 2 GiB would need zip64
    with zf.open(info, "w") as out:
        np.lib.format.write_array_header_1_0(out, np.lib.format.header_data_from_array_1_0(arr))
        out.write(arr.reshape(-1).view(np.uint8).data)


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], compresslevel: int = 1) -> None:
    """An ``np.load``-readable .npz, written atomically, byte-identical for equal arrays
    (``np.savez_compressed`` stamps the current time into every member)."""
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            zip_add_array(zf, f"{name}.npy", arr, compresslevel)


# numpy parses .npy headers with ast.literal_eval, and CPython 3.11's AST constructor is not
# thread-safe ("SystemError: AST constructor recursion depth mismatch" when two threads parse at
# once): headers are parsed one at a time, the data is inflated in parallel.
_NPY_HEADER_LOCK = threading.Lock()


def read_npy_member(zf: zipfile.ZipFile, name: str, chunk: int = 1 << 24) -> np.ndarray:
    """One .npy member of a zip (an npz) inflated into its array in 16 MB pieces (numpy's reader
    of a file-like object copies it in 256 kB pieces, several times slower). Safe to call from
    several threads; object arrays (pickles) are refused."""
    with zf.open(name) as f:
        return _read_npy(f, f"member {name}", chunk)


def read_npy_file(path: str | os.PathLike, chunk: int = 1 << 24) -> np.ndarray:
    """A .npy file's array, like :func:`read_npy_member`: thread-safe, object arrays refused."""
    with open(path, "rb") as f:
        return _read_npy(f, f"file {Path(path).name}", chunk)


def _read_npy(f, what: str, chunk: int) -> np.ndarray:
    with _NPY_HEADER_LOCK:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise UserError(f"{what}: unsupported .npy version {version}")
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(f)
    if dtype.hasobject:
        raise UserError(f"{what}: object arrays are not allowed")
    arr = np.empty(shape, dtype, order="F" if fortran else "C")
    buf = arr.reshape(-1, order="A").view(np.uint8)
    pos = 0
    while pos < buf.size:
        n = f.readinto(memoryview(buf[pos : pos + chunk]))
        if not n:
            raise EOFError(f"{what}: {pos} of {buf.size} bytes")
        pos += n
    return arr
