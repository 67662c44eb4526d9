"""A dependency-free TensorBoard scalar writer (the TFRecord framing of Event protos, written by hand).

Only scalars are written: ``Event{wall_time, step, summary{value{tag, simple_value}}}``.
"""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

_CRC_TABLE = []
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _CRC_TABLE.append(_c)


def _crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    crc = _crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(num: int, wire: int, payload: bytes) -> bytes:
    return _varint((num << 3) | wire) + payload


def _bytes_field(num: int, data: bytes) -> bytes:
    return _field(num, 2, _varint(len(data)) + data)


def _event(step: int, wall: float, summary: bytes | None = None, version: str | None = None) -> bytes:
    msg = _field(1, 1, struct.pack("<d", wall)) + _field(2, 0, _varint(step))
    if version is not None:
        msg += _bytes_field(3, version.encode())
    if summary is not None:
        msg += _bytes_field(5, summary)
    return msg


class SummaryWriter:
    def __init__(self, logdir: str | Path):
        logdir = Path(logdir)
        logdir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}"
        self._f = open(logdir / name, "ab")
        self._write(_event(0, time.time(), version="brain.Event:2"))

    def _write(self, record: bytes) -> None:
        header = struct.pack("<Q", len(record))
        self._f.write(header + struct.pack("<I", _masked_crc(header)) + record + struct.pack("<I", _masked_crc(record)))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        summary = b"".join(
            _bytes_field(1, _bytes_field(1, tag.encode()) + _field(2, 5, struct.pack("<f", float(v))))
            for tag, v in values.items()
        )
        self._write(_event(int(step), time.time(), summary=summary))
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_scalars(path: str | Path) -> list[tuple[int, str, float]]:
    """Parse an event file written by SummaryWriter (for tests); checks both CRCs."""
    data = Path(path).read_bytes()
    out, pos = [], 0
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos : pos + 8])
        assert struct.unpack("<I", data[pos + 8 : pos + 12])[0] == _masked_crc(data[pos : pos + 8])
        rec = data[pos + 12 : pos + 12 + n]
        assert struct.unpack("<I", data[pos + 12 + n : pos + 16 + n])[0] == _masked_crc(rec)
        pos += 16 + n
        out.extend(_parse_event(rec))
    return out


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = val = 0
    while True:
        b = buf[i]
        i += 1
        val |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return val, i


def _fields(buf: bytes):
    i = 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(buf, i)
        elif wire == 1:
            v, i = buf[i : i + 8], i + 8
        elif wire == 5:
            v, i = buf[i : i + 4], i + 4
        else:
            n, i = _read_varint(buf, i)
            v, i = buf[i : i + n], i + n
        yield num, v


def _parse_event(rec: bytes):
    step, summary = 0, None
    for num, v in _fields(rec):
        if num == 2:
            step = v
        elif num == 5:
            summary = v
    if summary is None:
        return []
    out = []
    for num, value in _fields(summary):
        tag, val = None, None
        for n2, v2 in _fields(value):
            if n2 == 1:
                tag = v2.decode()
            elif n2 == 2:
                val = struct.unpack("<f", v2)[0]
        out.append((step, tag, val))
    return out
