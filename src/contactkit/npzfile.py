"""Reading one ``.npy`` member of an ``.npz`` archive that may be hostile (docs/security.md).

Ground floor: numpy and the standard library only, so that the pipeline's readers of simulator output and
the robot-side artifacts (grid SDFs) check the same things the same way. Before a byte of data is read the
member must be stored or deflated (not encrypted), its archive entry must lie inside the file's bytes, its
declared size must be within ``max_bytes`` and its deflate ratio at most 1032 (a zip bomb otherwise); its
``.npy`` header is parsed first and must name a plain dtype (an object dtype is a pickle: refused, nothing
is unpickled) whose shape accounts for exactly the bytes the member holds.
"""

from __future__ import annotations

import math
import zipfile
import zlib

import numpy as np

from contactkit.errors import ContactkitError

#: The largest deflate ratio a member may declare (deflate's own maximum is about 1032:1).
MAX_DEFLATE_RATIO = 1032


def read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, file_bytes: int, *, max_bytes: int, label: str,
                kinds: str = "biuf", max_cells: int | None = None,
                error: type[Exception] = ContactkitError) -> np.ndarray:
    """The array of member ``info`` of ``zf`` (a file of ``file_bytes`` bytes), C-contiguous.

    ``kinds``: the dtype kinds accepted (numpy's ``dtype.kind`` letters); ``max_cells``: a cap on the
    element count; ``error``: the exception raised, with a one-line reason that starts with
    ``label:member``.
    """
    name = f"{label}:{info.filename}"
    if info.flag_bits & 0x1:
        raise error(f"{name}: encrypted members are not read")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise error(f"{name}: compression method {info.compress_type} is not read (stored or deflate only)")
    if info.file_size > max_bytes:
        raise error(f"{name}: declares {info.file_size} bytes, over the limit of {max_bytes}")
    if info.header_offset + 30 + len(info.filename) + info.compress_size > file_bytes:
        raise error(f"{name}: declares {info.compress_size} bytes beyond the {file_bytes} bytes of the file "
                    "(truncated)")
    if info.compress_type == zipfile.ZIP_DEFLATED and info.file_size > MAX_DEFLATE_RATIO * max(info.compress_size, 1):
        raise error(f"{name}: declares a deflate ratio over {MAX_DEFLATE_RATIO} (a zip bomb)")
    try:
        with zf.open(info) as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise error(f"{name}: .npy format version {version} is not read")
            header = f.tell()
            if dtype.hasobject or dtype.fields is not None or dtype.kind not in kinds:
                raise error(f"{name}: dtype {dtype} is not a plain dtype of kind {'/'.join(kinds)} (object arrays "
                            "are pickles; refusing to load it)")
            count = math.prod(shape)
            if max_cells is not None and count > max_cells:
                raise error(f"{name}: declares {count} elements, over the cap of {max_cells}")
            if header + count * dtype.itemsize != info.file_size:
                raise error(f"{name}: header declares shape {tuple(shape)} of {dtype} ({count * dtype.itemsize} "
                            f"bytes) but the member holds {info.file_size - header} bytes")
            data = f.read(count * dtype.itemsize + 1)
    except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError) as exc:
        raise error(f"{name}: unreadable ({type(exc).__name__}: {exc})") from exc
    if len(data) != count * dtype.itemsize:
        raise error(f"{name}: holds {len(data)} bytes of data, its header declares {count * dtype.itemsize}")
    arr = np.frombuffer(data, dtype=dtype)
    arr = arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)
    return np.array(arr, order="C")  # a copy (writeable, not a view of the read bytes); 0-d stays 0-d
