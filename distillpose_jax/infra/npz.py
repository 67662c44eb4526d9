"""Members of an ``.npz`` archive memory-mapped from the file, not read into memory.

``np.load`` reads an ``.npz`` member whole; a database of 30,000 frames holds gigabytes of descriptors and points
of which a query reads a few frames'. ``np.savez`` stores each member uncompressed, so its bytes lie in the file
as they are: found through the member's local zip header and its ``.npy`` header, they map as an array.
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

LOCAL_HEADER = 30  # bytes of a zip local file header before its name and extra field


def memory_mapped(path: str | Path, names) -> dict[str, np.ndarray]:
    """The named members (without '.npy') of the archive at ``path`` as read-only ``np.memmap`` arrays; a member
    that is compressed, absent, of object dtype or empty is left out (the caller reads it as usual)."""
    out = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for name in names:
            try:
                info = zf.getinfo(name + ".npy")
            except KeyError:
                continue
            if info.compress_type != zipfile.ZIP_STORED:
                continue
            f.seek(info.header_offset)
            head = f.read(LOCAL_HEADER)
            if len(head) != LOCAL_HEADER or head[:4] != b"PK\x03\x04":
                continue
            name_len, extra_len = struct.unpack("<HH", head[26:30])
            f.seek(info.header_offset + LOCAL_HEADER + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(f)
            if dtype.hasobject or 0 in shape:
                continue
            out[name] = np.memmap(path, dtype=dtype, mode="r", offset=f.tell(), shape=shape,
                                  order="F" if fortran else "C")
    return out
