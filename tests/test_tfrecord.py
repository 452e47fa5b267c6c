"""TFRecord framing and CRC32C (data_prep.readers.tfrecord)."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest
from conftest import shared_path

from data_prep.readers import tfrecord
from data_prep.readers.tfrecord import (
    TFRecordError,
    crc32c,
    masked_crc32c,
    read_records,
    write_records,
)


# RFC 3720 (iSCSI) appendix B.4 CRC32C test vectors, plus the usual "123456789" check value.
@pytest.mark.parametrize(
    "data, expected",
    [
        (b"123456789", 0xE3069283),
        (bytes(32), 0x8A9136AA),
        (b"\xff" * 32, 0x62A8AB43),
        (bytes(range(32)), 0x46DD794E),
        (bytes(range(31, -1, -1)), 0x113FDB5C),
        (b"", 0x0),
    ],
)
def test_crc32c_known_vectors(data, expected):
    assert crc32c(data) == expected
    assert crc32c(data, pure=True) == expected


@pytest.mark.parametrize("n", [4095, 4096, 4097, 65536, 100_003, 1 << 20])
def test_crc32c_chunked_numpy_matches_byte_loop(n):
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    assert crc32c(data) == crc32c(data, pure=True)


def test_crc32c_matches_google_crc32c_when_installed():
    g = pytest.importorskip("google_crc32c")
    rng = np.random.default_rng(0)
    for n in (1, 77, 5000, 300_001):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == g.value(data)


def test_masked_crc_formula():
    c = crc32c(b"abc")
    rot = ((c >> 15) | (c << 17)) % 2**32
    assert masked_crc32c(b"abc") == (rot + 0xA282EAD8) % 2**32


def test_real_womd_file_framing():
    path = shared_path(
        "data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord"
    )
    recs = list(read_records(path))
    assert [i for i, _ in recs] == [0]
    # The file is exactly one record: 8 + 4 + payload + 4 bytes.
    assert os.path.getsize(path) == 16 + len(recs[0][1])
    assert len(recs[0][1]) == struct.unpack("<Q", open(path, "rb").read(8))[0]


@pytest.fixture
def three_records(tmp_path):
    payloads = [b"first", os.urandom(6000), b"third record"]
    path = tmp_path / "x.tfrecord"
    write_records(path, payloads)
    return path, payloads


def test_roundtrip(three_records):
    path, payloads = three_records
    assert [p for _, p in read_records(path)] == payloads


def test_flipped_payload_byte_names_file_and_record(three_records):
    path, payloads = three_records
    data = bytearray(path.read_bytes())
    off = 2 * 16 + len(payloads[0]) + 100  # inside record 1's payload (header of rec 1 is 12 bytes)
    data[off] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(TFRecordError, match=r"x\.tfrecord: record 1: payload CRC mismatch"):
        list(read_records(path))
    # Batch mode: the bad record is skipped and recorded, the others are read.
    bad = []
    got = list(read_records(path, skip_bad=True, bad=bad))
    assert [i for i, _ in got] == [0, 2]
    assert [p for _, p in got] == [payloads[0], payloads[2]]
    assert len(bad) == 1 and bad[0].index == 1 and str(path) == bad[0].path
    # Without CRC checks the damaged payload is returned as is.
    assert len(list(read_records(path, check_crc=False))) == 3


def test_flipped_length_byte(three_records):
    path, _ = three_records
    data = bytearray(path.read_bytes())
    data[0] ^= 0x04
    path.write_bytes(bytes(data))
    with pytest.raises(TFRecordError, match=r"record 0: length CRC mismatch"):
        list(read_records(path))


def test_truncated_file(three_records):
    path, payloads = three_records
    data = path.read_bytes()
    path.write_bytes(data[:-3])
    with pytest.raises(TFRecordError, match=r"x\.tfrecord: record 2: truncated payload"):
        list(read_records(path))
    path.write_bytes(data[: 16 + len(payloads[0]) + 5])
    with pytest.raises(TFRecordError, match=r"record 1: truncated header"):
        list(read_records(path))
    bad = []
    assert len(list(read_records(path, skip_bad=True, bad=bad))) == 1
    assert bad[0].index == 1 and "truncated" in bad[0].reason


def test_real_file_flipped_byte(tmp_path):
    src = shared_path("data", "real", "womd", "scenario_proto", "womd_scenario_input.tfrecord")
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0x80
    path = tmp_path / "womd_flipped.tfrecord"
    path.write_bytes(bytes(data))
    with pytest.raises(TFRecordError, match=r"womd_flipped\.tfrecord: record 0: payload CRC"):
        list(read_records(path))


def test_zero_operator_identity():
    # Linearity used by the chunked CRC: R(init, d) = R(0, d) ^ Z_len(d)(init).
    d = os.urandom(333)
    lhs = tfrecord._crc_register_py(0x12345678, d)
    z = tfrecord._apply_zeros(
        tfrecord._zeros_byte_tables(len(d)), np.asarray([0x12345678], np.uint32)
    )[0]
    assert lhs == tfrecord._crc_register_py(0, d) ^ int(z)


def test_offsets_and_read_record_at(three_records):
    path, payloads = three_records
    spans = list(tfrecord.iter_records(path))
    assert [off for _, off, _ in spans] == [
        0,
        16 + len(payloads[0]),
        32 + len(payloads[0]) + len(payloads[1]),
    ]
    for index, off, payload in spans:
        assert tfrecord.read_record_at(path, off, index) == payload
    # Resuming in the middle keeps the record numbering.
    assert [i for i, _, _ in tfrecord.iter_records(path, start=spans[1][1], index=1)] == [1, 2]
    with pytest.raises(TFRecordError, match="record 5: no record at offset"):
        tfrecord.read_record_at(path, path.stat().st_size, 5)


def test_real_file_truncated(tmp_path):
    src = shared_path("data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord")
    path = tmp_path / "womd_cut.tfrecord"
    path.write_bytes(src.read_bytes()[:500_000])
    with pytest.raises(TFRecordError, match=r"womd_cut\.tfrecord: record 0: truncated payload"):
        list(read_records(path))
