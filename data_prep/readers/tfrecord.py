"""TFRecord framing reader with CRC32C checks, in pure Python + numpy (no TensorFlow).

Record layout (metrics-and-formats-notes WOMD format §1)::

    uint64 LE length | uint32 LE masked_crc32c(length bytes) | payload
    | uint32 LE masked_crc32c(payload)

CRC32C is the Castagnoli CRC (reflected polynomial 0x82F63B78, init and final xor 0xFFFFFFFF).
Short inputs go through a table-driven byte loop; long payloads through a numpy version that runs
the same byte loop on many chunks side by side and joins the chunk CRCs with the CRC's linearity
(the ``crc32_combine`` idea), about 20 ms per MB in CPython.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import struct
from typing import Iterator

import numpy as np

_POLY = 0x82F63B78
_MASK_DELTA = 0xA282EAD8
_M32 = 0xFFFFFFFF


class TFRecordError(ValueError):
    """Corrupt or truncated TFRecord file; the message names the file and the record index."""


def _make_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _make_table()
_TABLE_NP = np.asarray(_TABLE, dtype=np.uint32)


def _crc_register_py(reg: int, data: bytes) -> int:
    """Raw CRC register update over ``data`` (no init / final xor)."""
    t = _TABLE
    for b in data:
        reg = t[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def _zeros_operator(n: int) -> list[int]:
    """The GF(2)-linear map ``reg -> register after n zero bytes`` as 32 column images."""
    # Columns of the 1-byte operator, then repeated squaring (32x32 bit matrices as column lists).
    one = [_crc_register_py(1 << i, b"\0") for i in range(32)]

    def apply(mat: list[int], v: int) -> int:
        out, i = 0, 0
        while v:
            if v & 1:
                out ^= mat[i]
            v >>= 1
            i += 1
        return out

    def compose(a: list[int], b: list[int]) -> list[int]:  # a after b
        return [apply(a, col) for col in b]

    result = [1 << i for i in range(32)]  # identity
    power = one
    while n:
        if n & 1:
            result = compose(power, result)
        n >>= 1
        if n:
            power = compose(power, power)
    return result


@functools.lru_cache(maxsize=64)
def _zeros_byte_tables(n: int) -> tuple[np.ndarray, ...]:
    """4 lookup tables (one per register byte) for the n-zero-bytes operator."""
    cols = _zeros_operator(n)
    tables = []
    for k in range(4):
        tab = np.zeros(256, dtype=np.uint32)
        for v in range(256):
            out, bits, i = 0, v, 0
            while bits:
                if bits & 1:
                    out ^= cols[8 * k + i]
                bits >>= 1
                i += 1
            tab[v] = out
        tables.append(tab)
    return tuple(tables)


def _apply_zeros(tables: tuple[np.ndarray, ...], reg: np.ndarray) -> np.ndarray:
    """Vectorised application of a zero-bytes operator to uint32 registers."""
    return (
        tables[0][reg & 0xFF]
        ^ tables[1][(reg >> 8) & 0xFF]
        ^ tables[2][(reg >> 16) & 0xFF]
        ^ tables[3][reg >> 24]
    )


def _crc_register_np(data: bytes, chunk: int) -> int:
    """Raw register of ``data`` from a zero register, computed on parallel chunks."""
    n = len(data)
    n_chunks = -(-n // chunk)
    # Leading zero bytes leave a zero register unchanged, so left-padding is free.
    buf = np.zeros(n_chunks * chunk, dtype=np.uint8)
    buf[n_chunks * chunk - n :] = np.frombuffer(data, dtype=np.uint8)
    cols = buf.reshape(n_chunks, chunk).T.astype(np.uint32)  # (chunk, n_chunks), contiguous rows
    reg = np.zeros(n_chunks, dtype=np.uint32)
    tab = _TABLE_NP
    for j in range(chunk):
        reg = tab[(reg ^ cols[j]) & 0xFF] ^ (reg >> 8)
    # Combine: R(a || b) = Z_len(b)(R(a)) ^ R(b). Tree reduction with fixed chunk lengths.
    width = chunk
    while reg.shape[0] > 1:
        if reg.shape[0] % 2:  # prepend a zero-register chunk (zero data) to make pairs
            reg = np.concatenate([np.zeros(1, dtype=np.uint32), reg])
        left, right = reg[0::2], reg[1::2]
        reg = _apply_zeros(_zeros_byte_tables(width), left) ^ right
        width *= 2
    return int(reg[0])


def crc32c(data: bytes, *, pure: bool = False) -> int:
    """CRC32C (Castagnoli) of ``data``.

    Args:
      data: bytes-like.
      pure: force the plain Python byte loop (for tests; slow, ~0.2 s per MB).
    Returns:
      the 32-bit CRC as a Python int (``crc32c(b"123456789") == 0xE3069283``).
    """
    data = bytes(data)
    n = len(data)
    if pure or n < 4096:
        return _crc_register_py(_M32, data) ^ _M32
    chunk = 1 << max(8, (int(np.sqrt(n)) - 1).bit_length())  # ~sqrt(n), a power of two
    reg = _crc_register_np(data, chunk)
    # The 0xFFFFFFFF initial register contributes linearly: R(init, d) = R(0, d) ^ Z_n(init).
    init = int(_apply_zeros(_zeros_byte_tables(n), np.asarray([_M32], dtype=np.uint32))[0])
    return (reg ^ init) ^ _M32


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: rotate right by 15 and add 0xA282EAD8 (mod 2**32)."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & _M32) + _MASK_DELTA) & _M32


@dataclasses.dataclass
class BadRecord:
    """A record skipped in batch mode."""

    path: str
    index: int
    reason: str


def iter_records(
    path: str | os.PathLike,
    *,
    check_crc: bool = True,
    skip_bad: bool = False,
    bad: list[BadRecord] | None = None,
    start: int = 0,
    index: int = 0,
    limit: int | None = None,
) -> Iterator[tuple[int, int, bytes]]:
    """Yields ``(record index, byte offset of the record, payload)`` of a TFRecord file.

    Streams the file (one record in memory at a time).

    Args:
      path: the ``.tfrecord`` file (uncompressed).
      check_crc: verify both CRCs of every record.
      skip_bad: batch mode: a record whose payload CRC fails is skipped and appended to ``bad``
        instead of raising. Framing damage (bad length CRC, truncation) ends the file, since
        later record boundaries cannot be trusted; it is recorded too.
      bad: list that receives ``BadRecord`` entries in batch mode.
      start, index: byte offset of the first record to read and its record index (to resume at a
        record found by an earlier pass).
      limit: stop after this many records.
    Raises:
      TFRecordError: naming the file and the record index (unless ``skip_bad``).
    """
    path = os.fspath(path)

    def fail(reason: str) -> None:
        msg = f"{path}: record {index}: {reason}"
        if not skip_bad:
            raise TFRecordError(msg)
        if bad is not None:
            bad.append(BadRecord(path, index, reason))

    done = 0
    with open(path, "rb") as f:
        f.seek(start)
        pos = start
        while limit is None or done < limit:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                fail(f"truncated header ({len(head)} of 12 bytes at offset {pos})")
                return
            (length,) = struct.unpack_from("<Q", head, 0)
            (len_crc,) = struct.unpack_from("<I", head, 8)
            if check_crc and masked_crc32c(head[:8]) != len_crc:
                fail(f"length CRC mismatch at offset {pos}")
                return
            body = f.read(length + 4)
            if len(body) < length + 4:
                fail(
                    f"truncated payload (record needs {length + 16} bytes at offset {pos}, "
                    f"file has {12 + len(body)})"
                )
                return
            payload = body[:length]
            (data_crc,) = struct.unpack_from("<I", body, length)
            if check_crc and masked_crc32c(payload) != data_crc:
                fail(f"payload CRC mismatch ({length} bytes at offset {pos + 12})")
            else:
                yield index, pos, payload
            pos += 16 + length
            index += 1
            done += 1


def read_records(
    path: str | os.PathLike,
    *,
    check_crc: bool = True,
    skip_bad: bool = False,
    bad: list[BadRecord] | None = None,
) -> Iterator[tuple[int, bytes]]:
    """Yields ``(record index, payload bytes)``; see ``iter_records`` for the arguments."""
    for index, _, payload in iter_records(path, check_crc=check_crc, skip_bad=skip_bad, bad=bad):
        yield index, payload


def read_record_at(
    path: str | os.PathLike, offset: int, index: int, check_crc: bool = True
) -> bytes:
    """Payload of the record at byte ``offset`` (record ``index``, for messages), CRC-checked."""
    got = list(iter_records(path, check_crc=check_crc, start=offset, index=index, limit=1))
    if not got:
        raise TFRecordError(f"{os.fspath(path)}: record {index}: no record at offset {offset}")
    return got[0][2]


def write_records(path: str | os.PathLike, payloads: list[bytes]) -> None:
    """Writes payloads as a TFRecord file (used by tests and by tools that cut shards)."""
    with open(path, "wb") as f:
        for p in payloads:
            header = struct.pack("<Q", len(p))
            f.write(
                header
                + struct.pack("<I", masked_crc32c(header))
                + p
                + struct.pack("<I", masked_crc32c(p))
            )
